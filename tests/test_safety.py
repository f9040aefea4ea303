"""Tests of deploy.safety: the filter's guarantees (property tests) and the monitor's verdicts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from deploy.safety import Action, SafetyFilter, SafetyLimits, SafetyMonitor, gate_goal
from hantr_rl import spec

PERIOD = 0.02
RATE_TOL = 1e-12
"""Slack on the per-cycle step bound [rad]: float rounding of ``last +- step``."""
N = spec.NUM_JOINTS

adversarial = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, math.pi, -math.pi, 1.5707963267948966]),
)
goals = hnp.arrays(np.float64, N, elements=adversarial)


def _in_limits(q: np.ndarray, lim: SafetyLimits) -> bool:
    return bool(np.all(np.isfinite(q)) and np.all(q >= lim.lower) and np.all(q <= lim.upper))


def test_default_limits_are_table4_with_the_cable_limit() -> None:
    lim = SafetyLimits()
    leg = slice(0, spec.JOINTS_PER_LEG)
    np.testing.assert_array_equal(lim.lower[leg], spec.JOINT_LOWER_CABLE_SAFE)
    np.testing.assert_array_equal(lim.upper[leg], spec.JOINT_UPPER_CABLE_SAFE)
    assert lim.upper[spec.COXA] == pytest.approx(math.radians(90.0))
    assert lim.lower[spec.servo_id(5, spec.COXA)] == pytest.approx(math.radians(-90.0))
    assert lim.temperature_stop < spec.AX12_TEMPERATURE_LIMIT
    assert lim.voltage_min == spec.AX12_VOLTAGE_MIN


@settings(max_examples=300, deadline=None)
@given(
    start=hnp.arrays(np.float64, N, elements=adversarial),
    sequence=st.lists(goals, min_size=1, max_size=8),
)
def test_filter_output_is_always_finite_in_limits_and_rate_limited(
    start: np.ndarray, sequence: list[np.ndarray]
) -> None:
    lim = SafetyLimits()
    f = SafetyFilter(lim, PERIOD)
    last = f.reset(start)
    assert _in_limits(last, lim)
    for goal in sequence:
        out = f.filter(goal)
        assert _in_limits(out, lim)
        assert np.all(np.abs(out - last) <= lim.max_rate * PERIOD + RATE_TOL)
        ticks = f.goal_ticks()
        assert ticks.dtype == np.int64
        assert np.all(ticks >= lim.lower_ticks) and np.all(ticks <= lim.upper_ticks)
        assert _in_limits(spec.ticks_to_rad(ticks), lim)
        last = out


@settings(max_examples=200, deadline=None)
@given(q=goals)
def test_goal_ticks_of_any_angle_stay_inside(q: np.ndarray) -> None:
    f = SafetyFilter(SafetyLimits(), PERIOD)
    f.reset(np.zeros(N))
    ticks = f.goal_ticks(q)
    assert _in_limits(spec.ticks_to_rad(ticks), f.limits)


GATE_TOL_F32 = 1e-6
"""[rad] jax.numpy's float32 gate against numpy's float64 one."""


def test_the_gate_is_one_rule_for_the_filter_numpy_and_jax() -> None:
    """The filter runs :func:`gate_goal` on numpy; the simulator runs it on jax.numpy."""
    import jax.numpy as jnp

    lim = SafetyLimits()
    step = lim.max_rate * PERIOD
    rng = np.random.default_rng(4)
    f = SafetyFilter(lim, PERIOD)
    last = f.reset(rng.uniform(lim.lower, lim.upper))
    for _ in range(20):
        goal = last + rng.normal(0.0, 0.3, N)
        goal[rng.integers(N)] = rng.choice([np.nan, np.inf, -np.inf, 9.0, -9.0])
        expected = gate_goal(np, goal, last, lim.lower, lim.upper, step)
        np.testing.assert_array_equal(f.filter(goal), expected)
        f32 = [jnp.asarray(a, jnp.float32) for a in (goal, last, lim.lower, lim.upper, step)]
        np.testing.assert_allclose(np.asarray(gate_goal(jnp, *f32)), expected, atol=GATE_TOL_F32)
        assert np.all(np.abs(expected - last) <= step + RATE_TOL)
        last = expected


def test_nan_entries_hold_and_finite_ones_move() -> None:
    f = SafetyFilter(SafetyLimits(), PERIOD)
    f.reset(np.zeros(N))
    goal = np.full(N, 0.01)
    goal[3] = np.nan
    out = f.filter(goal)
    assert out[3] == 0.0
    np.testing.assert_allclose(np.delete(out, 3), 0.01)


def test_rate_limit_reaches_a_far_goal_in_the_expected_cycles() -> None:
    lim = SafetyLimits(max_rate=1.0)
    f = SafetyFilter(lim, PERIOD)
    f.reset(np.zeros(N))
    target = np.full(N, 0.5)
    cycles = 0
    while not np.allclose(f.last, target):
        f.filter(target)
        cycles += 1
    assert cycles == math.ceil(0.5 / (1.0 * PERIOD))


def test_out_of_range_present_pose_is_clipped_at_reset() -> None:
    f = SafetyFilter(SafetyLimits(), PERIOD)
    q = np.zeros(N)
    q[spec.COXA] = math.radians(120.0)  # beyond the cable limit
    assert f.reset(q)[spec.COXA] == pytest.approx(math.radians(90.0))


def test_filter_rejects_wrong_shapes_and_unreset_use() -> None:
    f = SafetyFilter(SafetyLimits(), PERIOD)
    with pytest.raises(RuntimeError, match="reset"):
        f.filter(np.zeros(N))
    f.reset(np.zeros(N))
    with pytest.raises(ValueError, match="24 entries"):
        f.filter(np.zeros(23))
    with pytest.raises(ValueError, match="24 numbers"):
        f.filter("not a goal")  # type: ignore[arg-type]


def test_limits_validate() -> None:
    with pytest.raises(ValueError, match="Table 4"):
        SafetyLimits(upper=np.full(4, 3.0))
    with pytest.raises(ValueError, match="max_rate"):
        SafetyLimits(max_rate=0.0)
    with pytest.raises(ValueError, match="temperature"):
        SafetyLimits(temperature_stop=80.0)
    with pytest.raises(ValueError, match="hold_after"):
        SafetyLimits(hold_after=2.0, stop_after=1.0)
    with pytest.raises(ValueError, match="per-joint"):
        SafetyLimits(max_rate=np.ones(5))
    with pytest.raises(ValueError, match="period"):
        SafetyFilter(period=float("nan"))


def test_monitor_watchdog_holds_then_stops() -> None:
    lim = SafetyLimits(hold_after=0.1, stop_after=0.5)
    m = SafetyMonitor(lim)
    temps, volts = np.full(N, 30.0), np.full(N, 12.0)
    age = np.zeros(N)
    assert m.assess(age, temps, volts).action is Action.RUN
    age[9] = 0.2
    verdict = m.assess(age, temps, volts)
    assert verdict.action is Action.HOLD and "9 (leg 2 trochanter)" in verdict.reasons[0]
    age[9] = np.inf
    verdict = m.assess(age, temps, volts)
    assert verdict.action is Action.STOP and "check cables" in verdict.reasons[0]


def test_monitor_temperature_and_voltage() -> None:
    lim = SafetyLimits()
    m = SafetyMonitor(lim)
    age = np.zeros(N)
    temps, volts = np.full(N, 30.0), np.full(N, 12.0)
    temps[2] = lim.temperature_warn + 1
    verdict = m.assess(age, temps, volts)
    assert verdict.action is Action.RUN and "2 (leg 0 femur)" in verdict.warnings[0]
    temps[2] = lim.temperature_stop
    assert m.assess(age, temps, volts).action is Action.STOP
    temps[2] = np.nan  # unknown is not hot
    assert m.assess(age, temps, volts).action is Action.RUN
    volts[0] = lim.voltage_min - 0.1
    verdict = m.assess(age, temps, volts)
    assert verdict.action is Action.STOP and "charge the battery" in verdict.reasons[0]
    volts[0] = lim.voltage_max + 0.1
    assert m.assess(age, temps, volts).action is Action.STOP


def test_monitor_imu_holds_when_stale_stops_when_silent_or_tilted() -> None:
    lim = SafetyLimits(imu_hold_after=0.1, imu_stop_after=0.5, max_tilt=math.radians(30.0))
    m = SafetyMonitor(lim)
    age, temps, volts = np.zeros(N), np.full(N, 30.0), np.full(N, 12.0)
    assert m.assess(age, temps, volts).action is Action.RUN  # no IMU: no IMU check
    assert m.assess(age, temps, volts, imu_age=0.05, tilt=0.1).action is Action.RUN
    verdict = m.assess(age, temps, volts, imu_age=0.2, tilt=0.1)
    assert verdict.action is Action.HOLD and "IMU data older than 0.10 s" in verdict.reasons[0]
    for imu_age in (0.6, math.inf, math.nan):  # silent, never heard, unreadable
        verdict = m.assess(age, temps, volts, imu_age=imu_age)
        assert verdict.action is Action.STOP and "no IMU data" in verdict.reasons[0]
    verdict = m.assess(age, temps, volts, imu_age=0.0, tilt=math.radians(31.0))
    assert verdict.action is Action.STOP and "torso tilted 31.0 deg" in verdict.reasons[0]
    assert m.assess(age, temps, volts, imu_age=0.0, tilt=math.nan).action is Action.STOP
    assert math.degrees(SafetyLimits().max_tilt) == pytest.approx(37.2)  # Table 8, 3 DoF
    with pytest.raises(ValueError, match="max_tilt"):
        SafetyLimits(max_tilt=0.0)
    with pytest.raises(ValueError, match="imu_hold_after"):
        SafetyLimits(imu_hold_after=1.0, imu_stop_after=0.5)
