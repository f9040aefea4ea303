"""Train a HAntR locomotion policy.

    python train.py                                     # the default (configs/default.yaml)
    python train.py --config configs/rough.yaml num_envs=128 env.command.max_speed=0.2
    python train.py --resume runs/hantr-20260101-120000 iterations=3000

Every setting is a key of :class:`training.config.TrainConfig` (``env.*`` is the task's
:class:`envs.locomotion.LocomotionConfig`); ``key=value`` overrides apply after the YAML file. An
unknown key or a wrong type stops with a message that lists the valid keys. The run directory
(``runs/<name>-<timestamp>/``) gets the resolved ``config.yaml``, checkpoints, TensorBoard logs
and, at the end, the deployable ``bundle/``.

If a step fails or is interrupted (training, the strike-threshold fit, the export; an error, a
full disk, Ctrl-C), the run directory keeps its config and checkpoints, and the message names the
step and the command that finishes the run: ``python train.py --resume RUN_DIR`` continues
training if iterations are missing, else does only the steps that are. The exit status is then 1
(130 after Ctrl-C); 2 for a bad configuration, or for a checkpoint that cannot be loaded safely
(an earlier version's pickled file: the message says how to upgrade one you trust).
"""

from __future__ import annotations

import argparse
import sys

DEFAULT_CONFIG = "configs/default.yaml"


def main(argv: list[str] | None = None) -> int:
    """Parse the command line and train; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--config", default=None, help=f"YAML config (default: {DEFAULT_CONFIG} if present)"
    )
    parser.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue this run")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    args = parser.parse_args(argv)

    from pathlib import Path

    from hantr_rl.config import ConfigError
    from training.checkpoints import CheckpointError
    from training.config import load_config
    from training.run import RunStepError, train

    try:
        if args.resume is not None:
            if args.config is not None:
                parser.error("--resume takes the run's own config.yaml; drop --config")
            run_dir = train(resume=args.resume, resume_overrides=args.overrides)
        else:
            path = args.config
            if path is None and Path(DEFAULT_CONFIG).is_file():
                path = DEFAULT_CONFIG
            cfg = load_config(path, args.overrides)
            run_dir = train(cfg)
    except (ConfigError, FileNotFoundError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except RunStepError as e:
        print(f"error: {e}", file=sys.stderr)
        # 130 is the shell's status of a process stopped by Ctrl-C (SIGINT).
        return 130 if isinstance(e.cause, KeyboardInterrupt) else 1
    print(f"run directory: {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
