"""Fast versions of the thesis experiments in :mod:`experiments`: outputs exist, numbers are sane.

Each test runs a small version (one speed, short ramps, few seeds) of a command and checks the
physics against bounds with named tolerances, not against recorded outputs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from experiments import _report, adaptive, calibration, max_speed
from hantr_rl import spec

CAL_SPEED = 0.1
"""Foottip speed of the fast calibration test [m/s] (a Table 6 row)."""
TABLE6_FREE_SWING_TOLERANCE = 0.2
"""Table 6 was read off the robot's plots just above the free-swing error at the thesis's
reading time (4.2.1); the simulated free swing must come within this share of it [-]."""
READ_TIME_EFFECT = 1.5
"""Read 1.5 ms after the write (thesis) rather than 14 ms (runtime), the free-swing error is at
least this many times larger: the servo has not yet eaten it away [-]."""
MAX_DETECTION_PERIODS = 3
"""A strike must be detected within this many control periods after contact [-]."""
MIN_SWING_ERROR_TICKS = 1.0
"""A leg moving at CAL_SPEED lags its goal by at least this much in free air [ticks]."""


@pytest.fixture(scope="module")
def cal_result() -> tuple[calibration.CalibrationConfig, list, dict]:
    cfg = calibration.CalibrationConfig(
        speeds=(CAL_SPEED,), trajectories=("down",), angles=(0.0,), hold=0.05
    )
    rows, traces = calibration.calibrate(cfg)
    return cfg, rows, traces


def test_calibration_separates_free_swing_from_contact(cal_result: tuple) -> None:
    cfg, rows, traces = cal_result
    (row,) = [r for r in rows if r.joints == "leg"]
    assert row.threshold == pytest.approx(
        spec.STRIKE_THRESHOLD_TICKS[list(spec.STRIKE_THRESHOLD_SPEEDS).index(CAL_SPEED)]
    )
    # The real outcome of the servo model at 0.1 m/s and the thesis's 50 ms loop: free swing
    # below Table 6's threshold, the leg pressed into the floor above it, detected promptly.
    assert MIN_SWING_ERROR_TICKS < row.free_max < row.threshold
    assert row.contact_error >= row.threshold
    assert row.separated
    assert 0.0 <= row.latency <= MAX_DETECTION_PERIODS * cfg.ctrl_dt
    air = traces[(CAL_SPEED, "down", 0.0, False)]
    touch = traces[(CAL_SPEED, "down", 0.0, True)]
    assert not air.contact.any() and math.isnan(air.contact_time)
    # The foot meets the floor within one control period of the target passing the contact
    # point (the servo lags the goal by less than that at this speed).
    assert abs(touch.contact_time - touch.nominal_contact_time) < 2 * cfg.ctrl_dt


def test_calibration_contact_error_grows_with_penetration(cal_result: tuple) -> None:
    _, _, traces = cal_result
    touch = traces[(CAL_SPEED, "down", 0.0, True)]
    err = touch.mean_error(calibration.JOINT_SETS["leg"])
    after = touch.time > touch.contact_time
    moving_after = after & touch.moving
    assert moving_after.sum() >= 2
    # While the goal keeps going into the floor the error keeps rising (the foot cannot follow).
    assert np.all(np.diff(err[moving_after]) > 0)


def test_free_swing_error_depends_on_the_reading_time_and_meets_table6() -> None:
    """At 0.3 m/s in free air the reading time sets the error Table 6 is compared with.

    The thesis's schedule (WRITE then READ of each servo) reads the error before the servo
    removes it, at Table 6's level; the runtime's (read 14 ms after the SYNC_WRITE) reads a
    fraction of it.
    """
    speed, threshold = 0.3, 25.0
    free = {}
    for loop, period in calibration.LOOPS.items():
        cfg = calibration.CalibrationConfig(
            speeds=(speed,),
            trajectories=("down",),
            angles=(0.0,),
            hold=0.0,
            bus_schedule=loop,
            ctrl_dt=period,
        )
        trace = calibration.simulate_swing(cfg, speed, "down", floor=False)
        free[loop] = float(np.max(trace.mean_error(calibration.JOINT_SETS["leg"])[trace.moving]))
    assert free["thesis"] == pytest.approx(threshold, rel=TABLE6_FREE_SWING_TOLERANCE)
    assert free["thesis"] > READ_TIME_EFFECT * free["runtime"]


FREE_SWING_FACTOR_TOLERANCE = 0.1
"""Table 6 over the thesis loop's simulated free swing stays this close to
``spec.STRIKE_THRESHOLD_FREE_SWING_FACTOR`` at each of its speeds [-] (measured: 1.18 to 1.24)."""
DERIVED_TABLE_TOLERANCE = 0.05
"""``spec.STRIKE_THRESHOLD_TABLES["runtime"]`` is the calibration's derivation, to its rounding
[ticks]."""


def test_each_loops_strike_table_is_the_thesis_rule_on_its_free_swing() -> None:
    """Table 6 is a multiple of the thesis loop's free swing; the runtime table, of its loop's.

    A change to the servo, the schedule or the path that moves the free swing fails here until
    the table is re-derived.
    """
    for loop, period in calibration.LOOPS.items():
        cfg = calibration.CalibrationConfig(bus_schedule=loop, ctrl_dt=period, hold=0.0)
        rows, _ = calibration.calibrate(cfg)
        derived = calibration.derive_thresholds(rows, cfg.loop)
        assert list(derived) == list(spec.STRIKE_THRESHOLD_SPEEDS)
        if loop == "thesis":
            factors = np.array(list(calibration.free_swing_factors(rows, cfg.loop).values()))
            np.testing.assert_allclose(
                factors, spec.STRIKE_THRESHOLD_FREE_SWING_FACTOR, atol=FREE_SWING_FACTOR_TOLERANCE
            )
        else:
            np.testing.assert_allclose(
                list(derived.values()),
                spec.STRIKE_THRESHOLD_TABLES[loop],
                atol=DERIVED_TABLE_TOLERANCE,
            )
        # The loop's own table keeps free swing below it at every speed (the thesis's margin).
        free = calibration.free_swing_by_speed(rows, cfg.loop)
        own = spec.STRIKE_THRESHOLD_TABLES[loop]
        assert np.all(np.array(list(free.values())) < own)


def test_calibration_command_writes_report_and_plots(tmp_path: Path) -> None:
    rc = calibration.main(
        ["--out", str(tmp_path), "--speeds", "0.1", "--trajectories", "down", "--loops", "thesis"]
    )
    assert rc == 0
    text = (tmp_path / "report.md").read_text()
    assert "Table 6" in text and "| thesis 50 ms | leg | 0.1 | down | 0 | 10 |" in text
    assert "| thesis 50 ms | leg | 0.1 | down | 45 | 10 |" in text  # thesis 4.2.1's angles
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["error_vs_time_thesis_femur_tibia.png", "error_vs_time_thesis_leg.png"]
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_gait_stance_swings_the_gaits_segment_c_inside_the_workspace() -> None:
    from hantr_rl.gait_np import GaitParams

    g = GaitParams()
    cfg = calibration.CalibrationConfig(**calibration.gait_stance())
    assert cfg.contact_point == pytest.approx((g.resolved_stance_radius, -g.resolved_body_height))
    assert (cfg.lift, cfg.overshoot) == (g.lift_height, g.descent_depth)


def test_calibration_rejects_paths_outside_the_workspace() -> None:
    with pytest.raises(ValueError, match="workspace"):
        calibration.CalibrationConfig(contact_point=(0.21, -0.10))
    with pytest.raises(ValueError, match="trajectories"):
        calibration.CalibrationConfig(trajectories=("sideways",))


def test_report_helpers(tmp_path: Path) -> None:
    path = _report.atomic_write_text(tmp_path / "a" / "r.md", "x")
    assert path.read_text() == "x" and [p.name for p in path.parent.iterdir()] == ["r.md"]
    table = _report.markdown_table(["a", "b"], [[1.23456, float("nan")], [True, "s"]])
    assert table.splitlines()[2] == "| 1.23 | n/a |" and table.splitlines()[3] == "| yes | s |"
    with pytest.raises(ValueError, match="cells"):
        _report.markdown_table(["a"], [[1, 2]])


MIN_SPEED_FRACTION = 0.8
"""At a slow swing the servos follow: the torso reaches this fraction of the nominal speed."""
MAX_SPEED_FRACTION = 1.25
"""Nor can it walk much faster than the gait's nominal speed (only by foot slip or lurching)."""
MAX_HEIGHT_STD = 0.01
"""Torso height wobbles by less than this over a flat walk [m]."""
GAIT_STEPS = 100
"""Control periods of the gait tests (2 s at 50 Hz)."""
GAIT_WARMUP = 25


