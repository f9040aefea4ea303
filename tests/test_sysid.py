"""Servo identification: logs refused with reasons, the routine inside the limits, the truth.

The truth test records a short ``hantr-deploy --sysid``-style log through the real runtime over
the pty of the MuJoCo virtual robot on its stand, whose servos are hidden off the datasheet
(:data:`TRUTH`: compliance slope 48, 10.5 V, 30 % more gearbox friction, 4 ms more read
latency), and fits it. The full-size measurement (60 s logs, every parameter) is
``benchmarks/bench_sysid.py``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Final

import numpy as np
import pytest

from deploy.bus import Bus
from deploy.controllers import TripodGaitController
from deploy.csvlog import CsvLog
from deploy.runlog import LogError, RunLog, check_motion, read_log
from deploy.runtime import Runtime, RuntimeConfig
from deploy.sysid import LIMIT_MARGIN, SysidController, SysidProfile
from deploy.virtual_bus import TimingRecord
from envs.replay import _goals_in_force, log_timing, measured_read_delay, schedule_for
from envs.servo import ServoCalibration, ServoParams, read_calibration
from envs.sysid import (
    NOISE,
    Fit,
    FitError,
    Parameter,
    SysidConfig,
    identify,
    levenberg_marquardt,
    log_timings,
)
from envs.sysid_report import report, write_json
from envs.virtual_robot import MujocoBackend, VirtualRobot, calibrated_servos
from hantr_rl import spec
from training import sysid as cli

TRUTH: Final = ServoCalibration(
    servo=ServoParams(compliance_slope=48.0, voltage=10.5),
    joint_frictionloss=0.05 * 1.3,
    joint_damping=0.02 * 1.3,
)
"""The virtual robot's hidden servos (the datasheet's model otherwise)."""
TRUTH_LATENCY: Final = 0.004
"""The virtual bus's hidden extra read latency [s]."""
SHORT: Final = SysidProfile(
    groups=(spec.FEMUR, spec.TIBIA),
    steps=(1.0, -1.0, 0.5, 0.0),
    step_time=0.4,
    chirp_time=2.5,
    chirp_end=2.0,
    settle=0.3,
)
"""A routine of 9 s: Femurs, then Tibias."""
PARAM_TOLERANCE: Final = 0.1
"""Relative error allowed on the compliance slope and the supply voltage, the issue's target."""
HELDOUT_RATIO: Final = 0.8
"""Held-out RMS of the fit against the nominal servo's, at most. The issue's target is 0.5, and
``benchmarks/bench_sysid.py`` measures it (0.25 on 57 s logs); this 9 s log is recorded in real
time in one process, and on a machine loaded by three other jobs its jitter gave 0.74
(2026-12-15), so the test asks for a clear improvement, not the target."""
TIMING_TOLERANCE: Final = 1e-12
"""[s]: a measured read delay against the synthetic record's own sums, rounding only."""
READ_DELAY_TOLERANCE: Final = 1.5e-3
"""[s] between the truth tests' fitted read delay and the one their robot measured: 0.2 to
1.1 ms off in 6 runs (2026-12-24, quiet and beside two busy processes), the walk's the most:
its short fit holds the damping at the datasheet's, 30 % under the truth, and the two trade.
benchmarks/bench_sysid.py fits every parameter on 60 s logs: within 0.25 ms."""
WALK: Final = (0.15, 0.0, 0.0)
"""The tripod gait's command in the walking log [m/s, m/s, rad/s]."""
WALK_SECONDS: Final = 5.0
"""Walking time of that log [s]: with the 1 s ramp from sitting, 6 s compared."""
LINEAR_FIT_TOLERANCE: Final = 1e-6
"""Distance from a linear problem's least-squares optimum after two Levenberg-Marquardt steps,
in prior standard deviations: the finite-difference Jacobian of a linear map is exact up to
rounding, and the damping (1e-3, then a third of it) leaves about its square of the way."""


def _write_log(path: Path, goals: np.ndarray, *, period: float = 0.02) -> None:
    """A log of ``goals`` (N, 24) [rad] with presents equal to the goals, via the real writer."""
    from deploy.feedback import Reading

    log = CsvLog(path)
    for k, g in enumerate(goals):
        n = spec.NUM_JOINTS
        reading = Reading(
            t=k * period,
            present_ticks=spec.rad_to_ticks(g),
            velocity=np.zeros(n),
            load=np.zeros(n),
            temperature=np.full(n, 30.0),
            voltage=np.full(n, 11.1),
            fresh=np.ones(n, bool),
            age=np.zeros(n),
            allowance=np.zeros(n),
        )
        log.row(
            t=100.0 + k * period,
            phase="run",
            cycle=k,
            cycle_s=0.006,
            compute_s=0.001,
            bus_s=0.005,
            overruns=0,
            action="run",
            goal=g,
            reading=reading,
        )
    log.close()


