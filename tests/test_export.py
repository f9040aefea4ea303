"""Export: the bundle's contract comes from the task, and its policy equals the trained one.

Parity: the numpy evaluation of ``policy.npz`` (float64) and the ONNX model (float32, through
onnxruntime) against the training-time rsl_rl actor (torch, float32) on 1000 observations,
within ``PARITY_ATOL``. The run is two tiny iterations, enough for the observation normaliser to
hold non-trivial statistics that the export must fold in.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from envs.locomotion import Locomotion
from envs.servo import (
    CALIBRATION_FORMAT,
    CALIBRATION_VERSION,
    ServoCalibration,
    ServoParams,
    read_calibration,
)
from hantr_rl import spec
from training import export
from training.config import load_config
from training.run import train

PARITY_ATOL = 1e-5
N_OBS = 1000
TINY = [
    "num_envs=4",
    "iterations=2",
    "rsl_rl.num_steps_per_env=8",
    "env.episode_length=12",
    # A tiny threshold fit: one speed, two directions (one to fit, one to score), flat.
    "thresholds.foottip_speeds=[0.3]",
    "thresholds.terrains=[flat]",
    "thresholds.directions=2",
    "thresholds.seconds=2.0",
    "thresholds.fit_steps=20",
    "thresholds.detector_steps=50",
]


CALIBRATION = ServoCalibration(servo=ServoParams(compliance_slope=40.0), joint_damping=0.03)
"""The tiny run trains on a fitted servo (``env.servo_params``), as after ``training.sysid``."""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    servo = root / "servo.json"
    servo.write_text(
        json.dumps(
            {
                "format": CALIBRATION_FORMAT,
                "format_version": CALIBRATION_VERSION,
                "calibration": CALIBRATION.to_json(),
            }
        )
    )
    cfg = load_config(None, [*TINY, f"env.servo_params={servo}"])
    run_dir = root / "run"
    train(cfg, run_dir, progress=False)  # export_bundle=True: writes run_dir/bundle
    return run_dir, cfg


@pytest.fixture(scope="module")
def observations(run):
    """Observations in the policy's input range: recorded ones, spread around their mean."""
    _, cfg = run
    from envs.batch_env import BatchLocomotion

    env = BatchLocomotion(8, cfg.env, seed=5)
    obs = [env.reset()["state"]]
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs.append(env.step(rng.uniform(-1, 1, (8, env.task.action_size))).obs["state"])
    base = np.concatenate(obs)
    pick = base[rng.integers(0, len(base), N_OBS)]
    return (pick + 0.1 * rng.normal(size=pick.shape)).astype(np.float32)


def test_bundle_files_and_contract(run):
    run_dir, cfg = run
    bundle = run_dir / "bundle"
    assert sorted(p.name for p in bundle.iterdir()) == sorted(
        [
            export.CONTRACT_FILE,
            export.NUMPY_FILE,
            export.ONNX_FILE,
            export.THRESHOLD_FILE,
            export.DETECTOR_FILE,
            export.CALIBRATION_FILE,
        ]
    )
    doc = json.loads((bundle / export.CONTRACT_FILE).read_text())
    assert doc["strike_detector"] == export.DETECTOR_FILE
    from hantr_rl.strike_detector import StrikeDetector

    assert StrikeDetector.load(bundle / export.DETECTOR_FILE).bus_schedule == "runtime"
    task = Locomotion(cfg.env)
    layout = task.observation_layout()
    assert doc["format"] == "hantr-bundle" and doc["format_version"] == 1
    assert doc["control_period"] == cfg.env.ctrl_dt
    assert doc["servo_ids"] == list(spec.SERVO_IDS)
    np.testing.assert_array_equal(doc["default_pose"], task.home_q.reshape(-1))
    np.testing.assert_array_equal(doc["joint_lower"], task.goal_lo)
    np.testing.assert_array_equal(doc["joint_upper"], task.goal_hi)
    assert doc["observation"]["size"] == task.observation_size()["state"]
    assert [s["name"] for s in doc["observation"]["segments"]] == [s.name for s in layout]
    assert [s["scale"] for s in doc["observation"]["segments"]] == [s.scale for s in layout]
    foot = cfg.env.action_mode in ("foottip", "residual")
    assert doc["action"] == {
        "mode": cfg.env.action_mode,
        "size": task.action_size,
        "scale": cfg.env.foottip_action_scale if foot else cfg.env.joint_action_scale,
        "clip": [-1.0, 1.0],
    }
    if cfg.env.action_mode == "residual":
        assert doc["gait"]["stride"] == task.gait_params.stride
    assert doc["command"] == {
        "max_speed": cfg.env.command.max_speed,
        "max_yaw_rate": cfg.env.command.max_yaw_rate,
    }
    assert doc["gait_phase"] == {"frequency": cfg.env.gait_frequency}
    assert doc["threshold_model"] == export.THRESHOLD_FILE
    assert doc["policy"] == {"onnx": "policy.onnx", "numpy": "policy.npz"}
    assert set(doc["versions"]) >= {"hantr_rl", "python", "torch", "rsl-rl-lib"}