def test_max_speed_tracks_the_nominal_speed_when_slow() -> None:
    loop = max_speed.LOOPS["env"]
    (point,) = max_speed.measure(loop, [0.06], seeds=2, steps=GAIT_STEPS, warmup=GAIT_WARMUP,
                                 nthread=1, speeds=[0.5])  # fmt: skip
    assert point.error == "" and point.falls == 0
    assert point.speeds.shape == (2,)
    assert np.all(point.speeds > MIN_SPEED_FRACTION * point.nominal)
    assert np.all(point.speeds < MAX_SPEED_FRACTION * point.nominal)


def test_max_speed_reports_unreachable_settings() -> None:
    loop = max_speed.LOOPS["env"]
    (point,) = max_speed.measure(loop, [0.5], seeds=2, steps=GAIT_STEPS, warmup=GAIT_WARMUP,
                                 speeds=[0.5])  # fmt: skip
    assert "GaitParams" in point.error and point.speeds.size == 0 and math.isnan(point.mean)


def test_adaptive_walk_height_variance_and_strikes() -> None:
    runs = {
        mode: adaptive.walk(
            "flat", mode, seeds=2, steps=GAIT_STEPS, warmup=GAIT_WARMUP, nthread=1
        )  # fmt: skip
        for mode in adaptive.MODES
    }
    for mode, r in runs.items():
        assert not r.fell.any(), mode
        assert np.all(np.isfinite(r.variance)) and np.all(r.variance > 0), mode
        assert np.all(np.sqrt(r.variance) < MAX_HEIGHT_STD), mode
    s = runs["adaptive"].strikes
    assert s is not None and np.all(s.detections > 0)
    assert np.all((s.precision >= 0) & (s.precision <= 1))
    assert runs["non_adaptive"].strikes is None and runs["detection_off"].strikes is None
    # Each adaptive run is paired with its detection-off run and with the non-adaptive one.
    comps = adaptive.comparisons({("flat", r.mode): r for r in runs.values()})
    assert [c.baseline.mode for c in comps] == [runs["detection_off"].mode, "non_adaptive"]
    for c in comps:
        assert c.ratio.n == 2 and c.ratio.low <= c.ratio.mean <= c.ratio.high
