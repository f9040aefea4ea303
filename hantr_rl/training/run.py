"""Run directories, atomic files, checkpoints and progress reporting shared by both algorithms.

A run directory ``<runs_dir>/<name>-<UTC timestamp>/`` holds:

- ``config.yaml``: the resolved :class:`hantr_rl.training.config.TrainConfig` (every key), which
  alone rebuilds the run (``--resume`` reads it);
- ``checkpoints/model_<k>.pt`` (rsl_rl) or ``checkpoints/params_<k>.npz`` (Brax): the state
  after ``k`` completed iterations, in formats that load without running code
  (:mod:`hantr_rl.training.checkpoints`; an earlier version's ``params_<k>.pkl`` is still listed,
  so that loading it can say how to upgrade it);
- TensorBoard event files (``events.out.tfevents.*``) in the run directory itself;
- ``bundle/``: the deployable policy (:mod:`hantr_rl.export`) once training has ended.

Every file is written atomically (temporary file in the same directory, then ``os.replace``),
so a run killed at any moment leaves only complete files behind. A run's steps (:data:`STEPS`:
training, the strike-threshold fit, the export) go in order; one that fails raises
:class:`RunStepError`, which names the step and the command that finishes the run.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import time
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import yaml
from tqdm import tqdm

from hantr_rl.atomic import write_text_atomic
from hantr_rl.config import ConfigError, to_dict
from hantr_rl.training.config import TrainConfig, load_config

CONFIG_FILE = "config.yaml"
CHECKPOINT_DIR = "checkpoints"
BUNDLE_DIR = "bundle"
_CKPT_RE = re.compile(r"^(model|params)_(\d+)\.(pt|npz|pkl)$")


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def make_run_dir(cfg: TrainConfig, root: str | Path | None = None) -> Path:
    """Create ``<root or cfg.runs_dir>/<cfg.name>-<timestamp>`` and write its ``config.yaml``."""
    root = Path(root if root is not None else cfg.runs_dir)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    run_dir = root / f"{cfg.name}-{stamp}"
    k = 1
    while run_dir.exists():  # two runs started within the same second
        run_dir = root / f"{cfg.name}-{stamp}-{k}"
        k += 1
    (run_dir / CHECKPOINT_DIR).mkdir(parents=True)
    save_config(cfg, run_dir)
    return run_dir


def save_config(cfg: TrainConfig, run_dir: str | Path) -> None:
    """Write the resolved ``cfg`` as ``run_dir/config.yaml`` (atomically)."""
    write_text_atomic(Path(run_dir) / CONFIG_FILE, yaml.safe_dump(to_dict(cfg), sort_keys=False))


def load_run_config(run_dir: str | Path, overrides: list[str] | None = None) -> TrainConfig:
    """The resolved config of a run directory, optionally with ``key=value`` overrides."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory: it has no {CONFIG_FILE}")
    return load_config(path, overrides)


def checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """``(completed iterations, path)`` of every checkpoint of a run, oldest first."""
    d = Path(run_dir) / CHECKPOINT_DIR
    found = []
    for p in d.glob("*") if d.is_dir() else []:
        m = _CKPT_RE.match(p.name)
        if m:
            found.append((int(m.group(2)), p))
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> tuple[int, Path]:
    """The checkpoint with the most completed iterations; ``FileNotFoundError`` if none."""
    found = checkpoints(run_dir)
    if not found:
        raise FileNotFoundError(f"{run_dir} has no checkpoints in {CHECKPOINT_DIR}/")
    return found[-1]


# --------------------------------------------------------------------------------------------
# Logging
# --------------------------------------------------------------------------------------------


def summary_writer(log_dir: str | Path) -> Any:
    """A TensorBoard ``SummaryWriter`` (torch's, else tensorboardX's) writing into ``log_dir``."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # torch without the tensorboard package
        from tensorboardX import SummaryWriter
    return SummaryWriter(log_dir=str(log_dir), flush_secs=10)


class Progress:
    """A tqdm bar over training iterations with ETA, env steps/s and the main metrics.

    Args:
        total: iterations of the whole run.
        start: iterations already done (a resumed run).
        steps_per_iteration: environment steps one iteration collects (for steps/s).
        disable: no bar (e.g. in tests); :attr:`history` is still kept.
    """

    def __init__(
        self, total: int, start: int, steps_per_iteration: int, disable: bool = False
    ) -> None:
        self.bar = tqdm(total=total, initial=start, unit="it", dynamic_ncols=True, disable=disable)
        self.steps_per_iteration = steps_per_iteration
        self.history: list[dict[str, float]] = []
        """One dict of metrics per iteration completed in this process."""
        self._t = time.perf_counter()

    def update(self, iteration: int, metrics: dict[str, float]) -> None:
        """Record ``iteration`` (0-based, just completed) and refresh the bar."""
        now = time.perf_counter()
        sps = self.steps_per_iteration / max(now - self._t, 1e-9)
        self._t = now
        row = {"iteration": float(iteration), "env_steps_per_s": sps, **metrics}
        self.history.append(row)
        shown = {"sps": f"{sps:.0f}"}
        for k in ("reward", "ep_len", "speed_err", "nan"):
            if k in metrics:
                shown[k] = f"{metrics[k]:.3g}"
        self.bar.set_postfix(shown, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        """Close the bar."""
        self.bar.close()


@contextlib.contextmanager
def quiet_stdout(enabled: bool = True) -> Iterator[None]:
    """Swallow what a library prints to stdout (rsl_rl's per-iteration report) in the block."""
    if not enabled:
        yield
        return
    with contextlib.redirect_stdout(io.StringIO()):
        yield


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
    from hantr_rl.export import CONTRACT_FILE
    from hantr_rl.training.strikes import REPORT_FILE, THRESHOLD_FILE

    done = {
        "train": True,
        "thresholds": all((run_dir / f).is_file() for f in (THRESHOLD_FILE, REPORT_FILE)),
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
    from hantr_rl.training.checkpoints import CheckpointError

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
            from hantr_rl.training import rsl

            rsl.train(cfg, run_dir, resume=resume, progress=progress, callback=on_iteration)
        else:
            from hantr_rl.training import brax_ppo

            brax_ppo.train(cfg, run_dir, resume=resume, progress=progress, callback=on_iteration)
    elif step == "thresholds":
        from hantr_rl.training import strikes

        path = strikes.fit_for_run(cfg.thresholds, run_dir, cfg.seed, cfg.env.ctrl_dt)
        if progress:
            report = json.loads((run_dir / strikes.REPORT_FILE).read_text())
            print(f"strike thresholds fitted ({path}); held-out, learned (Table 6):")
            for line in strikes.summary_lines(report["held_out"]):
                print("  " + line)
    elif step == "export":
        from hantr_rl import export

        export.export_run(run_dir, run_dir / BUNDLE_DIR, overwrite=True)
    else:  # pragma: no cover - STEPS is closed
        raise ValueError(f"unknown step {step!r}; expected one of {STEPS}")