def _rewrite(src: Path, dst: Path, edit) -> Path:
    rows = list(csv.reader(src.open()))
    dst.write_text("\n".join(",".join(r) for r in edit(rows)) + "\n")
    return dst


@pytest.fixture
def good_log(tmp_path: Path) -> Path:
    t = np.arange(200)[:, None] * 0.02
    goals = 0.3 * np.sin(2 * math.pi * 0.5 * t) * np.ones((1, spec.NUM_JOINTS))
    path = tmp_path / "good.csv"
    _write_log(path, goals)
    return path


def test_a_log_reads_back_in_si_units(good_log: Path) -> None:
    log = read_log(good_log)
    assert log.rows == 200 and log.goal.shape == (200, 24)
    assert log.period == pytest.approx(0.02)
    # present = goal rounded to whole ticks, logged to 5 decimals
    assert np.max(np.abs(log.present - log.goal)) <= 0.5 * spec.AX12_RAD_PER_TICK + 1e-5
    check_motion(log, min_span=math.radians(10), min_moving=0.2)


def test_the_measured_read_delay_is_the_records_samples_less_its_writes(good_log: Path) -> None:
    """The truth of a fitted read delay, from a virtual robot's record of when it sampled.

    Synthetic record: every servo samples 5 ms after the log's instant plus a per-row jitter,
    the goals take effect 1 ms late: the replay's delay is 4 ms plus the mean jitter, its spread
    the jitter's. Rows without a read are left out; a record of another run is refused.
    """
    log = read_log(good_log)
    timing = log_timing(log, schedule_for("runtime", log.period))
    jitter = np.random.default_rng(0).normal(0.0, 3e-4, log.rows)
    reads = timing.sample + 0.005 + jitter[:, None]
    writes = timing.write[:, 0] + 0.001
    got = measured_read_delay(log, timing, reads[10:], writes)
    assert got.rows == log.rows - 10
    assert got.delay == pytest.approx(0.004 + np.mean(jitter[10:]), abs=TIMING_TOLERANCE)
    assert got.jitter == pytest.approx(np.std(jitter[11:]), abs=TIMING_TOLERANCE)
    silent = np.vstack([np.full((1, spec.NUM_JOINTS), np.nan), reads])  # nobody answered once
    assert measured_read_delay(log, timing, silent, writes).delay == pytest.approx(
        0.004 + np.mean(jitter), abs=TIMING_TOLERANCE
    )
    with pytest.raises(LogError, match="another run"):
        measured_read_delay(log, timing, reads + 50.0, writes + 50.0)
    thesis = log_timing(log, schedule_for("thesis", 0.1))  # its loop needs a longer period
    with pytest.raises(ValueError, match="runtime's schedule"):
        measured_read_delay(log, thesis, reads, writes)


def test_a_replay_starts_each_goal_at_its_write_inside_the_step(good_log: Path) -> None:
    """Goals over a replay's physics steps: the step a write falls in is split at it."""
    log = read_log(good_log)
    timing = log_timing(log, schedule_for("runtime", log.period))  # writes at t + 6 ms
    dt = 0.002
    grid = log.t[0] + 0.0005 + dt * np.arange(30)  # a grid 0.5 ms off the log's instants
    rows = np.arange(log.rows)
    before, after, share = _goals_in_force(log, timing, rows, grid, dt)
    # rows[0]'s goal acts from the start; row 1's write at t0 + 26 ms falls 0.75 of the way
    # into the step from t0 + 24.5 ms.
    k = 12
    assert share[k] == pytest.approx(np.full(spec.NUM_JOINTS, 0.75), abs=TIMING_TOLERANCE / dt)
    assert np.array_equal(before[k], log.goal[0]) and np.array_equal(after[k], log.goal[1])
    assert np.array_equal(before[k + 1], log.goal[1]) and np.all(share[k + 1] == 1.0)
    assert np.array_equal(before[k - 1], after[k - 1]) and np.all(share[k - 1] == 1.0)
    assert np.count_nonzero(np.any(share < 1.0, axis=1)) == 2  # rows 1 and 2 in 60 ms


