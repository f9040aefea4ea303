"""``python -m envs.play`` without a display: its refusal, its keys and its loop body.

The viewer itself needs a window; everything it drives is :class:`envs.play_session.PlaySession`,
run here headless: the benchmark's gait controllers and a (zero-output, residual) bundle walk
where the keys point them, the strike detector's state is reported per leg, the viewer's
perturbation pushes the robot, and the state reaches the viewer's ``MjData``.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from envs import play
from envs import play_session as ps
from envs.batch_controllers import TERRAINS, LearnedController
from envs.locomotion import CommandConfig, Locomotion, LocomotionConfig
from hantr_rl import gait, spec
from hantr_rl.config import ConfigError
from training import export

WALK_SECONDS = 2.0
"""Walking time of each leg of the steering runs [s]."""
DISTANCE_FRACTION = 0.7
"""The walk must cover this fraction of the commanded speed times the time (measured: about
1.0 for the gait, 0.85 for the residual bundle's gait, from a standing start)."""
CROSS_FRACTION = 0.25
"""Sideways drift allowed, as a fraction of the commanded distance (measured: under 0.15, the
turn of direction included)."""
PUSH_FORCE = 10.0
"""Sideways push on the torso [N], the size of a hand's nudge on a 2.2 kg robot."""
PUSH_SECONDS = 0.2
"""How long the push lasts [s]."""
PUSH_MIN_SHIFT = 0.03
"""The push must move the torso at least this far sideways within 1 s [m] (measured: 5.5 cm;
treading in place without it drifts under 1 cm)."""
TURN_RTOL = 0.3
"""The steered gait's measured yaw rate against the keys' command, relative (the gait's own
test measures it within 10 % on randomised robots; here the robot is nominal)."""
GRID_TOL = 1e-12
"""Key steps stay on their grid [m/s, rad/s]."""


@pytest.fixture(scope="module")
def session() -> ps.PlaySession:
    return ps.PlaySession(ps.SteeredGait("tripod"), play.base_config())


def _walk(session: ps.PlaySession, seconds: float) -> tuple[np.ndarray, ps.PlayStatus]:
    """Torso displacement in the world (3,) [m] over ``seconds`` and the last status."""
    start = session.env.batch.bind("qpos")[0, :3].copy()
    status = session.last
    for _ in range(int(round(seconds / session.dt))):
        status = session.step()
    return session.env.batch.bind("qpos")[0, :3] - start, status


def test_key_codes_are_glfws():
    glfw = pytest.importorskip("glfw")
    assert (ps.KEY_UP, ps.KEY_DOWN, ps.KEY_LEFT, ps.KEY_RIGHT) == (
        glfw.KEY_UP,
        glfw.KEY_DOWN,
        glfw.KEY_LEFT,
        glfw.KEY_RIGHT,
    )
    assert (ps.KEY_HOME, ps.KEY_END, ps.KEY_SPACE, ps.KEY_BACKSPACE) == (
        glfw.KEY_HOME,
        glfw.KEY_END,
        glfw.KEY_SPACE,
        glfw.KEY_BACKSPACE,
    )


def test_keys_set_the_command_within_the_task_range():
    limits = CommandConfig()
    cmd = np.zeros(3)
    for key in (ps.KEY_UP, ps.KEY_UP, ps.KEY_UP, ps.KEY_LEFT, ps.KEY_HOME, ps.KEY_HOME):
        cmd, restart = ps.apply_key(cmd, key, limits)
        assert not restart
    np.testing.assert_allclose(cmd, [3 * ps.SPEED_STEP, ps.SPEED_STEP, 2 * ps.YAW_STEP])
    cmd, _ = ps.apply_key(cmd, ps.KEY_DOWN, limits)
    cmd, _ = ps.apply_key(cmd, ps.KEY_RIGHT, limits)
    cmd, _ = ps.apply_key(cmd, ps.KEY_END, limits)
    np.testing.assert_allclose(cmd, [2 * ps.SPEED_STEP, 0.0, ps.YAW_STEP], atol=GRID_TOL)
    for _ in range(40):  # far past the range: capped at the task's command range
        cmd, _ = ps.apply_key(cmd, ps.KEY_UP, limits)
        cmd, _ = ps.apply_key(cmd, ps.KEY_HOME, limits)
    assert math.hypot(cmd[0], cmd[1]) == pytest.approx(limits.max_speed)
    assert cmd[2] == pytest.approx(limits.max_yaw_rate)
    same, restart = ps.apply_key(cmd, ps.KEY_BACKSPACE, limits)
    assert restart and np.array_equal(same, cmd)
    assert np.array_equal(ps.apply_key(cmd, ord("C"), limits)[0], cmd)  # the viewer's keys
    stop, _ = ps.apply_key(cmd, ps.KEY_SPACE, limits)
    assert np.array_equal(stop, np.zeros(3))


@pytest.mark.parametrize(
    ("argv", "render"), [([], "tripod"), (["--gait", "non_adaptive"], "tripod-non-adaptive")]
)
def test_without_a_display_it_refuses_and_points_to_render(monkeypatch, capsys, argv, render):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the no-display check reads Linux's DISPLAY and WAYLAND_DISPLAY")
    assert play.main(argv) == play.EXIT_NO_DISPLAY
    err = capsys.readouterr().err
    assert "needs a display" in err and "DISPLAY" in err
    assert f"python -m envs.render --policy {render}" in err


def test_an_unreachable_display_is_reported(monkeypatch):
    if not sys.platform.startswith("linux"):
        pytest.skip("X11 display names are Linux's")
    pytest.importorskip("glfw")
    monkeypatch.setenv("DISPLAY", ":97")  # no X server listens there
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    problem = play.display_problem()
    assert problem is not None and "GLFW" in problem


def test_a_bad_bundle_is_a_usage_error(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(play, "display_problem", lambda: None)  # as if a display were there
    assert play.main(["--bundle", str(tmp_path / "missing")]) == play.EXIT_USAGE
    assert "missing" in capsys.readouterr().err


def test_the_base_task_is_the_benchmarks_nominal_robot():
    cfg = play.base_config("slope")
    assert (cfg.terrain, cfg.slope_angle) == ("slope", TERRAINS["slope"]["slope_angle"])
    assert cfg.init_yaw == 0.0 and not cfg.randomization.enabled
    assert cfg.episode_length == play.PLAY_EPISODE_STEPS
    assert play.base_config(None, ["randomization.enabled=true"]).randomization.enabled
    with pytest.raises(ConfigError):
        play.base_config(None, ["no_such_key=1"])


def test_the_gait_walks_where_the_keys_point(session):
    session.key(ps.KEY_SPACE)
    session.key(ps.KEY_UP)
    session.key(ps.KEY_UP)  # vx = 0.1 m/s
    session.key(ps.KEY_BACKSPACE)
    assert session.time == 0.0
    moved, status = _walk(session, WALK_SECONDS)
    want = 2 * ps.SPEED_STEP * WALK_SECONDS
    assert moved[0] > DISTANCE_FRACTION * want and abs(moved[1]) < CROSS_FRACTION * want
    for key in (ps.KEY_DOWN, ps.KEY_DOWN, ps.KEY_LEFT, ps.KEY_LEFT):  # now vy = 0.1 m/s
        session.key(key)
    moved, status = _walk(session, WALK_SECONDS)
    assert moved[1] > DISTANCE_FRACTION * want and abs(moved[0]) < CROSS_FRACTION * want
    assert status.falls == 0
    np.testing.assert_allclose(status.command, [0.0, 2 * ps.SPEED_STEP, 0.0], atol=GRID_TOL)


def test_the_gait_turns_at_the_keys_yaw_rate(session):
    session.key(ps.KEY_SPACE)
    for key in (ps.KEY_UP, ps.KEY_UP, ps.KEY_HOME, ps.KEY_HOME):  # 0.1 m/s, 0.2 rad/s
        session.key(key)
    session.key(ps.KEY_BACKSPACE)
    _walk(session, 0.5)  # the gait settles into its turn
    quat = session.env.batch.bind("qpos")[0, 3:7]
    yaw0 = 2.0 * np.arctan2(quat[3], quat[0])  # the robot stays level: yaw from w and z
    seconds = WALK_SECONDS
    _, status = _walk(session, seconds)
    quat = session.env.batch.bind("qpos")[0, 3:7]
    turned = np.angle(np.exp(1j * (2.0 * np.arctan2(quat[3], quat[0]) - yaw0)))
    assert status.falls == 0
    np.testing.assert_allclose(turned / seconds, 2 * ps.YAW_STEP, rtol=TURN_RTOL)


def test_the_strike_detector_is_reported_per_leg(session):
    session.reset()
    seen: set[str] = set()
    for _ in range(int(round(WALK_SECONDS / session.dt))):
        status = session.step()
        seen |= {leg.segment for leg in status.legs}
    assert seen <= set(gait.SEGMENT_NAMES) and {"S", "C"} <= seen
    assert all(leg.strikes > 0 for leg in status.legs)  # every leg landed and was detected
    assert all(leg.threshold is not None and leg.threshold > 0 for leg in status.legs)
    head, table = session.overlay()
    assert "tripod" in head[1] and "yaw" in head[1]
    assert table[0].splitlines() == [f"leg {k}" for k in range(spec.NUM_LEGS)]
    assert all(
        f"strikes {leg.strikes}" in row
        for leg, row in zip(status.legs, table[1].splitlines(), strict=True)
    )


def test_a_push_moves_the_robot(session):
    session.key(ps.KEY_SPACE)  # tread in place
    session.reset()
    _walk(session, 0.5)
    torso = session.env.task.idx.torso_body_id
    start = session.env.batch.bind("qpos")[0, :3].copy()
    push = np.zeros((session.model.nbody, 6))
    push[torso, 1] = PUSH_FORCE
    for _ in range(int(round(PUSH_SECONDS / session.dt))):
        session.step(push)
    moved, status = _walk(session, 1.0 - PUSH_SECONDS)
    shift = session.env.batch.bind("qpos")[0, :3] - start
    assert shift[1] > PUSH_MIN_SHIFT and status.falls == 0
    assert np.all(session.env.batch.bind("xfrc_applied")[0] == 0.0)  # only while pushed


def test_state_and_markers_reach_the_viewers_data(session):
    data = mujoco.MjData(session.model)
    session.step()
    session.write_state(data)
    np.testing.assert_array_equal(data.qpos, session.env.batch.bind("qpos")[0])
    markers = session.markers(data)
    feet = data.site_xpos[np.asarray(session.env.task.idx.foot_site_id)]
    np.testing.assert_array_equal(np.stack([m.pos for m in markers]), feet)
    for k, (marker, leg) in enumerate(zip(markers, session.last.legs, strict=True)):
        assert marker.label.startswith(f"{k} {leg.segment} {leg.error:.0f}/")
        assert ("STRIKE" in marker.label) == leg.strike
    assert data.time == pytest.approx(session.time)


def test_the_non_adaptive_gait_has_no_detector():
    s = ps.PlaySession(ps.SteeredGait("non_adaptive"), play.base_config())
    moved, status = _walk(s, WALK_SECONDS)
    assert moved[0] > DISTANCE_FRACTION * ps.DEFAULT_COMMAND[0] * WALK_SECONDS
    assert all(leg.threshold is None and leg.strikes == 0 for leg in status.legs)


def _zero_residual_bundle(path: Path) -> Path:
    """A residual bundle whose network outputs zero: the gait under it, alone."""
    task = Locomotion(LocomotionConfig(action_mode="residual"))
    n, a = task.observation_size()["state"], task.action_size
    path.mkdir()
    contract = export.contract(task, "rsl_rl", n, a)
    contract["policy"] = {"numpy": "policy.npz"}
    (path / "contract.json").write_text(json.dumps(contract))
    zeros = {"W0": np.zeros((n, 8)), "b0": np.zeros(8), "W1": np.zeros((8, a)), "b1": np.zeros(a)}
    np.savez(
        path / "policy.npz",
        obs_mean=np.zeros(n),
        obs_std=np.ones(n),
        activation=np.array("elu"),
        **zeros,
    )
    return path


def test_a_bundle_plays_through_its_contract(tmp_path):
    s = ps.PlaySession(LearnedController(_zero_residual_bundle(tmp_path / "b")), play.base_config())
    assert s.env.task.config.action_mode == "residual"
    for key in (ps.KEY_DOWN, ps.KEY_DOWN, ps.KEY_LEFT, ps.KEY_LEFT):  # vy = 0.1 m/s
        s.key(key)
    moved, status = _walk(s, WALK_SECONDS)
    want = 2 * ps.SPEED_STEP * WALK_SECONDS
    assert moved[1] > DISTANCE_FRACTION * want and abs(moved[0]) < CROSS_FRACTION * want
    assert all(leg.segment in gait.SEGMENT_NAMES for leg in status.legs)  # the env's gait
    assert all(leg.threshold is None for leg in status.legs)
