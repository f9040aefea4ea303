"""Tests of :mod:`envs.render`: the CLI's animated GIF, the demo motions, atomic writing.

The rendering test runs the command line in a subprocess: MuJoCo fixes its OpenGL backend when
``mujoco`` is first imported, and in a pytest run other test modules import it before this one,
so only a fresh interpreter lets :mod:`envs.render` pick the headless backend (OSMesa, Debian
package ``libosmesa6``) as a user's ``python -m envs.render`` does. It is skipped, with the
renderer's message, only when no offscreen OpenGL context can be made.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageSequence

from envs import render
from envs.locomotion import Locomotion
from hantr_rl import spec

REPO = Path(__file__).resolve().parents[1]
SECONDS = 0.3
FPS = 25
WIDTH, HEIGHT = 64, 48
EXPECTED_FRAMES = math.floor(SECONDS * FPS) + 1
"""Frames at t = 0, 1/fps, ... up to the rollout's end: 0 to 0.28 s."""
MIN_FRAME_CHANGE = 0.5
"""Mean absolute RGB difference between the first and the last frame [0..255]: the robot and
the camera following it move by several pixels; identical frames would give 0."""


@pytest.fixture(scope="module")
def task() -> Locomotion:
    return Locomotion()


def test_cli_writes_animated_gif_of_moving_robot(tmp_path: Path) -> None:
    out = tmp_path / "clip" / "rollout.gif"
    cmd = [
        sys.executable,
        "-m",
        "envs.render",
        "--out",
        str(out),
        "--seconds",
        str(SECONDS),
        "--width",
        str(WIDTH),
        "--height",
        str(HEIGHT),
        "--fps",
        str(FPS),
        "--policy",
        "tripod-sine",
        "--command",
        "0.2,0,0",
    ]
    proc = subprocess.run(
        cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=dict(os.environ)
    )
    if proc.returncode == render.EXIT_NO_GL:
        pytest.skip(f"offscreen OpenGL unavailable: {proc.stderr.strip().splitlines()[-1]}")
    assert proc.returncode == 0, proc.stderr
    assert str(out) in proc.stdout and "torso travelled" in proc.stdout

    with Image.open(out) as gif:
        assert gif.format == "GIF"
        assert gif.is_animated
        assert gif.n_frames == EXPECTED_FRAMES
        assert gif.size == (WIDTH, HEIGHT)
        assert gif.info["duration"] == 1000 // FPS
        frames = [np.asarray(f.convert("RGB"), np.int16) for f in ImageSequence.Iterator(gif)]
    assert np.mean(np.abs(frames[-1] - frames[0])) > MIN_FRAME_CHANGE
    # Pillow merges pixel-identical consecutive frames, so the count above also says each
    # frame differs from the one before it.
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name], "temporary file left"


def test_tripod_demo_alternates_tripods(task: Locomotion) -> None:
    demo = render.TripodSineDemo(task, num_envs=3, command=(0.2, 0.0, 0.0))
    half = 0.5 / demo.frequency
    a, b = list(spec.TRIPODS[0]), list(spec.TRIPODS[1])
    for t in np.linspace(1.0, 1.0 + 2 * half, 9):  # after the fade-in
        now, later = demo.offsets(t), demo.offsets(t + half)
        # Same cycle, half a period apart: tripod B now is where tripod A is half a period on.
        np.testing.assert_allclose(now[b, 2], later[a, 2], atol=1e-12)
        # Never both tripods in the air at once.
        assert np.all(now[a, 2] == 0.0) or np.all(now[b, 2] == 0.0)
        actions = demo({}, float(t))
        assert actions.shape == (3, task.action_size)
        assert np.all(np.abs(actions) <= 1.0)
    # Forward command: over a cycle the feet sweep along x, and every foot lifts at some time.
    cycle = np.stack([demo.offsets(t) for t in np.linspace(1.0, 1.0 + 2 * half, 33)])
    assert np.all(np.ptp(cycle[:, :, 0], axis=0) > 0.02)
    assert np.all(np.max(cycle[:, :, 2], axis=0) == pytest.approx(demo.lift, rel=0.01))


def test_demos_start_at_home_and_reject_unfit_motions(task: Locomotion) -> None:
    for name in render.DEMO_POLICIES:
        policy = render.demo_policy(name, task, 2, (0.1, 0.0, 0.2))
        np.testing.assert_allclose(policy({}, 0.0), 0.0, atol=1e-9)  # faded in from home
    with pytest.raises(ValueError, match="beyond the action range"):
        render.TripodSineDemo(task, 1, command=(0.4, 0.0, 0.0))
    with pytest.raises(ValueError, match="unknown demo policy"):
        render.demo_policy("moonwalk", task)


def test_write_animation_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    frames = np.zeros((3, 8, 10, 3), np.uint8)
    frames[:, :, :, 0] = np.array([0, 120, 240], np.uint8)[:, None, None]
    path = render.write_animation(frames, tmp_path / "a.gif", fps=10)
    with Image.open(path) as gif:
        assert gif.n_frames == 3 and gif.info["duration"] == 100
    before = path.read_bytes()

    def broken_writer(frames: np.ndarray, file: str, fps: float) -> None:
        Path(file).write_bytes(b"GIF89a partial")
        raise OSError("disk full")

    monkeypatch.setitem(render._WRITERS, ".gif", broken_writer)
    with pytest.raises(OSError, match="disk full"):
        render.write_animation(frames, path, fps=10)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.gif"]
    with pytest.raises(ValueError, match="unsupported animation format"):
        render.write_animation(frames, tmp_path / "a.avi", fps=10)


def test_gait_policy_sends_servo_goals_in_the_limits() -> None:
    from envs.locomotion import LocomotionConfig

    task = Locomotion(LocomotionConfig(action_mode="joint_absolute"))
    policy = render.demo_policy("tripod", task, 2, (0.1, 0.05, 0.0))
    obs = {"state": np.zeros((2, task.observation_size()["state"]), np.float32)}
    goals = policy(obs, 0.0)
    assert goals.shape == (2, spec.NUM_JOINTS)
    assert np.all(goals >= task.goal_lo - 1e-6) and np.all(goals <= task.goal_hi + 1e-6)
    with pytest.raises(ValueError, match="non-zero planar command"):
        render.demo_policy("tripod", task, 1, (0.0, 0.0, 0.3))
