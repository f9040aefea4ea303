"""Tests of deploy.bundle: contract validation, numpy and ONNX evaluators, observations as the env.

The bundle fixture is written here with numpy (a random MLP) around the contract that
:func:`training.export.contract` derives from an :class:`envs.locomotion.Locomotion` task, so the
runtime's reader is checked against the exporter's writer and the observation against the
environment's own ``observe``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deploy.bundle import BundleError, NumpyPolicy, load_bundle, parse_contract
from deploy.controllers import ControlInput, ObservationBuilder, PolicyController
from deploy.feedback import Reading
from deploy.safety import SafetyFilter
from hantr_rl import spec

ATOL_OBS_VS_ENV = 1e-5
"""Observation of the runtime vs the environment's (float32 in the env)."""
ATOL_NUMPY_VS_ONNX = 1e-4
"""Action of the numpy evaluator vs onnxruntime (float32 kernels, different summation order)."""
ATOL_NUMPY_VS_REFERENCE = 1e-5
"""Numpy evaluator (float64 inside, float32 out) vs the exporter's float64 reference."""
HIDDEN = (32, 16)


@pytest.fixture(scope="module")
def task() -> Any:
    from envs.locomotion import Locomotion, LocomotionConfig, NoiseConfig

    return Locomotion(
        LocomotionConfig(use_imu=False, noise=NoiseConfig(joint_ticks=0.0, gyro=0.0, gravity=0.0))
    )


