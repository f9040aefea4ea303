"""Tests of :mod:`experiments.compare`, the learned-vs-tripod benchmark, at a tiny size.

One gait-only run of the command line (two seeds, under a second of walking) checks the report
files and that the tripod gait moves forward; a hand-built bundle whose network always outputs
zero (the home pose) checks that the learned controller drives the task through the contract.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from envs import batch_controllers
from envs.contract_task import check_contract
from envs.locomotion import Locomotion, LocomotionConfig
from experiments import compare
from hantr_rl import spec
from hantr_rl.gait import GaitParams, table6_threshold
from training import export

SPEED = 0.15
"""Commanded forward speed of the tiny runs [m/s]."""
MIN_SPEED_FRACTION = 0.3
"""The tripod gait must reach this fraction of its commanded speed even in a 0.8 s run."""
STANDING_SPEED = 0.03
"""A policy that holds the home pose drifts by less than this [m/s]."""
SUPPORT_SPEED_TOL = 1e-12
"""Relative agreement of the gait's support speed with the commanded speed."""


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("compare")
    argv = ["--seeds", "2", "--seconds", "0.8", "--warmup", "0.2", "--speeds", str(SPEED)]
    argv += ["--terrains", "flat", "--out", str(out), "--nthread", "1"]
    assert compare.main(argv) == 0
    return out


def test_one_controller_alone_walks_the_same_robots(report: Path, tmp_path: Path) -> None:
    argv = ["--seeds", "2", "--seconds", "0.8", "--warmup", "0.2", "--speeds", str(SPEED)]
    argv += ["--terrains", "flat", "--out", str(tmp_path), "--nthread", "1"]
    assert compare.main([*argv, "--only", "non_adaptive"]) == 0
    alone, together = (
        {(r["controller"], r["metric"]): r["mean"] for r in _rows(d)} for d in (tmp_path, report)
    )
    assert {c for c, _ in alone} == {"non_adaptive"}
    assert alone == {k: v for k, v in together.items() if k[0] == "non_adaptive"}
    assert compare.main([*argv, "--only", "learned"]) == 2  # no --bundle: no such controller


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv") as f:
        return list(csv.DictReader(f))


