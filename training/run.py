"""The steps of a training run, in order, and what a failed one leaves behind.

A run's steps (:data:`STEPS`: training, the strike-threshold fit, the export) go in order into
its run directory (:mod:`training.rundir`: the layout, the config, the checkpoints); one that
fails raises :class:`RunStepError`, which names the step and the command that finishes the run.
``python train.py`` calls :func:`train`. The algorithms (:mod:`training.rsl`,
:mod:`training.brax_ppo`) are imported when their step runs: each pulls in its own library
stack (torch and rsl_rl, or Brax on MJX), and a run needs only one.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from hantr_rl.config import ConfigError
from hantr_rl.contract import CONTRACT_FILE
from training import detectors, export, strikes
from training.checkpoints import CheckpointError
from training.config import TrainConfig
from training.rundir import (
    BUNDLE_DIR,
    CHECKPOINT_DIR,
    checkpoints,
    load_run_config,
    make_run_dir,
    save_config,
)


class RunStepError(RuntimeError):
    """A step of a run failed or was interrupted; the run directory and its checkpoints remain.

    Attributes:
        step: the step that failed: one of :data:`STEPS`.
        run_dir: the run directory, with its ``config.yaml`` and every checkpoint saved so far.
        finish_command: the one command that does the missing steps (and no others).
        cause: the exception that stopped the step (``KeyboardInterrupt`` for Ctrl-C).
    """

    def __init__(self, step: str, run_dir: Path, cause: BaseException) -> None:
        self.step, self.run_dir, self.cause = step, run_dir, cause
        self.finish_command = f"python train.py --resume {run_dir}"
        found = checkpoints(run_dir)
        kept = "no checkpoint yet"
        if found:
            kept = f"{len(found)} checkpoint(s), the latest after {found[-1][0]} iterations"
        if isinstance(cause, KeyboardInterrupt):
            why = "interrupted"
        else:
            why = f"failed: {type(cause).__name__}: {cause}"
        super().__init__(
            f"step '{step}' {why}\n"
            f"the run directory {run_dir} keeps its config and {kept}\n"
            f"finish the run with: {self.finish_command}"
        )


STEPS = ("train", "thresholds", "export")
"""A run's steps, in order: the policy, the strike thresholds (``thresholds.enabled``) and the
bundle (``export_bundle``)."""


def _completed(run_dir: Path) -> int:
    found = checkpoints(run_dir)
    return found[-1][0] if found else 0


def _missing_steps(cfg: TrainConfig, run_dir: Path, resume: bool) -> list[str]:
    """The steps a (resumed) run still has to do.

    A resumed run whose checkpoints already hold every iteration trains no more; it starts at
    the first enabled step whose output is missing (where a failed or interrupted run stopped).
    Every step after one that runs runs again: its old output was made from older inputs.
    """
    enabled = {"train": True, "thresholds": cfg.thresholds.enabled, "export": cfg.export_bundle}
    steps = [s for s in STEPS if enabled[s]]
    if not resume or _completed(run_dir) < cfg.iterations:
        return steps
    done = {
        "train": True,
        "thresholds": all(
            (run_dir / f).is_file() for f in (strikes.THRESHOLD_FILE, strikes.REPORT_FILE)
        ),
        "export": (run_dir / BUNDLE_DIR / CONTRACT_FILE).is_file(),
    }
    first = next((k for k, s in enumerate(steps) if not done[s]), len(steps))
    return steps[first:]


def train(
    cfg: TrainConfig | None = None,
    run_dir: str | Path | None = None,
    resume: str | Path | None = None,
    resume_overrides: list[str] | None = None,
    progress: bool = True,
    on_iteration: Callable[[int, dict[str, float]], None] | None = None,
) -> Path:
    """Train a new run (``cfg`` into a fresh run directory) or continue one (``resume``).

    The run's :data:`STEPS` go one after the other. If one fails (an exception, a full disk,
    Ctrl-C), the run directory keeps its config and checkpoints and :class:`RunStepError` says
    which step failed and the command that finishes the run: ``resume`` of a run whose training
    is complete does only the steps whose output is missing.

    Args:
        cfg: the configuration of a new run; ignored when resuming.
        run_dir: the directory for a new run; ``None`` for ``<runs_dir>/<name>-<timestamp>``.
        resume: a run directory to continue from its latest checkpoint, with the same
            configuration (only ``iterations`` may be raised through ``resume_overrides``).
        resume_overrides: ``key=value`` overrides on resume; only ``iterations=N``.
        progress: show the tqdm bar.
        on_iteration: called with ``(iteration, metrics)`` after every iteration.

    Returns:
        The run directory.

    Raises:
        RunStepError: a step failed or was interrupted (its ``cause`` says how).
        CheckpointError: a checkpoint cannot be loaded safely (an earlier version's pickled
            file, which the message says how to upgrade) or is not a checkpoint.
    """
    if resume is not None:
        run_dir = Path(resume)
        bad = [o for o in resume_overrides or [] if o.partition("=")[0].strip() != "iterations"]
        if bad:
            raise ConfigError(
                f"--resume continues a run exactly: only iterations=N may change, got {bad}"
            )
        cfg = load_run_config(run_dir, resume_overrides)
        save_config(cfg, run_dir)
    else:
        cfg = cfg if cfg is not None else TrainConfig()
        if run_dir is None:
            run_dir = make_run_dir(cfg)
        else:
            run_dir = Path(run_dir)
            (run_dir / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
            save_config(cfg, run_dir)
    run_dir = Path(run_dir)
    for step in _missing_steps(cfg, run_dir, resume is not None):
        try:
            _run_step(step, cfg, run_dir, progress, on_iteration)
        except CheckpointError:
            raise  # resuming again would fail the same way; its message says what to do
        except (Exception, KeyboardInterrupt) as exc:
            raise RunStepError(step, run_dir, exc) from exc
    return run_dir


def _run_step(
    step: str,
    cfg: TrainConfig,
    run_dir: Path,
    progress: bool,
    on_iteration: Callable[[int, dict[str, float]], None] | None,
) -> None:
    if step == "train":
        # A run stopped before its first checkpoint has nothing to resume from: it starts over.
        resume = bool(checkpoints(run_dir))
        if cfg.algorithm == "rsl_rl":
            from training import rsl

            rsl.train(cfg, run_dir, resume=resume, progress=progress, callback=on_iteration)
        else:
            from training import brax_ppo

            brax_ppo.train(cfg, run_dir, resume=resume, progress=progress, callback=on_iteration)
    elif step == "thresholds":
        path = strikes.fit_for_run(
            cfg.thresholds, run_dir, cfg.seed, cfg.env.ctrl_dt, servo_params=cfg.env.servo_params
        )
        if progress:
            report = json.loads((run_dir / strikes.REPORT_FILE).read_text())
            print(f"strike thresholds fitted ({path}); held-out, learned (Table 6):")
            for line in strikes.summary_lines(report["held_out"]):
                print("  " + line)
            if "detector" in report:
                print(
                    f"strike detector fitted ({report['detector']}); held-out F1 (worst leg) / "
                    "median delay / mid-air stops per s, mean over the speeds:"
                )
                for line in detectors.summary_lines(report["detectors_held_out"]):
                    print("  " + line)
    elif step == "export":
        export.export_run(run_dir, run_dir / BUNDLE_DIR, overwrite=True)
    else:  # pragma: no cover - STEPS is closed
        raise ValueError(f"unknown step {step!r}; expected one of {STEPS}")