def _weights(n_in: int, n_out: int, activation: str, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    sizes = (n_in, *HIDDEN, n_out)
    out: dict[str, np.ndarray] = {
        "obs_mean": rng.normal(0.0, 0.1, n_in),
        "obs_std": rng.uniform(0.5, 2.0, n_in),
        "activation": np.array(activation),
    }
    for k in range(len(sizes) - 1):
        out[f"W{k}"] = rng.normal(0.0, 1.0 / math.sqrt(sizes[k]), (sizes[k], sizes[k + 1]))
        out[f"b{k}"] = rng.normal(0.0, 0.1, sizes[k + 1])
    return out


def write_bundle(
    root: Path, contract: dict[str, Any], activation: str = "elu", onnx: bool = False
) -> dict[str, np.ndarray]:
    """A bundle directory with a random MLP of the contract's sizes; returns the weights."""
    root.mkdir(parents=True, exist_ok=True)
    weights = _weights(contract["observation"]["size"], contract["action"]["size"], activation)
    np.savez(root / "policy.npz", **weights)
    (root / "contract.json").write_text(json.dumps(contract))
    if onnx:
        from training.export import onnx_from_weights

        onnx_from_weights(weights, root / "policy.onnx")
    return weights


@pytest.fixture(scope="module")
def contract(task: Any) -> dict[str, Any]:
    from training.export import contract as make_contract

    size = sum(s.size for s in task.observation_layout())
    return make_contract(task, "rsl_rl", size, task.action_size)


def test_exported_contract_parses(contract: dict[str, Any], task: Any) -> None:
    c = parse_contract(contract)
    assert c.observation_size == sum(s.size for s in task.observation_layout())
    assert [s.name for s in c.segments] == [s.name for s in task.observation_layout()]
    assert c.action_mode == "joint"
    np.testing.assert_array_equal(c.default_pose, np.asarray(task.home_q).reshape(-1))
    np.testing.assert_array_equal(c.default_pose, spec.HOME_JOINT_ANGLES)
    assert not c.needs_imu
    # The bus schedule the simulator trained under travels with the policy.
    assert c.bus_schedule is not None and c.bus_schedule.name == task.schedule.name
    np.testing.assert_array_equal(c.bus_schedule.read, task.schedule.read)
    old = {k: v for k, v in contract.items() if k != "bus_schedule"}
    assert parse_contract(old).bus_schedule is None  # bundles exported before it


@pytest.mark.parametrize("activation", ["elu", "tanh", "relu"])
def test_numpy_policy_matches_the_exporters_reference(
    tmp_path: Path, contract: dict[str, Any], activation: str
) -> None:
    from training.export import mlp_forward

    weights = write_bundle(tmp_path, contract, activation)
    policy = NumpyPolicy(tmp_path / "policy.npz")
    obs = np.random.default_rng(1).normal(0.0, 1.0, (8, contract["observation"]["size"]))
    np.testing.assert_allclose(
        policy(obs), mlp_forward(weights, obs), atol=ATOL_NUMPY_VS_REFERENCE, rtol=0
    )
    np.testing.assert_allclose(policy(obs[0]), policy(obs[:1])[0], atol=0, rtol=0)


def test_onnx_matches_numpy(tmp_path: Path, contract: dict[str, Any]) -> None:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    write_bundle(tmp_path, contract, "elu", onnx=True)
    onnx_bundle = load_bundle(tmp_path, backend="onnx")
    numpy_bundle = load_bundle(tmp_path, backend="numpy")
    assert onnx_bundle.policy.backend == "onnxruntime"
    assert load_bundle(tmp_path).policy.backend == "onnxruntime"  # auto prefers ONNX
    obs = np.random.default_rng(2).normal(0.0, 1.0, (16, contract["observation"]["size"]))
    np.testing.assert_allclose(
        onnx_bundle.policy(obs), numpy_bundle.policy(obs), atol=ATOL_NUMPY_VS_ONNX, rtol=0
    )
    np.testing.assert_allclose(
        onnx_bundle.policy(obs[3]), numpy_bundle.policy(obs[3]), atol=ATOL_NUMPY_VS_ONNX, rtol=0
    )


def test_auto_falls_back_to_numpy_without_onnx_file(tmp_path: Path, contract: dict) -> None:
    write_bundle(tmp_path, contract)
    assert load_bundle(tmp_path).policy.backend == "numpy"
    with pytest.raises(BundleError, match="ONNX"):
        load_bundle(tmp_path, backend="onnx")


def test_observation_matches_the_environment(task: Any, contract: dict[str, Any]) -> None:
    import jax

    info, qpos, qvel = task.reset(jax.random.PRNGKey(3))
    rng = np.random.default_rng(4)
    q = np.asarray(task.home_q).reshape(-1) + rng.uniform(-0.3, 0.3, spec.NUM_JOINTS)
    action = rng.uniform(-1.0, 1.0, task.action_size)
    goal = np.asarray(task.control(info, action))
    phys = {
        "qpos": np.asarray(qpos),
        "qvel": np.asarray(qvel),
        "sensordata": np.zeros(task.mj_model.nsensordata),
        "feet": np.zeros((spec.NUM_LEGS, 3)),
        "read_q": q,
        "torque_sq": np.zeros(()),
    }
    obs_env = np.asarray(task.observe(info, action, goal, phys)[0]["state"])
    builder = ObservationBuilder(parse_contract(contract))
    present = np.clip(np.round(q / spec.AX12_RAD_PER_TICK) + spec.AX12_CENTER_TICK, 0, 1023)
    goal_ticks = np.round(goal / spec.AX12_RAD_PER_TICK) + spec.AX12_CENTER_TICK
    obs = builder.build(present, goal_ticks, action, np.asarray(info["command"]))
    np.testing.assert_allclose(obs, obs_env, atol=ATOL_OBS_VS_ENV, rtol=0)
    # The clock advances 2 pi f dt per observation.
    second = builder.build(present, goal_ticks, action, np.asarray(info["command"]))
    c = parse_contract(contract)
    phase = 2 * (2 * math.pi * c.gait_frequency * c.control_period)
    k = sum(s.size for s in c.segments[: [s.name for s in c.segments].index("gait_phase")])
    np.testing.assert_allclose(second[k : k + 2], [math.sin(phase), math.cos(phase)], atol=1e-6)


def _reading(ticks: np.ndarray) -> Reading:
    n = spec.NUM_JOINTS
    return Reading(
        t=0.0,
        present_ticks=ticks.astype(np.int64),
        velocity=np.zeros(n),
        load=np.zeros(n),
        temperature=np.full(n, 30.0),
        voltage=np.full(n, 12.0),
        fresh=np.ones(n, bool),
        age=np.zeros(n),
    )


def test_goals_come_back_in_servo_id_order(tmp_path: Path, contract: dict[str, Any]) -> None:
    """Observations and goals are in servo ID order; a permuted ``servo_ids`` is refused."""
    perm = [int(i) for i in np.random.default_rng(5).permutation(spec.NUM_JOINTS)]
    with pytest.raises(BundleError, match="servo_ids must be 0..23 in order"):
        parse_contract(dict(contract, servo_ids=perm))
    ticks = np.arange(spec.NUM_JOINTS) + 500.0
    obs = ObservationBuilder(parse_contract(contract)).build(
        ticks, ticks, np.zeros(spec.NUM_JOINTS), np.zeros(3)
    )
    scale = contract["observation"]["segments"][0]["scale"]
    home = spec.rad_to_ticks(spec.HOME_JOINT_ANGLES)
    np.testing.assert_allclose(obs[: spec.NUM_JOINTS], (ticks - home) * scale, atol=0)
    write_bundle(tmp_path, contract)
    ctrl = PolicyController(load_bundle(tmp_path))
    ctrl.reset(np.zeros(spec.NUM_JOINTS))
    inp = ControlInput(0.0, 0.02, _reading(ticks), ticks.astype(np.int64), np.zeros(3))
    np.testing.assert_array_equal(ctrl.act(inp), ctrl.goal)


def test_joint_action_maps_like_the_environment(tmp_path: Path, contract: dict, task: Any) -> None:
    import jax

    write_bundle(tmp_path, contract)
    ctrl = PolicyController(load_bundle(tmp_path))
    info, _, _ = task.reset(jax.random.PRNGKey(0))
    action = np.random.default_rng(6).uniform(-1.5, 1.5, spec.NUM_JOINTS)
    # The runtime's safety filter after the decoding, as the simulator's control does.
    filt = SafetyFilter(period=task.config.ctrl_dt)
    filt.reset(np.asarray(info["goal"], dtype=float))
    robot = filt.filter(ctrl.goal_from_action(action))
    np.testing.assert_allclose(robot, np.asarray(task.control(info, action)), atol=1e-6)
    assert filt.clipped > 0  # the rate limit acted on both sides


def test_foottip_zero_action_is_the_home_pose(tmp_path: Path, contract: dict) -> None:
    c = json.loads(json.dumps(contract))
    c["action"].update(mode="foottip", size=3 * spec.NUM_LEGS, scale=0.05)
    for seg in c["observation"]["segments"]:
        if seg["name"] == "last_action":
            seg["size"] = 3 * spec.NUM_LEGS
    c["observation"]["size"] = sum(s["size"] for s in c["observation"]["segments"])
    write_bundle(tmp_path, c)
    ctrl = PolicyController(load_bundle(tmp_path))
    ctrl.reset(np.zeros(spec.NUM_JOINTS))
    np.testing.assert_allclose(
        ctrl.goal_from_action(np.zeros(18)), spec.HOME_JOINT_ANGLES, atol=1e-9
    )


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda c: c.update(format_version=2),
            r"format_version 2 is not one this code reads \(1\)",
        ),
        (lambda c: c.update(format_version="1"), "re-export the bundle with this hantr-rl"),
        (lambda c: c.update(format="other"), "format must be"),
        (
            lambda c: c["observation"]["segments"].append(
                {"name": "lidar", "size": 3, "scale": 1.0, "description": ""}
            ),
            "unknown observation",
        ),
        (lambda c: c["observation"].update(size=5), "not the sum"),
        (lambda c: c["action"].update(mode="torque"), "action.mode"),
        (lambda c: c.update(servo_ids=list(range(23))), "servo_ids"),
        (lambda c: c.pop("default_pose"), "default_pose"),
        (lambda c: c["bus_schedule"].update(period=0.05), "bus_schedule.period"),
        (lambda c: c["bus_schedule"].update(order=[0] * 24), "bus_schedule"),
    ],
)
def test_bad_contracts_say_what_is_wrong(contract: dict, change: Any, message: str) -> None:
    c = json.loads(json.dumps(contract))
    change(c)
    with pytest.raises(BundleError, match=message):
        parse_contract(c)


