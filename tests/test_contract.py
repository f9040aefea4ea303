"""The sim-to-real contract (hantr_rl.contract): one owner, the same numbers on both sides.

- Its JSON form: the task's contract round-trips through ``contract.json``; a contract without a
  ``format_version`` (version 1) still loads; an unknown version is refused with what to do.
- Observations: the environment's (jax.numpy, float32) and the robot's (numpy, float64 cast to
  float32), built by the one encoder from the same readings, agree within named tolerances; the
  decoder recovers the readings' ticks exactly.
- Actions: the one rule for IKT failure (a failed leg keeps its fallback, then every goal is
  clipped to the joint range), applied identically by the simulator's ``Locomotion.control`` and
  the runtime's ``PolicyController`` on the same input, with a fallback outside the limits.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_bundle import _reading, write_bundle
from test_residual import _config as residual_config

from deploy.bundle import BundleError, load_bundle, parse_contract
from deploy.controllers import ControlInput, PolicyController
from envs.locomotion import Locomotion, LocomotionConfig, NoiseConfig
from hantr_rl import contract as sim2real
from hantr_rl import kinematics_np, spec
from training.export import contract as make_contract

ATOL_OBS_JAX_VS_NUMPY = 1e-6
"""Observation encoded in float32 (jax.numpy) vs float64 (numpy) from the same readings: the
command's division, the phase's sin/cos and the gravity, rounded once more in float32 (|values|
<= 2, an ulp 2.4e-7; measured 1.9e-7)."""
ATOL_OBS_ENV_VS_RUNTIME = 1e-5
"""Whole observation of the environment vs the runtime's, one step: the residual gait's foot
targets come from float32 kinematics in the env and float64 on the robot, times the
``gait_feet`` scale (20 per m; measured 8e-8 after a reset)."""
ATOL_GOAL_SIM_VS_RUNTIME = 2e-6
"""[rad] decoded goals, the float32 IKT in the simulator vs the float64 one on the robot (a few
float32 ulps at 1.5 rad, 1.2e-7 each; measured 3.2e-7)."""
IKT_FAR = 0.3
"""Foottip action scale [m per unit] that puts a full action's target out of the leg's reach."""


def _config(**kw: Any) -> LocomotionConfig:
    """No randomisation, no noise: both sides see exactly the same readings."""
    return residual_config(noise=NoiseConfig(joint_ticks=0.0, gyro=0.0, gravity=0.0), **kw)


def _decoding_only(**kw: Any) -> LocomotionConfig:
    """The contract's decoding alone, without the runtime's rate limit on top.

    The simulator then rate-limits a policy's goals as the runtime's safety filter does; that
    gate is compared in ``test_env.py`` and ``test_residual.py``.
    """
    return _config(use_imu=False, goal_rate_limit=False, **kw)


@pytest.fixture(scope="module")
def residual_task() -> Locomotion:
    return Locomotion(_config(action_mode="residual", use_imu=True))


# --------------------------------------------------------------------------------------------
# contract.json
# --------------------------------------------------------------------------------------------
def test_json_round_trip(residual_task: Locomotion) -> None:
    c = residual_task.contract
    doc = json.loads(json.dumps(c.to_json()))
    back = parse_contract(doc)
    assert back.to_json() == doc
    assert back.gait == residual_task.gait_params
    assert back.bus_schedule.name == residual_task.schedule.name
    np.testing.assert_array_equal(back.default_pose, c.default_pose)
    # Without a schedule builder the section stays JSON, and is written back as it was.
    raw = sim2real.parse(doc)
    assert raw.bus_schedule == doc["bus_schedule"] and raw.to_json() == doc


def test_gait_turns_round_trip_and_defaults_to_straight() -> None:
    """A turning gait is said in the contract; a bundle from before the key walks straight."""
    task = Locomotion(_config(action_mode="residual", gait_turns=True))
    doc = json.loads(json.dumps(task.contract.to_json()))
    assert doc["gait_turns"] is True and parse_contract(doc).gait_turns
    cmd = np.array([0.1, 0.0, 0.3])
    np.testing.assert_array_equal(sim2real.gait_command(task.contract, cmd), cmd)
    old = parse_contract({k: v for k, v in doc.items() if k != "gait_turns"})
    assert not old.gait_turns
    np.testing.assert_array_equal(sim2real.gait_command(old, cmd), cmd[:2])


def test_contract_without_a_version_is_version_1(residual_task: Locomotion) -> None:
    """Bundles written before ``format_version`` existed keep loading, as version 1."""
    doc = residual_task.contract.to_json()
    old = {k: v for k, v in doc.items() if k != "format_version"}
    c = parse_contract(old)
    assert c.format_version == 1
    assert c.to_json() == doc


@pytest.mark.parametrize("version", [0, 2, 99, "2", None, True])
def test_unknown_versions_are_refused(residual_task: Locomotion, version: Any) -> None:
    doc = dict(residual_task.contract.to_json(), format_version=version)
    with pytest.raises(BundleError) as err:
        parse_contract(doc)
    msg = str(err.value)
    assert f"format_version {version!r}" in msg
    assert "this code reads (1)" in msg and "re-export the bundle" in msg


def test_committed_contracts_still_load() -> None:
    """A hand-written version-1 contract (the IMU test's) without the optional fields.

    No description, no bus schedule, no threshold model: all optional in version 1.
    """
    from test_imu_runtime import imu_contract

    c = parse_contract(imu_contract())
    assert c.needs_imu and c.bus_schedule is None and c.threshold_model is None


# --------------------------------------------------------------------------------------------
# Observations
# --------------------------------------------------------------------------------------------
def _inputs(rng: np.random.Generator, contract: sim2real.Contract) -> sim2real.ObservationInputs:
    present = np.clip(contract.home_ticks + rng.integers(-60, 61, spec.NUM_JOINTS), 0, 1023)
    g = rng.normal(size=3) + np.array([0.0, 0.0, -3.0])
    return sim2real.ObservationInputs(
        present_ticks=present,
        goal_ticks=present + rng.integers(-40, 41, spec.NUM_JOINTS),
        last_action=rng.uniform(-1.5, 1.5, contract.action_size),
        command=rng.uniform(-0.4, 0.4, 3),
        phase=float(sim2real.advance_phase(np, contract, rng.uniform(0, 2 * math.pi))),
        gait_feet=rng.uniform(-0.03, 0.03, (spec.NUM_LEGS, 3)),
        gait_swing=(rng.uniform(size=spec.NUM_LEGS) < 0.5).astype(float),
        gyro=rng.normal(0.0, 1.0, 3),
        gravity=g / np.linalg.norm(g),
    )


def test_numpy_and_jax_encode_the_same_observation(residual_task: Locomotion) -> None:
    c = residual_task.contract
    assert [s.name for s in c.segments] == list(sim2real.SEGMENT_NAMES)  # every segment
    encode = jax.jit(
        jax.vmap(lambda d: sim2real.encode_observation(jnp, c, sim2real.ObservationInputs(**d)))
    )
    rng = np.random.default_rng(0)
    batch = [_inputs(rng, c) for _ in range(64)]
    robot = np.stack([sim2real.encode_observation(np, c, i) for i in batch]).astype(np.float32)
    fields = [f.name for f in dataclasses.fields(sim2real.ObservationInputs)]
    stacked = {k: np.stack([getattr(i, k) for i in batch]).astype(np.float32) for k in fields}
    sim = np.asarray(encode(stacked))
    assert sim.dtype == np.float32 and sim.shape == robot.shape == (64, c.observation_size)
    np.testing.assert_allclose(sim, robot, atol=ATOL_OBS_JAX_VS_NUMPY, rtol=0)
    # The decoder recovers the readings' ticks exactly, in both namespaces.
    for xp, obs in ((np, robot), (jnp, sim)):
        present, goal = sim2real.decode_ticks(xp, c, obs)
        np.testing.assert_array_equal(np.asarray(present), [i.present_ticks for i in batch])
        np.testing.assert_array_equal(np.asarray(goal), [i.goal_ticks for i in batch])


def test_encoder_says_what_is_missing(residual_task: Locomotion) -> None:
    c = residual_task.contract
    inp = dataclasses.replace(_inputs(np.random.default_rng(1), c), gyro=None)
    with pytest.raises(sim2real.ContractError, match="'gyro' needs ObservationInputs.gyro"):
        sim2real.encode_observation(np, c, inp)


def test_env_and_runtime_observe_the_same(residual_task: Locomotion, tmp_path: Path) -> None:
    """One control step of the environment's ``observe`` and the runtime's ``PolicyController``.

    Its numpy gait and an IMU; the same bus readings, goals, command and IMU data.
    """
    task = residual_task
    doc = make_contract(task, "rsl_rl", task.observation_size()["state"], task.action_size)
    write_bundle(tmp_path, doc)
    info, qpos, qvel = task.reset(jax.random.PRNGKey(2))
    rng = np.random.default_rng(3)
    # A tilted torso turning: gravity in the torso frame and the gyro both non-trivial.
    roll = 0.2
    quat = np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
    qpos = np.array(qpos)
    fq = task.idx.free_qpos_adr
    qpos[fq + 3 : fq + 7] = quat
    gyro = np.array([0.3, -0.1, 0.25])
    sensordata = np.zeros(task.mj_model.nsensordata)
    sensordata[np.asarray(task.idx.gyro_adr)] = gyro
    q = np.asarray(task.home_q).reshape(-1) + rng.uniform(-0.05, 0.05, spec.NUM_JOINTS)
    action = rng.uniform(-1.0, 1.0, task.action_size).astype(np.float32)
    goal = np.asarray(task.control(info, action))
    phys = {
        "qpos": qpos,
        "qvel": np.asarray(qvel),
        "sensordata": sensordata,
        "feet": np.zeros((spec.NUM_LEGS, 3)),
        "read_q": q,
        "torque_sq": np.zeros(()),
    }
    obs_env = np.asarray(task.observe(info, action, goal, phys)[0]["state"])

    class Imu:
        def read(self) -> tuple[np.ndarray, np.ndarray]:
            return gyro, np.array([0.0, -math.sin(roll), -math.cos(roll)])

    ctrl = PolicyController(load_bundle(tmp_path, backend="numpy"), Imu())
    ctrl.reset(np.asarray(info["goal"]))
    ctrl.last_action = action.astype(np.float64)
    present = np.clip(np.round(q / spec.AX12_RAD_PER_TICK) + spec.AX12_CENTER_TICK, 0, 1023)
    goal_ticks = np.round(goal / spec.AX12_RAD_PER_TICK) + spec.AX12_CENTER_TICK
    command = np.asarray(info["command"], dtype=float)
    inp = ControlInput(0.0, task.config.ctrl_dt, _reading(present), goal_ticks, command)
    obs_rt = ctrl.observe(inp)
    assert obs_rt.dtype == np.float32 and obs_rt.shape == obs_env.shape
    np.testing.assert_allclose(obs_rt, obs_env, atol=ATOL_OBS_ENV_VS_RUNTIME, rtol=0)
    # The tick segments, the command, the phase and the IMU are closer still.
    feet = task.contract.slices["gait_feet"][0]
    rest = np.r_[0 : feet.start, feet.stop : obs_env.size]
    np.testing.assert_allclose(obs_rt[rest], obs_env[rest], atol=ATOL_OBS_JAX_VS_NUMPY, rtol=0)


# --------------------------------------------------------------------------------------------
# Actions: the one rule for IKT failure
# --------------------------------------------------------------------------------------------
def _beyond_the_limits(c: sim2real.Contract) -> np.ndarray:
    """A fallback pose outside the joint range on every joint of legs 0, 2, 4 (24,) [rad]."""
    legs = np.repeat([True, False] * 3, spec.JOINTS_PER_LEG)
    span = c.joint_upper - c.joint_lower
    beyond = np.where(np.arange(spec.NUM_JOINTS) % 2, c.joint_upper, c.joint_lower - span)
    return np.where(legs, beyond + 0.3 * span, c.default_pose)


def _far_action(rng: np.random.Generator) -> np.ndarray:
    """Full actions radially out on legs 0, 1, 2 (beyond reach), small ones on legs 3, 4, 5."""
    a = rng.uniform(-0.05, 0.05, (spec.NUM_LEGS, 3))
    for leg in range(3):
        a[leg, :2] = [math.cos(spec.LEG_AZIMUTH[leg]), math.sin(spec.LEG_AZIMUTH[leg])]
    return a.reshape(-1)


def test_ikt_failure_rule_is_the_same_in_sim_and_runtime(tmp_path: Path) -> None:
    task = Locomotion(_decoding_only(action_mode="foottip", foottip_action_scale=IKT_FAR))
    c = task.contract
    doc = make_contract(task, "rsl_rl", c.observation_size, c.action_size)
    write_bundle(tmp_path, doc)
    ctrl = PolicyController(load_bundle(tmp_path, backend="numpy"))
    info, _, _ = task.reset(jax.random.PRNGKey(0))
    fallback = _beyond_the_limits(c)
    action = _far_action(np.random.default_rng(4))

    targets = kinematics_np.body_dkt(c.default_pose) + IKT_FAR * action.reshape(6, 3)
    _, status = kinematics_np.body_ikt(targets, np.asarray(sim2real.FOOT_ORIENTATION))
    failed = status != kinematics_np.IKStatus.OK
    assert failed[:3].all() and not failed[3:].any()  # legs 0-2 out of reach, 3-5 solved

    info = dict(info, goal=jnp.asarray(fallback, jnp.float32))
    sim = np.asarray(task.control(info, action))
    ctrl.goal = fallback.copy()
    robot = ctrl.goal_from_action(action)
    np.testing.assert_allclose(robot, sim, atol=ATOL_GOAL_SIM_VS_RUNTIME, rtol=0)
    for goal in (sim, robot):
        assert np.all(goal >= c.joint_lower - 1e-6) and np.all(goal <= c.joint_upper + 1e-6)
    kept = np.repeat(failed, spec.JOINTS_PER_LEG)
    clipped = np.clip(fallback, c.joint_lower, c.joint_upper)
    np.testing.assert_allclose(robot[kept], clipped[kept], atol=0)  # legs 0, 2 beyond: clipped
    assert not np.allclose(clipped[:4], fallback[:4])  # the fallback really was outside
    np.testing.assert_allclose(sim[kept], clipped[kept], atol=ATOL_GOAL_SIM_VS_RUNTIME)


def test_residual_ikt_failure_keeps_the_gaits_goal(tmp_path: Path) -> None:
    task = Locomotion(_decoding_only(action_mode="residual", foottip_action_scale=IKT_FAR))
    c = task.contract
    write_bundle(tmp_path, make_contract(task, "rsl_rl", c.observation_size, c.action_size))
    ctrl = PolicyController(load_bundle(tmp_path, backend="numpy"))
    info, _, _ = task.reset(jax.random.PRNGKey(1))
    gait_goal = _beyond_the_limits(c)
    action = _far_action(np.random.default_rng(5))
    info = dict(info, gait=info["gait"]._replace(q_goal=jnp.asarray(gait_goal, jnp.float32)))
    sim = np.asarray(task.control(info, action))
    ctrl.gait_state = jax.tree.map(np.asarray, info["gait"])
    ctrl.gait_goal = gait_goal.copy()
    robot = ctrl.goal_from_action(action)
    np.testing.assert_allclose(robot, sim, atol=ATOL_GOAL_SIM_VS_RUNTIME, rtol=0)
    kept = np.repeat(np.arange(spec.NUM_LEGS) < 3, spec.JOINTS_PER_LEG)
    clipped = np.clip(gait_goal, c.joint_lower, c.joint_upper)
    np.testing.assert_allclose(robot[kept], clipped[kept], atol=0)


@pytest.mark.parametrize("mode", ["joint", "joint_absolute"])
def test_joint_modes_clip_to_the_joint_range_on_both_sides(mode: str) -> None:
    task = Locomotion(_decoding_only(action_mode=mode))
    c = task.contract
    info, _, _ = task.reset(jax.random.PRNGKey(0))
    action = np.random.default_rng(6).uniform(-4.0, 4.0, c.action_size).astype(np.float32)
    sim = np.asarray(task.control(info, action))
    robot = sim2real.decode_action(np, c, action.astype(np.float64))
    np.testing.assert_allclose(robot, sim, atol=ATOL_GOAL_SIM_VS_RUNTIME, rtol=0)
    assert np.all(robot >= c.joint_lower) and np.all(robot <= c.joint_upper)
    if mode == "joint_absolute":  # goals of +-4 rad: the clip really acted
        assert np.any(robot == c.joint_upper) and np.any(robot == c.joint_lower)
