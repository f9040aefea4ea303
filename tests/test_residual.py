"""Tests of the ``residual`` action mode: a policy's foottip offsets over the thesis's tripod gait.

- With zero residual the environment walks exactly the tripod gait of :mod:`envs.gait_policy`
  (same goals, same physics, to float32 rounding), so the residual policy starts from the thesis's
  baseline.
- A residual moves the gait's foot targets through the IKT by ``foottip_action_scale`` per unit.
- :func:`hantr_rl.gait.command_arrays` sets the same foottip speed as
  :meth:`GaitParams.for_body_speed`, in JAX and numpy.
- On the robot, :class:`deploy.controllers.PolicyController` runs the gait with numpy on the same
  readings and reproduces the environment's observations and goals step by step, closed loop.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pytest

from envs.batch_env import BatchLocomotion
from envs.gait_policy import GaitPolicy
from envs.locomotion import Locomotion, LocomotionConfig, NoiseConfig
from hantr_rl import gait, gait_np, kinematics_np, spec
from hantr_rl.gait import GaitParams

ATOL_GOAL_VS_GAIT = 1e-6
"""[rad] zero-residual goals vs the gait policy's (same float32 JAX code, another call path)."""
ATOL_QPOS_VS_GAIT = 1e-6
"""[m, rad] the two simulations after 100 identical control steps."""
ATOL_OBS_RUNTIME = 1e-4
"""Runtime (float64 numpy gait) vs environment (float32 JAX gait) observation."""
ATOL_GOAL_RUNTIME = 1e-4
"""[rad] runtime vs environment goals, same readings and actions."""
RTOL_FOOTTIP_SPEED = 1e-6
STEPS = 100


def _config(**kw: Any) -> LocomotionConfig:
    base = LocomotionConfig()
    return dataclasses.replace(
        base,
        randomization=dataclasses.replace(base.randomization, enabled=False),
        init_joint_noise=0.0,
        init_yaw=0.0,
        **kw,
    )


@pytest.mark.parametrize("command", [(0.3, 0.0), (0.0, 0.2), (-0.12, 0.09), (0.0, 0.0)])
def test_command_arrays_match_for_body_speed(command: tuple[float, float]) -> None:
    speed, heading = math.hypot(*command), math.atan2(command[1], command[0])
    ref = (
        GaitParams.for_body_speed(speed, direction=heading)
        if speed > 0
        else GaitParams(stride=0.0, foottip_speed=gait_np.COMMAND_TREAD_FOOTTIP_SPEED)
    )
    for mod in (gait_np, gait):
        a = mod.command_arrays(GaitParams(), command)
        np.testing.assert_allclose(float(a.foottip_speed), ref.foottip_speed, rtol=1e-6)
        np.testing.assert_allclose(
            float(a.threshold_ticks), ref.resolved_threshold_ticks, rtol=RTOL_FOOTTIP_SPEED
        )
        assert float(a.stride) == pytest.approx(ref.stride)
        if speed > 0:
            assert float(a.direction) == pytest.approx(heading, abs=1e-6)
    # An explicit threshold is kept; a command beyond the gait's bound is capped below it.
    fixed = gait_np.command_arrays(GaitParams(threshold_ticks=40.0), (0.3, 0.0))
    assert float(fixed.threshold_ticks) == 40.0
    fast = gait_np.command_arrays(GaitParams(), (5.0, 0.0))
    assert float(fast.foottip_speed) * 0.02 < GaitParams().lift_height


@pytest.mark.parametrize("table", gait_np.STRIKE_TABLES)
def test_command_arrays_follow_the_gaits_strike_table(table: str) -> None:
    """A commanded speed re-reads the threshold from the table the gait names, in both twins."""
    command = (0.12, 0.05)
    base = GaitParams(strike_table=table)
    speed = float(gait_np.command_arrays(base, command).foottip_speed)
    ticks = spec.STRIKE_THRESHOLD_TABLES[table]
    expected = float(np.interp(speed, spec.STRIKE_THRESHOLD_SPEEDS, ticks))
    assert gait_np.strike_threshold(speed, table) == pytest.approx(expected)
    for mod in (gait_np, gait):
        a = mod.command_arrays(base, command)
        np.testing.assert_allclose(float(a.threshold_ticks), expected, rtol=RTOL_FOOTTIP_SPEED)
        np.testing.assert_allclose(np.asarray(a.threshold_table), ticks, rtol=1e-6)
    assert GaitParams(strike_table=table).resolved_threshold_ticks == pytest.approx(
        float(np.interp(base.foottip_speed, spec.STRIKE_THRESHOLD_SPEEDS, ticks))
    )


