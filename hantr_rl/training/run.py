"""Run directories, atomic files, checkpoints and progress reporting shared by both algorithms.

A run directory ``<runs_dir>/<name>-<UTC timestamp>/`` holds:

- ``config.yaml``: the resolved :class:`hantr_rl.training.config.TrainConfig` (every key), which
  alone rebuilds the run (``--resume`` reads it);
- ``checkpoints/model_<k>.pt`` (rsl_rl) or ``checkpoints/params_<k>.pkl`` (Brax): the state
  after ``k`` completed iterations;
- TensorBoard event files (``events.out.tfevents.*``) in the run directory itself;
- ``bundle/``: the deployable policy (:mod:`hantr_rl.export`) once training has ended.

Every file is written atomically (temporary file in the same directory, then ``os.replace``),
so a run killed at any moment leaves only complete files behind.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import tempfile
import time
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import yaml
from tqdm import tqdm

from hantr_rl.config import ConfigError, to_dict
from hantr_rl.training.config import TrainConfig, load_config

CONFIG_FILE = "config.yaml"
CHECKPOINT_DIR = "checkpoints"
BUNDLE_DIR = "bundle"
_CKPT_RE = re.compile(r"^(model|params)_(\d+)\.(pt|pkl)$")


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path next to ``path``; renamed onto ``path`` if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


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


def train(
    cfg: TrainConfig | None = None,
    run_dir: str | Path | None = None,
    resume: str | Path | None = None,
    resume_overrides: list[str] | None = None,
    progress: bool = True,
    on_iteration: Callable[[int, dict[str, float]], None] | None = None,
) -> Path:
    """Train a new run (``cfg`` into a fresh run directory) or continue one (``resume``).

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
    if cfg.algorithm == "rsl_rl":
        from hantr_rl.training import rsl

        rsl.train(cfg, run_dir, resume=resume is not None, progress=progress, callback=on_iteration)
    else:
        from hantr_rl.training import brax_ppo

        brax_ppo.train(
            cfg, run_dir, resume=resume is not None, progress=progress, callback=on_iteration
        )
    if cfg.thresholds.enabled:
        from hantr_rl.training import strikes

        path = strikes.fit_for_run(cfg.thresholds, run_dir, cfg.seed, cfg.env.ctrl_dt)
        if progress:
            report = json.loads((Path(run_dir) / strikes.REPORT_FILE).read_text())
            print(f"strike thresholds fitted ({path}); held-out, learned (Table 6):")
            for line in strikes.summary_lines(report["held_out"]):
                print("  " + line)
    if cfg.export_bundle:
        from hantr_rl import export

        export.export_run(run_dir, Path(run_dir) / BUNDLE_DIR, overwrite=True)
    return Path(run_dir)