def test_numpy_policy_matches_training_policy(run, observations):
    run_dir, cfg = run
    _, policy, _ = export.training_policy(run_dir)
    weights = dict(np.load(run_dir / "bundle" / export.NUMPY_FILE))
    assert str(weights["activation"]) == "elu"
    assert not np.allclose(weights["obs_mean"], 0.0)  # the normaliser was folded in
    got = export.mlp_forward(weights, observations)
    want = policy(observations)
    assert got.shape == (N_OBS, Locomotion(cfg.env).action_size)
    np.testing.assert_allclose(got, want, atol=PARITY_ATOL, rtol=0)


def test_onnx_policy_matches_training_policy(run, observations):
    ort = pytest.importorskip("onnxruntime")
    run_dir, _ = run
    _, policy, weights = export.training_policy(run_dir)
    sess = ort.InferenceSession(str(run_dir / "bundle" / export.ONNX_FILE))
    assert [i.name for i in sess.get_inputs()] == ["obs"]
    assert [o.name for o in sess.get_outputs()] == ["actions"]
    got = sess.run(["actions"], {"obs": observations})[0]
    np.testing.assert_allclose(got, policy(observations), atol=PARITY_ATOL, rtol=0)
    # The helper-API builder (used for Brax runs) computes the same function.
    pytest.importorskip("onnx")
    path = run_dir.parent / "helper.onnx"
    export.onnx_from_weights(weights, path)
    got = ort.InferenceSession(str(path)).run(["actions"], {"obs": observations})[0]
    np.testing.assert_allclose(got, policy(observations), atol=PARITY_ATOL, rtol=0)


def test_export_is_atomic_and_refuses_to_overwrite(run, tmp_path):
    run_dir, _ = run
    out = tmp_path / "b"
    export.export_run(run_dir, out)
    with pytest.raises(FileExistsError):
        export.export_run(run_dir, out)
    before = (out / export.NUMPY_FILE).read_bytes()
    assert export.main([str(run_dir), "--out", str(out), "--overwrite"]) == 0
    assert (out / export.NUMPY_FILE).read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]  # no temporary directories left
    assert export.main([str(tmp_path / "not_a_run")]) == 2


def test_run_fits_thresholds_into_the_bundle(run):
    """train.py fits strike thresholds after the policy; the robot's tools find them."""
    from deploy.bundle import load_bundle
    from deploy.cli import threshold_file
    from hantr_rl.thresholds import FEATURE_NAMES, ThresholdModel
    from training import strikes

    run_dir, cfg = run
    report = json.loads((run_dir / strikes.REPORT_FILE).read_text())
    assert report["features"] == list(FEATURE_NAMES)
    rows = report["held_out"]
    assert {(r["terrain"], r["foottip_speed"], r["threshold"]) for r in rows} == {
        ("flat", 0.3, "table6"),
        ("flat", 0.3, "learned"),
    }
    assert all(r["touchdowns"] > 0 for r in rows)
    bundle = load_bundle(run_dir / "bundle", backend="numpy")
    assert threshold_file(run_dir / "bundle") == bundle.threshold_file
    model = ThresholdModel.load(bundle.threshold_file)
    np.testing.assert_array_equal(model.weights, report["weights"])
    # The tripod gait's runtime controller takes it.
    from deploy.controllers import TripodGaitController

    TripodGaitController(threshold_model=model)


def test_a_calibrated_run_fits_its_strikes_on_and_ships_its_calibration(run, tmp_path):
    """The strike data and the bundle follow the run's ``env.servo_params`` (issue 16)."""
    from deploy.bundle import BundleError, load_bundle
    from hantr_rl.config import ConfigError
    from training import strikes

    run_dir, cfg = run
    report = json.loads((run_dir / strikes.REPORT_FILE).read_text())
    assert report["servo_params"] == cfg.env.servo_params
    # The strike data's robots are randomised about the calibration, as the policy's were.
    data_cfg = strikes.rollout_config({}, None, cfg.env.servo_params)
    assert data_cfg.calibration == CALIBRATION
    assert Locomotion(data_cfg).servo_base.compliance_slope == 40.0
    bundle = load_bundle(run_dir / "bundle", backend="numpy")
    assert bundle.contract.servo_calibration == export.CALIBRATION_FILE
    assert read_calibration(bundle.calibration_file) == CALIBRATION
    # A bundle without its calibration file is refused, saying what is missing.
    broken = tmp_path / "b"
    export.export_run(run_dir, broken)
    (broken / export.CALIBRATION_FILE).unlink()
    with pytest.raises(BundleError, match="servo calibration"):
        load_bundle(broken, backend="numpy")
    # Exporting a run whose calibration file is gone says so, and writes no bundle.
    moved = tmp_path / "run"
    shutil.copytree(run_dir, moved, ignore=shutil.ignore_patterns("bundle"))
    config = moved / "config.yaml"
    config.write_text(config.read_text().replace(cfg.env.servo_params, str(tmp_path / "gone")))
    with pytest.raises(ConfigError, match="no such servo calibration"):
        export.export_run(moved, tmp_path / "none")
    assert export.main([str(moved), "--out", str(tmp_path / "none")]) == 2
    assert not (tmp_path / "none").exists()