def test_strike_table_names_are_checked() -> None:
    with pytest.raises(ValueError, match="strike_table must be one of"):
        GaitParams(strike_table="fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="strike threshold table"):
        gait_np.strike_threshold(0.3, "fast")


def test_command_arrays_need_table6_with_arrays() -> None:
    with pytest.raises(TypeError, match="table6"):
        gait_np.command_arrays(gait_np.arrays(GaitParams()), (0.1, 0.0))


def test_zero_residual_is_the_tripod_gait() -> None:
    """Treading in place (zero command), as the gait with stride 0 at the tread speed."""
    n = 2
    standing = dataclasses.replace(LocomotionConfig().command, zero_probability=1.0)
    # The decoding alone: the runtime rate-limits a policy's goals, not the thesis's gait's.
    free = {"command": standing, "goal_rate_limit": False}
    res = BatchLocomotion(n, _config(action_mode="residual", **free), seed=1)
    ref = BatchLocomotion(n, _config(action_mode="joint_absolute", **free), seed=1)
    params = GaitParams(stride=0.0, foottip_speed=gait_np.COMMAND_TREAD_FOOTTIP_SPEED)
    policy = GaitPolicy(ref.task, params, n)
    res.reset()
    obs = ref.reset()
    state = policy.init_state()
    zero = np.zeros((n, res.task.action_size), np.float32)
    worst = 0.0
    for _ in range(STEPS):
        action, state, _ = policy.act(obs["state"], state)
        goal = np.asarray(res._control_fn(res.info, zero))
        worst = max(worst, float(np.max(np.abs(goal - action))))
        res.step(zero)
        obs = ref.step(action).obs
    assert worst < ATOL_GOAL_VS_GAIT
    np.testing.assert_allclose(res._qpos, ref._qpos, atol=ATOL_QPOS_VS_GAIT, rtol=0)


TURN_RATE = 0.3
"""[rad/s] the yaw command of the turning test."""
TURN_RTOL = 0.3
"""The zero-residual robot's yaw rate against the command when its gait turns (the scripted
gait's own test measures within 10 %)."""
STRAIGHT_MAX_YAW_RATE = 0.05
"""[rad/s] the most the straight gait under a zero residual turns at the same command."""


@pytest.mark.parametrize("turns", [False, True])
def test_the_gait_under_the_policy_turns_when_the_task_says(turns: bool) -> None:
    hold = dataclasses.replace(LocomotionConfig().command, resample_time=100.0)
    env = BatchLocomotion(2, _config(action_mode="residual", gait_turns=turns, command=hold))
    env.reset()
    command = np.tile([0.1, 0.0, TURN_RATE], (2, 1))
    env.set_command(command)
    zero = np.zeros((2, env.task.action_size), np.float32)
    quat = env.batch.bind("qpos")[:, 3:7]
    yaw = []
    for _ in range(4 * STEPS):
        env.step(zero)
        env.set_command(command)
        yaw.append(2.0 * np.arctan2(quat[:, 3], quat[:, 0]))  # level torso: yaw from w, z
    yaw = np.unwrap(np.stack(yaw), axis=0)
    rate = (yaw[-1] - yaw[STEPS]) / (3 * STEPS * env.task.config.ctrl_dt)
    assert env.task.contract.gait_turns == turns
    if turns:
        np.testing.assert_allclose(rate, TURN_RATE, rtol=TURN_RTOL)
    else:
        assert np.all(np.abs(rate) < STRAIGHT_MAX_YAW_RATE)


def test_residual_offsets_the_gait_targets() -> None:
    # The decoding alone, without the runtime's rate limit (tested in test_env.py).
    task = Locomotion(_config(action_mode="residual", goal_rate_limit=False))
    assert task.action_size == 3 * spec.NUM_LEGS
    names = [s.name for s in task.observation_layout()]
    k = names.index("gait_phase")
    assert names[k + 1 : k + 3] == ["gait_feet", "gait_swing"]
    info, _, _ = task.reset(jax.random.PRNGKey(0))
    action = np.zeros(task.action_size)
    action[3 * 2 + 2] = 0.4  # leg 2 up by 0.4 * scale
    goal = np.asarray(task.control(info, action)).reshape(spec.NUM_LEGS, spec.JOINTS_PER_LEG)
    feet = kinematics_np.body_dkt(goal)
    want = np.array(info["gait"].feet)
    want[2, 2] += 0.4 * task.config.foottip_action_scale
    np.testing.assert_allclose(feet, want, atol=1e-5)


# --------------------------------------------------------------------------------------------
# The robot's runtime against the environment
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def residual_env() -> BatchLocomotion:
    noise = NoiseConfig(joint_ticks=0.0, gyro=0.0, gravity=0.0)
    # One command for the whole episode: the env's gait runs its first period at reset, with
    # the command drawn there, so the runtime must get that command from its first cycle.
    hold = dataclasses.replace(LocomotionConfig().command, resample_time=100.0)
    cfg = _config(action_mode="residual", use_imu=False, noise=noise, command=hold)
    return BatchLocomotion(1, cfg, seed=3)


def test_runtime_reproduces_the_environment(residual_env: BatchLocomotion, tmp_path: Path) -> None:
    """Closed loop: the env's readings into the runtime, the runtime's actions into the env."""
    from test_bundle import _reading, write_bundle

    from deploy.bundle import load_bundle
    from deploy.controllers import ControlInput, PolicyController
    from deploy.safety import SafetyFilter
    from training.export import contract as make_contract

    env = residual_env
    task = env.task
    sizes = task.observation_size()
    c = make_contract(task, "rsl_rl", sizes["state"], task.action_size)
    json.dumps(c)  # the contract is plain JSON
    weights = write_bundle(tmp_path, c)
    last = max(int(k[1:]) for k in weights if k.startswith("W"))
    for k in (f"W{last}", f"b{last}"):  # residuals of a few cm: the robot keeps walking
        weights[k] = 0.3 * weights[k]
    np.savez(tmp_path / "policy.npz", **weights)
    ctrl = PolicyController(load_bundle(tmp_path))
    assert ctrl.contract.gait == task.gait_params
    obs = env.reset()["state"][0]
    cmd = np.asarray(env.info["command"][0], dtype=float)
    assert math.hypot(cmd[0], cmd[1]) > 0.05, "pick a seed whose command walks"
    ctrl.reset(np.asarray(env.info["goal"][0]))
    # The runtime's safety filter, which the simulator's goals pass through as well.
    filt = SafetyFilter(period=task.config.ctrl_dt)
    filt.reset(np.asarray(env.info["goal"][0], dtype=float))

    def control_input() -> ControlInput:
        ticks = np.asarray(env.info["present_ticks"][0]).astype(np.int64)
        goal = np.round(np.asarray(env.info["goal"][0]) / spec.AX12_RAD_PER_TICK)
        reading = _reading(ticks)
        return ControlInput(0.0, task.config.ctrl_dt, reading, goal + spec.AX12_CENTER_TICK, cmd)

    # The env's first observation ran the gait's first period on the reset reading; so does the
    # runtime's first cycle.
    strikes_or_swings = 0
    for _ in range(STEPS):
        inp = control_input()
        goal_rt = filt.filter(ctrl.act(inp))
        np.testing.assert_allclose(ctrl.observations.out, obs, atol=ATOL_OBS_RUNTIME, rtol=0)
        action = ctrl.last_action.astype(np.float32)[None]
        goal_env = np.asarray(env._control_fn(env.info, action))[0]
        np.testing.assert_allclose(goal_rt, goal_env, atol=ATOL_GOAL_RUNTIME, rtol=0)
        strikes_or_swings += int(np.any(ctrl.gait_state.segment != gait_np.SUPPORT))
        res = env.step(action)
        assert res.done[0] == 0, "the random policy fell: the comparison needs one episode"
        obs = res.obs["state"][0]
    assert strikes_or_swings == STEPS  # the gait really walked under the residual
