"""Evaluate a run's policy: speed tracking of a fixed command on the CPU backend.

    python -m training.evaluate RUN_DIR [--speed 0.3] [--seeds 32] [--seconds 20]

Every environment (one per seed) gets the same command, ``--speed`` m/s straight ahead in the
torso frame and no yaw, for the whole episode (command resampling is switched off, a fall
restarts the episode with the same command). The task is the run's own, domain randomisation
included, on ``--terrain`` (default: the run's; flat for a run on the terrain curriculum, whose
``mixed`` ground gives each environment the kind and level of its slot). The policy is the
deterministic one (the action mean), exactly as trained (:func:`training.export.training_policy`).

Reported per episode, then as a mean with a 95% interval over the seeds
(:func:`hantr_rl.metrics.summarize`): the mean planar speed error ``|command - velocity|``
[m/s], the mean forward speed [m/s], and the number of falls.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from hantr_rl.metrics import Interval, summarize


def evaluate(
    run_dir: str | Path,
    speed: float = 0.3,
    seeds: int = 32,
    seconds: float = 20.0,
    terrain: str | None = None,
    checkpoint: int | None = None,
) -> dict[str, Interval]:
    """Roll the run's policy out for ``seconds`` on ``seeds`` environments at once.

    ``checkpoint`` picks a checkpoint by its completed iterations (default: the latest).

    Returns:
        ``speed_error`` [m/s], ``forward_speed`` [m/s] and ``falls`` [-] over the seeds.
    """
    from envs.batch_env import BatchLocomotion
    from envs.locomotion import Locomotion
    from training import export

    cfg, policy, _ = export.training_policy(run_dir, checkpoint)
    steps = int(round(seconds / cfg.env.ctrl_dt))
    env_cfg = dataclasses.replace(
        cfg.env,
        episode_length=steps + 1,
        terrain=terrain or ("flat" if cfg.env.terrain == "mixed" else cfg.env.terrain),
        command=dataclasses.replace(cfg.env.command, resample_time=2.0 * seconds + 1.0),
    )
    task = Locomotion(env_cfg)
    env = BatchLocomotion(seeds, task=task, seed=10_000 + cfg.seed)
    cmd = np.array([speed, 0.0, 0.0])
    env.reset()
    obs = env.set_command(cmd)
    err = np.zeros((steps, seeds))
    fwd = np.zeros((steps, seeds))
    falls = np.zeros(seeds)
    for t in range(steps):
        res = env.step(np.clip(policy(obs["state"]), -1.0, 1.0))
        err[t], fwd[t] = res.metrics["speed_error"], res.metrics["forward_speed"]
        falls += res.metrics["fall"]
        obs = env.set_command(cmd)  # also after a fall's reset, which draws a new one
    return {
        "speed_error": summarize(err.mean(axis=0)),
        "forward_speed": summarize(fwd.mean(axis=0)),
        "falls": summarize(falls),
    }


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    p = argparse.ArgumentParser(description="Evaluate a run's speed tracking.")
    p.add_argument("run_dir")
    p.add_argument("--speed", type=float, default=0.3, help="forward command [m/s]")
    p.add_argument("--seeds", type=int, default=32, help="environments (seeds)")
    p.add_argument("--seconds", type=float, default=20.0, help="episode length [s]")
    p.add_argument(
        "--terrain", default=None, help="terrain (default: the run's; flat after the curriculum)"
    )
    p.add_argument(
        "--checkpoint", type=int, default=None, help="completed iterations (default: latest)"
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    a = p.parse_args(argv)
    from training.checkpoints import CheckpointError

    try:
        res = evaluate(a.run_dir, a.speed, a.seeds, a.seconds, a.terrain, a.checkpoint)
    except (FileNotFoundError, CheckpointError) as e:
        p.error(str(e))
    if a.json:
        print(json.dumps({k: dataclasses.asdict(v) for k, v in res.items()}))
    else:
        for k, v in res.items():
            print(f"{k:>14}: {v}  (n={v.n})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
