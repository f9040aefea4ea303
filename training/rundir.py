"""Run directories: their layout, their config and their checkpoints.

A run directory ``<runs_dir>/<name>-<UTC timestamp>/`` holds:

- ``config.yaml``: the resolved :class:`training.config.TrainConfig` (every key), which
  alone rebuilds the run (``--resume`` reads it);
- ``checkpoints/model_<k>.pt`` (rsl_rl) or ``checkpoints/params_<k>.npz`` (Brax): the state
  after ``k`` completed iterations, in formats that load without running code
  (:mod:`training.checkpoints`; an earlier version's ``params_<k>.pkl`` is still listed,
  so that loading it can say how to upgrade it);
- TensorBoard event files (``events.out.tfevents.*``) in the run directory itself;
- ``bundle/``: the deployable policy (:mod:`training.export`) once training has ended.

Every file is written atomically (temporary file in the same directory, then ``os.replace``),
so a run killed at any moment leaves only complete files behind.

This module sits below everything else that reads or writes a run: the two algorithms
(:mod:`training.rsl`, :mod:`training.brax_ppo`), the checkpoint formats, the export and the
steps of a run (:mod:`training.run`) all take the layout from here.
"""

from __future__ import annotations

import re
from datetime import datetime, timezone
from pathlib import Path

import yaml

from hantr_rl.atomic import write_text_atomic
from hantr_rl.config import to_dict
from training.config import TrainConfig, load_config

CONFIG_FILE = "config.yaml"
CHECKPOINT_DIR = "checkpoints"
BUNDLE_DIR = "bundle"
_CKPT_RE = re.compile(r"^(model|params)_(\d+)\.(pt|npz|pkl)$")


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