def test_bad_logs_say_what_is_wrong(good_log: Path, tmp_path: Path) -> None:
    def drop(name: str):
        def edit(rows):
            k = rows[0].index(name)
            return [r[:k] + r[k + 1 :] for r in rows]

        return edit

    missing = _rewrite(good_log, tmp_path / "m.csv", drop("present_7"))
    with pytest.raises(LogError, match="missing columns present_7"):
        read_log(missing)
    no_time = _rewrite(good_log, tmp_path / "c.csv", drop("cycle_s"))
    with pytest.raises(LogError, match="missing columns cycle_s"):
        read_log(no_time)

    def swap(rows):
        rows[50], rows[51] = rows[51], rows[50]
        return rows

    with pytest.raises(LogError, match="line 52: time goes from 101.0000 s to 100.9800 s"):
        read_log(_rewrite(good_log, tmp_path / "t.csv", swap))

    def extra_servo(rows):
        return [r + (["goal_24"] if i == 0 else ["0.0"]) for i, r in enumerate(rows)]

    with pytest.raises(LogError, match="another robot.*beyond HAntR's: \\[24\\]"):
        read_log(_rewrite(good_log, tmp_path / "x.csv", extra_servo))
    with pytest.raises(LogError, match="2 control cycles"):
        read_log(_rewrite(good_log, tmp_path / "s.csv", lambda rows: rows[:3]))
    still = tmp_path / "still.csv"
    _write_log(still, np.zeros((200, spec.NUM_JOINTS)))
    with pytest.raises(LogError, match="too little motion.*coxa, trochanter, femur, tibia"):
        identify([read_log(still)])


def test_the_routine_stays_inside_the_limits_and_moves_every_group() -> None:
    ctl = SysidController()
    lo, hi = ctl.bounds
    t = np.arange(0.0, ctl.profile.duration + 1.0, 0.02)
    goals = np.array([ctl.goal(x) for x in t])
    assert np.all(goals >= lo) and np.all(goals <= hi)
    from deploy.safety import SafetyLimits

    assert np.allclose(lo, SafetyLimits().lower + LIMIT_MARGIN)
    span = (goals.max(axis=0) - goals.min(axis=0)).reshape(6, 4)
    assert np.allclose(span, 2.0 * np.array(ctl.profile.amplitude), rtol=0.02)
    assert np.array_equal(goals[-1], ctl.home)  # home again once the routine is over
    # A narrow limit clips, never crosses.
    narrow = SafetyLimits(upper=np.full(24, 0.2))
    clipped = np.array([SysidController(limits=narrow).goal(x) for x in t])
    assert clipped.max() <= 0.2 - LIMIT_MARGIN + 1e-12


def test_a_calibration_round_trips_and_trains(tmp_path: Path) -> None:
    from envs.locomotion import Locomotion
    from hantr_rl.config import ConfigError
    from training.config import load_config

    path = tmp_path / "servo.json"
    doc = {"format": "hantr-servo-calibration", "format_version": 1, "calibration": None}
    cal = ServoCalibration(
        servo=ServoParams(compliance_slope=40.0, voltage=10.5),
        joint_frictionloss=0.07,
        read_delay=0.003,
    )
    doc["calibration"] = cal.to_json()
    path.write_text(json.dumps(doc))
    assert read_calibration(path) == cal
    with pytest.raises(ConfigError, match="no such servo calibration"):
        load_config(None, [f"env.servo_params={tmp_path / 'absent.json'}"])
    cfg = load_config(None, [f"env.servo_params={path}"])
    task = Locomotion(cfg.env)
    assert task.servo_base.compliance_slope == 40.0
    assert task.mj_model.dof_frictionloss[task.idx.dof_adr[0]] == pytest.approx(0.07)
    r = cfg.env.randomization
    lo, hi = task._voltage_range
    assert (lo + hi) / 2 == pytest.approx(10.5) and hi - lo == pytest.approx(
        np.ptp(r.supply_voltage)
    )
    lo, hi = task._read_delay_range
    assert (lo + hi) / 2 == pytest.approx(0.003) and hi - lo == pytest.approx(np.ptp(r.read_delay))


def _calibration_file(path: Path, cal: ServoCalibration) -> Path:
    doc = {"format": "hantr-servo-calibration", "format_version": 1, "calibration": cal.to_json()}
    path.write_text(json.dumps(doc))
    return path