def test_report_files_and_rows(report: Path) -> None:
    names = {p.name for p in report.iterdir()}
    assert {"results.md", "results.csv", "torso_height.png", "compare_speed.png"} <= names
    assert not [n for n in names if n.startswith(".")]  # no temporary file left
    with open(report / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * len(compare.METRICS)  # three gaits, one terrain, one speed
    speed = {r["controller"]: float(r["mean"]) for r in rows if r["metric"] == "speed"}
    assert speed["tripod"] > MIN_SPEED_FRACTION * SPEED
    assert speed["tripod_thesis"] > MIN_SPEED_FRACTION * SPEED
    assert speed["non_adaptive"] > MIN_SPEED_FRACTION * SPEED
    # The non-adaptive gait has no detector: its strike metrics are n/a, not zeros.
    recall = {r["controller"]: r["mean"] for r in rows if r["metric"] == "recall"}
    assert recall["non_adaptive"] == "nan"
    md = (report / "results.md").read_text()
    assert "## flat" in md and "0.424" in md  # the thesis's maximum speed beside ours


def test_thesis_loop_tripod_runs_table6_on_its_loop_and_says_what_it_cannot_walk() -> None:
    base = LocomotionConfig(init_yaw=0.0)
    ctrl = batch_controllers.GaitController("tripod_thesis")
    cfg = ctrl.config(base)
    assert (cfg.bus_schedule, cfg.ctrl_dt) == ("thesis", spec.CONTROL_PERIOD)
    assert ctrl.cannot_walk(base, SPEED) is None
    params = ctrl._params(cfg, SPEED)
    assert params.strike_table == "thesis"
    assert params.resolved_threshold_ticks == pytest.approx(table6_threshold(params.foottip_speed))
    # At 0.3 m/s one 50 ms period's step would exceed the lift: not run, and why.
    why = ctrl.cannot_walk(base, 0.3)
    assert why is not None and "lift_height" in why
    # The environment's tripod follows the runtime loop's table.
    tripod = batch_controllers.GaitController("tripod")
    assert tripod._params(tripod.config(base), 0.3).strike_table == base.bus_schedule
    args = compare.parse_args(["--seeds", "2"])
    md = compare.markdown([], args, {("tripod_thesis", 0.3): why})
    assert "## Not run" in md and "`tripod_thesis` at 0.3 m/s" in md


def test_gait_speed_mapping() -> None:
    for mode in batch_controllers.GAIT_MODES.values():
        for v in (0.05, 0.2, 0.35):
            p = GaitParams.for_body_speed(v, mode=mode, direction=1.0)
            assert p.support_speed() == pytest.approx(v, rel=SUPPORT_SPEED_TOL)
            assert p.mode == mode and p.direction == 1.0
    with pytest.raises(ValueError, match="must be > 0"):
        GaitParams.for_body_speed(0.0)
    with pytest.raises(ValueError, match="stride 0"):
        GaitParams.for_body_speed(0.1, stride=0.0)


def _zero_bundle(path: Path, task: Locomotion) -> Path:
    """A bundle whose 2-layer network outputs exactly zero: hold the home pose."""
    n, a = task.observation_size()["state"], task.action_size
    path.mkdir()
    c = export.contract(task, "rsl_rl", n, a)
    c["policy"] = {"numpy": "policy.npz"}
    (path / "contract.json").write_text(json.dumps(c))
    rng = np.random.default_rng(0)
    np.savez(
        path / "policy.npz",
        obs_mean=np.zeros(n),
        obs_std=np.ones(n),
        W0=rng.normal(size=(n, 8)),
        b0=np.zeros(8),
        W1=np.zeros((8, a)),
        b1=np.zeros(a),
        activation=np.array("elu"),
    )
    return path


def test_learned_controller_runs_through_the_contract(tmp_path: Path) -> None:
    task = Locomotion(LocomotionConfig(use_imu=False))
    ctrl = batch_controllers.LearnedController(_zero_bundle(tmp_path / "bundle", task))
    base = LocomotionConfig(init_yaw=0.0, episode_length=100)
    cfg = ctrl.config(base)
    assert cfg.use_imu is False and cfg.action_mode == "joint"
    trace = compare.run_batch(ctrl, base, np.full(2, SPEED), 40, seed=1, nthread=1)
    per = compare.episode_metrics(trace, warmup=10)
    assert np.all(np.abs(per["speed"]) < STANDING_SPEED)
    assert np.all(per["falls"] == 0)
    assert np.all(np.isnan(per["precision"]))  # a policy without a detector


def test_contract_mismatch_is_refused(tmp_path: Path) -> None:
    task = Locomotion(LocomotionConfig(use_imu=False))
    bundle = batch_controllers.LearnedController(_zero_bundle(tmp_path / "bundle", task)).contract
    with pytest.raises(ValueError, match="observation layout"):
        check_contract(bundle, Locomotion(LocomotionConfig(use_imu=True)))


BUS_SECONDS = 2.0
"""Walking time of the tiny runtime run on the virtual bus [s] (real time)."""
READ_FAILURE_FRACTION = 0.05
"""Failed reads allowed per cycle in the real-time run: the virtual robot steps MuJoCo in real
time on a shared 2-core machine, so a late reply can happen (seen: 1 in ~100 cycles with other
jobs running), and the runtime holds through it by design; a broken bus path fails every read."""
GRAVITY_TOL = 0.05
"""A robot standing on flat ground sees gravity within this of (0, 0, -1) in its torso frame."""


def test_runtime_on_the_virtual_bus_walks_and_is_scored() -> None:
    from envs.virtual_robot import MujocoBackend, VirtualRobot
    from experiments import compare_bus

    run = compare_bus.run_on_bus("tripod", SPEED, BUS_SECONDS)
    m = compare_bus.bus_metrics(run, warmup=0.5)
    assert m["speed"] > MIN_SPEED_FRACTION * SPEED and m["falls"] == 0.0
    assert run.summary.bulk_read and run.summary.cycles > 0
    assert run.summary.read_failures <= READ_FAILURE_FRACTION * run.summary.cycles
    # The stand-in IMU of the virtual robot: level torso, gravity straight down.
    robot = VirtualRobot(MujocoBackend(initial="home"))
    gyro, gravity = compare_bus.SimImu(robot).read()
    np.testing.assert_allclose(gravity, [0.0, 0.0, -1.0], atol=GRAVITY_TOL)
    assert gyro.shape == (3,)


def test_thresholds_experiment_fits_scores_and_saves(tmp_path: Path) -> None:
    from experiments import thresholds as exp
    from hantr_rl import thresholds as th

    argv = ["--speeds", "0.3", "--terrains", "flat", "--directions", "2", "--seconds", "2"]
    assert exp.main([*argv, "--fit-steps", "50", "--out", str(tmp_path)]) == 0
    model = th.ThresholdModel.load(tmp_path / "threshold_model.npz")
    assert model.weights.shape == (th.NUM_FEATURES,)
    with open(tmp_path / "results.csv") as f:
        rows = {r["threshold"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"Table 6", "learned"}
    # Both detectors were scored on the same held-out descents.
    assert float(rows["learned"]["detections"]) >= 1
    assert (tmp_path / "thresholds.png").is_file() and (tmp_path / "report.md").is_file()


def test_constant_learned_thresholds_reproduce_the_fixed_table() -> None:
    from hantr_rl import thresholds as th
    from hantr_rl.gait import strike_threshold

    base = LocomotionConfig(init_yaw=0.0, episode_length=100)
    speeds = np.full(2, SPEED)
    fixed = compare.run_batch(batch_controllers.GaitController("tripod"), base, speeds, 60, seed=2)
    foottip = GaitParams.for_body_speed(SPEED).foottip_speed
    # ``tripod`` follows the table made for the environment's loop.
    model = th.ThresholdModel.constant(strike_threshold(foottip, base.bus_schedule))
    learned = compare.run_batch(
        batch_controllers.GaitController("tripod_learned_thr", model), base, speeds, 60, seed=2
    )
    np.testing.assert_array_equal(learned.detected, fixed.detected)
    np.testing.assert_allclose(learned.torso_xy, fixed.torso_xy, atol=1e-9)
    # A strike is scored against the feet at the reading it came from: the contact recorded
    # after the previous step, not after the step the strike commanded (no episode ended here).
    assert not fixed.done.any()
    np.testing.assert_array_equal(fixed.read_contact[1:], fixed.contact[:-1])


def test_residual_bundle_walks_its_gait(tmp_path: Path) -> None:
    """A residual bundle with zero output is its gait: ``learned`` equals ``learned_gait``."""
    gait = GaitParams(stride=0.04, descent_depth=0.01)
    task = Locomotion(LocomotionConfig(use_imu=False, action_mode="residual", gait=gait))
    path = _zero_bundle(tmp_path / "bundle", task)
    learned, alone = (
        batch_controllers.LearnedController(path),
        batch_controllers.ZeroResidualController(path),
    )
    base = LocomotionConfig(init_yaw=0.0, episode_length=100)
    cfg = learned.config(base)
    assert cfg.action_mode == "residual" and cfg.gait == task.gait_params
    speeds = np.full(2, SPEED)
    a = compare.run_batch(learned, base, speeds, 40, seed=1, nthread=1)
    b = compare.run_batch(alone, base, speeds, 40, seed=1, nthread=1)
    np.testing.assert_array_equal(a.torso_xy, b.torso_xy)
    per = compare.episode_metrics(a, warmup=10)
    assert np.all(per["speed"] > MIN_SPEED_FRACTION * SPEED)
    assert np.all(per["falls"] == 0)
