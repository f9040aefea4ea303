"""The pre-trained bundle in the repository (``deploy/pretrained/default``) loads and walks.

It is the bundle of the default ``python train.py`` run, committed so that a user can try
``hantr-deploy`` and the benchmark without training (docs/training.md, "The pre-trained
bundle"). When a change breaks it (the contract, the default task, the runtime's loader), these
tests fail: retrain with ``python train.py`` and copy the run's ``bundle/`` over it.

- It loads with the robot's loader, numpy and onnxruntime backends giving the same actions.
- Its contract is the default task's (observation layout, action, gait, period, bus schedule):
  the committed policy is the default run's, not an older task's.
- On the batch simulator, evaluated by the robot's own numpy network, four randomised robots walk
  3 s at 0.3 m/s on flat ground without a fall and near the commanded speed.
- The README's video example renders it (skipped without offscreen OpenGL).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy.bundle import PRETRAINED, load_bundle
from hantr_rl.strike_detector import StrikeDetector

ACTION_ATOL = 1e-4
"""numpy vs onnxruntime on the same observation: float32 MLPs, evaluated in different orders."""
WALK_SPEED = 0.3
"""Commanded speed of the walk [m/s]: the issue's time-to-walking criterion."""
RENDER_SECONDS = 1.5
"""Length of the rendered clip [s]."""
RENDER_MIN_TRAVEL = 0.15
"""The torso must travel this far in the clip [m]: half the commanded 0.3 m/s over 1.5 s, from a
standing start."""
SPEED_TOL = 0.06
"""Allowed |measured - commanded| speed over the walk [m/s]. The benchmark measured the
default policy within 0.02 m/s of 0.3 m/s on flat ground over 32 robots and 10 s; four robots
over 2 s (after a 1 s warm-up) scatter more."""


def test_pretrained_bundle_loads_with_both_backends() -> None:
    numpy_bundle = load_bundle(PRETRAINED, backend="numpy")
    c = numpy_bundle.contract
    assert c.action_mode == "residual" and c.needs_imu
    assert StrikeDetector.load(PRETRAINED / c.strike_detector).bus_schedule == "runtime"
    pytest.importorskip("onnxruntime")
    onnx_bundle = load_bundle(PRETRAINED, backend="onnx")
    obs = np.random.default_rng(0).normal(size=(8, c.observation_size)).astype(np.float32)
    np.testing.assert_allclose(
        onnx_bundle.policy(obs), numpy_bundle.policy(obs), atol=ACTION_ATOL, rtol=0.0
    )


def test_pretrained_bundle_is_the_default_tasks() -> None:
    from envs.locomotion import Locomotion
    from training.config import training_task

    ours = Locomotion(training_task()).contract.to_json()
    theirs = load_bundle(PRETRAINED, backend="numpy").contract.to_json()
    # Versions, file names and the threshold model are the run's, not the task's.
    for doc in (ours, theirs):
        for key in ("versions", "policy", "threshold_model", "strike_detector"):
            doc.pop(key, None)
    assert theirs == ours, "retrain the pre-trained bundle: the default task changed"


def test_pretrained_policy_walks() -> None:
    from envs import batch_controllers
    from experiments import compare
    from hantr_rl import metrics

    ctrl = batch_controllers.LearnedController(PRETRAINED)
    base = compare.LocomotionConfig(init_yaw=0.0)
    speeds = np.full(4, WALK_SPEED)
    dt = ctrl.contract.control_period
    trace = compare.run_batch(ctrl, base, speeds, steps=int(round(3.0 / dt)), seed=0)
    assert not trace.fell.any()
    warmup = int(round(1.0 / dt))
    speed = metrics.speed_along(trace.torso_xy[warmup:], trace.heading[warmup], dt)
    np.testing.assert_allclose(speed, WALK_SPEED, atol=SPEED_TOL, rtol=0.0)


def test_pretrained_policy_renders(tmp_path: Path) -> None:
    from envs import render

    out = tmp_path / "pretrained.gif"
    cmd = [sys.executable, "-m", "envs.render", "--bundle", str(PRETRAINED), "--out", str(out)]
    cmd += ["--seconds", str(RENDER_SECONDS), "--width", "96", "--height", "72", "--fps", "10"]
    cmd += ["--command", f"{WALK_SPEED},0,0"]
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        cmd, cwd=repo, capture_output=True, text=True, timeout=300, env=dict(os.environ)
    )
    if proc.returncode == render.EXIT_NO_GL:
        pytest.skip(f"offscreen OpenGL unavailable: {proc.stderr.strip().splitlines()[-1]}")
    assert proc.returncode == 0, proc.stderr
    assert f"bundle {PRETRAINED}" in proc.stdout and out.is_file()
    travelled = float(re.search(r"torso travelled ([0-9.]+) m", proc.stdout).group(1))
    assert travelled > RENDER_MIN_TRAVEL