def test_a_calibration_is_the_virtual_robots_servos_and_read_delay(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from envs import virtual_robot
    from experiments import compare, compare_bus

    cal = dataclasses.replace(TRUTH, read_delay=TRUTH_LATENCY)
    servo, latency = calibrated_servos(cal)
    assert latency == TRUTH_LATENCY
    backend = MujocoBackend(initial="home", stand=True, **servo)
    dof = backend.idx.dof_adr[0]
    assert backend.model.dof_frictionloss[dof] == pytest.approx(TRUTH.joint_frictionloss)
    assert backend.model.dof_damping[dof] == pytest.approx(TRUTH.joint_damping)

    # A negative delay cannot be served, and every CLI that would serve it says so at once.
    bad = _calibration_file(tmp_path / "early.json", dataclasses.replace(cal, read_delay=-0.001))
    with pytest.raises(ValueError, match="negative"):
        calibrated_servos(read_calibration(bad))
    for main, flag in ((virtual_robot.main, "--servo-json"), (compare_bus.main, "--servo-params")):
        with pytest.raises(SystemExit) as exc:
            main([flag, str(bad)])
        assert exc.value.code == 2
        assert f"{flag} {bad}: read_delay -1.00 ms is negative" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        compare.main(["--servo-params", str(tmp_path / "absent.json")])
    assert exc.value.code == 2
    assert "no such servo calibration" in capsys.readouterr().err


SHORT_FIT: Final = SysidConfig(
    segment_seconds=1.5,
    burn_in=0.2,
    heldout_every=3,
    fixed=("compliance_margin", "punch", "joint_damping"),
)
"""The truth tests' fit of their short logs: the parameters a few seconds pin best."""


def _assert_recovers_the_truth(
    fit: Fit, log: RunLog, record: TimingRecord, config: SysidConfig
) -> None:
    assert fit.values["compliance_slope"] == pytest.approx(48.0, rel=PARAM_TOLERANCE)
    assert fit.values["voltage"] == pytest.approx(10.5, rel=PARAM_TOLERANCE)
    # The read delay against the one the robot measured: in one process the bus thread shares
    # the GIL with the runtime, so its samples drift from the 4 ms added by the host's load,
    # which the record sees.
    _, (timing,) = log_timings([log], config)
    truth = measured_read_delay(log, timing, np.array(record.reads), np.array(record.writes))
    assert fit.values["read_delay"] == pytest.approx(truth.delay, abs=READ_DELAY_TOLERANCE)
    held = fit.rms["heldout"]
    assert held["fitted"] <= HELDOUT_RATIO * held["nominal"]


def _record(tmp_path: Path, hidden: bool) -> tuple[Path, TimingRecord]:
    servo, latency = {}, 0.0
    if hidden:
        servo, latency = calibrated_servos(dataclasses.replace(TRUTH, read_delay=TRUTH_LATENCY))
    robot = VirtualRobot(
        MujocoBackend(initial="home", stand=True, **servo), read_latency=latency, record_timing=True
    )
    path = tmp_path / "sysid.csv"
    ctl = SysidController(SHORT)
    with robot, Bus.open(robot.bus.path) as bus:
        rt = Runtime(bus, ctl, RuntimeConfig(home_ramp_time=0.2), log=CsvLog(path))
        rt.startup()
        rt.loop(SHORT.duration)
        rt.request_stop()
        rt.request_stop()  # torque off without the sit ramp
        rt.shutdown()
        rt.log.close()
    return path, robot.bus.timing


@pytest.mark.realtime
def test_the_fit_recovers_the_hidden_servo_of_the_virtual_robot(tmp_path: Path) -> None:
    path, record = _record(tmp_path, hidden=True)
    log = read_log(path)
    config = SHORT_FIT
    fit = identify([log], config, progress=lambda s: None)
    _assert_recovers_the_truth(fit, log, record, config)

    # The CLI: a converged fit writes the JSON and the plot; one that does not writes nothing.
    out = tmp_path / "servo.json"
    path = str(log.path)
    args = [path, "--out", str(out), "--segment-seconds", "1.5", "--fix", "compliance_margin"]
    assert cli.main([*args, "--max-iterations", "1", "--fix", "punch"]) == cli.EXIT_NOT_CONVERGED
    assert not out.exists() and not list(tmp_path.glob(".servo*"))
    write_json(out, report(fit, [log], config))
    assert read_calibration(out).servo.compliance_slope == fit.values["compliance_slope"]


def _record_walk(tmp_path: Path) -> tuple[Path, TimingRecord]:
    servo, latency = calibrated_servos(dataclasses.replace(TRUTH, read_delay=TRUTH_LATENCY))
    robot = VirtualRobot(
        MujocoBackend(initial="sit", **servo), read_latency=latency, record_timing=True
    )
    path = tmp_path / "walk.csv"
    cfg = RuntimeConfig(home_ramp_time=1.0, sit_ramp_time=0.5, command=WALK)
    with robot, Bus.open(robot.bus.path) as bus:
        rt = Runtime(bus, TripodGaitController(), cfg, log=CsvLog(path))
        rt.startup()
        rt.loop(WALK_SECONDS)
        rt.shutdown()
        rt.log.close()
    return path, robot.bus.timing


@pytest.mark.realtime
def test_a_walking_log_fits_with_the_torso_free_on_the_floor(tmp_path: Path) -> None:
    path, record = _record_walk(tmp_path)
    log = read_log(path)
    config = dataclasses.replace(SHORT_FIT, ground=True)
    fit = identify([log], config, progress=lambda s: None)
    _assert_recovers_the_truth(fit, log, record, config)

    # A walking log is replayed from sitting; one cut after the start is refused with why.
    cut = dataclasses.replace(
        log,
        **{
            f.name: getattr(log, f.name)[100:]
            for f in dataclasses.fields(log)
            if isinstance(getattr(log, f.name), np.ndarray)
        },
    )
    with pytest.raises(LogError, match="rad from sitting"):
        identify([cut], config, progress=lambda s: None)


def test_the_cli_says_what_is_wrong_with_its_input(
    good_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "servo.json"
    assert cli.main([str(good_log), "--out", str(out), "--fix", "elasticity"]) == cli.EXIT_USAGE
    assert "cannot fix ['elasticity']" in capsys.readouterr().err
    assert cli.main([str(tmp_path / "absent.csv"), "--out", str(out)]) == cli.EXIT_USAGE
    assert "cannot read the log" in capsys.readouterr().err
    assert not out.exists()


def test_a_fit_that_cannot_converge_raises(good_log: Path) -> None:
    # Presents that equal the goals at once: no servo can follow like that within one step.
    with pytest.raises(FitError, match="did not converge|no step lowers"):
        identify(
            [read_log(good_log)],
            SysidConfig(segment_seconds=1.0, max_iterations=1, heldout_every=0),
            progress=lambda s: None,
        )


class _RefusingBowl:
    """A linear least-squares problem whose trial steps fail from the ``refuse_from``-th on.

    Residuals ``A (z - truth) + e`` [rad], ``e`` a fixed draw of the reading's noise; from
    then on a single candidate (a trial step, not the Jacobian's batch) reads NaN, as a replay
    that no step can improve. Duck-types the fit's problem: ``params``, ``delay_col``,
    ``evaluate``.
    """

    def __init__(self, refuse_from: int) -> None:
        self.params = [
            Parameter(name, "-", nominal=0.0, prior=1.0, lower=-10.0, upper=10.0)
            for name in ("a", "b")
        ]
        self.delay_col = None
        rng = np.random.default_rng(3)
        self.a = rng.normal(0.0, 20.0 * NOISE, (spec.NUM_JOINTS, 2))
        self.e = rng.normal(0.0, NOISE, spec.NUM_JOINTS)
        self.truth = np.array([0.8, -0.5])
        self.refuse_from, self.trials = refuse_from, 0

    def evaluate(self, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (C, 1, 24) [rad] of each candidate, and zero delay slopes."""
        r = ((zs - self.truth) @ self.a.T + self.e)[:, None, :]
        if len(zs) == 1:
            self.trials += 1
            if self.trials > self.refuse_from:
                r = np.full_like(r, np.nan)
        return r, np.zeros_like(r)

    def optimum(self) -> np.ndarray:
        """The minimiser of ``|r / NOISE|^2 + |z|^2``."""
        a, e = self.a / NOISE, self.e / NOISE
        return np.linalg.solve(a.T @ a + np.eye(2), a.T @ (a @ self.truth - e))


CHI2_95: Final = {4: 9.488, 7: 14.067, 11: 19.675}
"""The chi-square's 95th percentiles for the fit's parameter counts (statistical tables)."""
CHI2_TOLERANCE: Final = 0.004
"""Relative error allowed on the cube-root approximation from 4 degrees of freedom on."""


def test_the_stall_rule_reads_the_chi_square_table() -> None:
    from envs.sysid import chi2_quantile

    for dof, exact in CHI2_95.items():
        assert chi2_quantile(dof) == pytest.approx(exact, rel=CHI2_TOLERANCE)


def test_a_fit_that_stalls_at_its_optimum_has_converged() -> None:
    # Two damped Gauss-Newton steps land on the optimum of a linear problem; every later trial
    # is refused. Where the model predicts less than the tolerance to gain, that
    # is convergence: the replay's cost is not smooth enough at the optimum for a step to lower
    # it, and the fit used to raise there on the virtual robot's logs now and then.
    problem = _RefusingBowl(refuse_from=3)
    said: list[str] = []
    z, iterations, _ = levenberg_marquardt(problem, SysidConfig(), said.append)
    assert "no step lowers the cost" in said[-1] and "converged" in said[-1]
    assert iterations == 2
    assert z == pytest.approx(problem.optimum(), abs=LINEAR_FIT_TOLERANCE)

    # Refused after one damped step, with no tolerance at all: what the model still predicts
    # is far inside the fit's own 95 % confidence region, so the fit has converged there too
    # (5 s walking logs stalled so at -1.5e-4 and -8.8e-4 of their cost, 4.5 chi-square units).
    problem = _RefusingBowl(refuse_from=2)
    said.clear()
    z, iterations, _ = levenberg_marquardt(problem, SysidConfig(tolerance=0.0), said.append)
    assert "no step lowers the cost" in said[-1] and "converged" in said[-1]
    assert iterations == 1
    hess = (problem.a / NOISE).T @ (problem.a / NOISE) + np.eye(2)
    off = z - problem.optimum()
    assert off @ hess @ off < len(problem.params)  # within a posterior std a parameter

    # Refused from the start, where the model still predicts most of the cost: a failure.
    with pytest.raises(FitError, match="no step lowers"):
        levenberg_marquardt(_RefusingBowl(refuse_from=1), SysidConfig(), lambda s: None)


class _RippledBowl(_RefusingBowl):
    """The bowl, its optimum near the start, plus a ripple far finer than the Jacobian's step.

    Each residual gains ``ripple * NOISE * sin(2 pi (a + b) / 0.003 + i)`` (``i`` the servo): a
    cost as rough as a walking log's replay, where a nudge far below the finite-difference step
    changes it by percents.
    """

    def __init__(self, ripple: float) -> None:
        super().__init__(refuse_from=1)
        self.truth = np.array([0.02, -0.01])
        self.ripple = ripple

    def evaluate(self, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (C, 1, 24) [rad] with the ripple, and zero delay slopes."""
        r, slope = super().evaluate(zs)
        phase = 2 * math.pi * zs.sum(axis=1)[:, None, None] / 0.003 + np.arange(spec.NUM_JOINTS)
        return r + self.ripple * NOISE * np.sin(phase), slope


def test_a_stall_inside_the_costs_roughness_has_converged() -> None:
    # Refused from the start, a fifth to a third of the cost predicted: above the 95 % region
    # (a sixth), so on a smooth cost, or one rippled by a third of a reading's noise, a failure.
    # Rippled by a whole reading's noise, the cost leaves its quadratic model at the Jacobian's
    # step by more than the model predicts to gain: the replay cannot resolve the rest, so the
    # fit has converged (the suite's 5 s walk stalled so at -8.3e-3 of its cost, roughness
    # 3.4e-2, in 1 of 4 runs beside the suite).
    for ripple in (0.0, 0.3):
        with pytest.raises(FitError, match="roughness"):
            levenberg_marquardt(_RippledBowl(ripple), SysidConfig(), lambda s: None)
    said: list[str] = []
    z, iterations, _ = levenberg_marquardt(_RippledBowl(1.0), SysidConfig(), said.append)
    assert "converged" in said[-1] and iterations == 0 and np.all(z == 0.0)


def test_the_runtime_and_the_sysid_cli_import_no_simulator() -> None:
    import subprocess
    import sys

    code = (
        "import sys, deploy.runlog, deploy.sysid, deploy.cli, training.sysid\n"
        "heavy = {'jax', 'torch', 'brax', 'optax', 'mujoco'}\n"
        "print(sorted(heavy & {m.split('.')[0] for m in sys.modules}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