def test_imu_segments_need_an_imu_source(contract: dict) -> None:
    c = json.loads(json.dumps(contract))
    c["observation"]["segments"] += [
        {"name": "gyro", "size": 3, "scale": 0.5, "description": ""},
        {"name": "gravity", "size": 3, "scale": 1.0, "description": ""},
    ]
    c["observation"]["size"] += 6
    with pytest.raises(BundleError, match="no IMU"):
        ObservationBuilder(parse_contract(c))

    class Imu:
        def read(self) -> tuple[np.ndarray, np.ndarray]:
            return np.array([0.2, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])

    obs = ObservationBuilder(parse_contract(c), Imu()).build(
        np.full(24, 512.0), np.full(24, 512.0), np.zeros(24), np.zeros(3)
    )
    np.testing.assert_allclose(obs[-6:], [0.1, 0, 0, 0, 0, -1], atol=1e-7)


def test_missing_files_and_mismatched_network(tmp_path: Path, contract: dict) -> None:
    with pytest.raises(BundleError, match="no contract.json"):
        load_bundle(tmp_path)
    c = json.loads(json.dumps(contract))
    write_bundle(tmp_path, c)
    (tmp_path / "policy.npz").unlink()
    with pytest.raises(BundleError, match="numpy policy"):
        load_bundle(tmp_path, backend="numpy")
    c["action"]["size"] = 24
    weights = _weights(c["observation"]["size"], 12, "elu")
    np.savez(tmp_path / "policy.npz", **weights)
    with pytest.raises(BundleError, match="actions"):
        load_bundle(tmp_path, backend="numpy")
    weights["activation"] = np.array("swish")
    np.savez(tmp_path / "policy.npz", **weights)
    with pytest.raises(BundleError, match="activation"):
        load_bundle(tmp_path, backend="numpy")


def test_policy_runs_on_the_virtual_bus_within_the_limits(tmp_path: Path, contract: dict) -> None:
    from deploy.bus import Bus
    from deploy.cli import main
    from deploy.runtime import Runtime, RuntimeConfig
    from deploy.virtual_bus import VirtualBus

    write_bundle(tmp_path, contract)
    bundle = load_bundle(tmp_path, backend="numpy")
    ctrl = PolicyController(bundle)
    with VirtualBus(seed=0) as vbus:
        with Bus.open(vbus.path) as bus:
            rt = Runtime(bus, ctrl, RuntimeConfig(home_ramp_time=0.3, sit_ramp_time=0.5))
            summary = rt.run(duration=1.0)
        # The command-line path: load, build, read, evaluate, print; no torque.
        assert (
            main(
                [
                    "--port",
                    vbus.path,
                    "--policy",
                    str(tmp_path),
                    "--dry-run",
                    "--duration",
                    "0.3",
                    "--backend",
                    "numpy",
                ]
            )
            == 0
        )
    assert summary.stop_reason == "duration"
    assert summary.cycles > 0.7 * 1.0 / bundle.contract.control_period
    assert np.all(ctrl.last_action != 0.0)  # the policy ran
