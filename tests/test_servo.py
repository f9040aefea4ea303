"""Tests of the AX-12A torque law :func:`envs.servo.servo_torque`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.servo import DEFAULT_SERVO, ServoParams, servo_torque, torque_across_write
from hantr_rl import spec

STALL = spec.AX12_STALL_TORQUE
TICK = spec.AX12_RAD_PER_TICK
FLOAT32_ATOL = 1e-5  # jax computes in float32 by default; torques are O(1) N m
ROUNDING_ATOL = 1e-15  # [N m]: one float64 mean of two torques against the same sum
BARE = ServoParams(voltage=spec.AX12_VOLTAGE_MAX, punch=0.0)
"""The law's shape alone: at the datasheet's 12 V, without punch."""


def test_saturates_at_stall_torque() -> None:
    errors = np.array([-3.0, -0.5, 0.5, 3.0])  # far beyond margin + slope (about 0.17 rad)
    tau = servo_torque(errors, 0.0, 0.0, BARE)
    np.testing.assert_allclose(tau, np.sign(errors) * STALL)


def test_dead_band_inside_compliance_margin() -> None:
    inside = DEFAULT_SERVO.compliance_margin * TICK * 0.99
    np.testing.assert_allclose(servo_torque([inside, -inside], 0.0, 0.0), 0.0)  # punch too


def test_proportional_region_has_compliance_slope_gain() -> None:
    margin = DEFAULT_SERVO.compliance_margin * TICK
    error = margin + 10 * TICK  # 10 ticks into the 32-tick slope
    tau = servo_torque(error, 0.0, 0.0, BARE)
    assert tau == pytest.approx(BARE.kp * 10 * TICK)
    assert BARE.kp == pytest.approx(STALL / (BARE.compliance_slope * TICK))


def test_sign_pushes_towards_goal_and_is_odd() -> None:
    rng = np.random.default_rng(1)
    goal, q = rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50)
    qd = rng.uniform(-3, 3, 50)
    tau = servo_torque(goal, q, qd)
    at_rest = servo_torque(goal, q, 0.0)
    beyond = np.abs(goal - q) > DEFAULT_SERVO.compliance_margin * TICK
    assert np.all(np.sign(at_rest[beyond]) == np.sign(goal - q)[beyond])
    np.testing.assert_allclose(servo_torque(-goal, -q, -qd), -tau)


def test_speed_droop_is_linear_to_zero_at_no_load_speed() -> None:
    full = 1.0  # rad of error: saturated duty
    speeds = np.linspace(0.0, 1.0, 11) * spec.AX12_NO_LOAD_SPEED
    tau = servo_torque(full, 0.0, speeds, BARE)
    np.testing.assert_allclose(tau, STALL * (1.0 - speeds / spec.AX12_NO_LOAD_SPEED), atol=1e-12)
    assert servo_torque(full, 0.0, spec.AX12_NO_LOAD_SPEED, BARE) == pytest.approx(0.0, abs=1e-12)
    # Faster than no-load: back-EMF brakes, but never beyond the stall torque.
    over = servo_torque(full, 0.0, np.array([1.5, 5.0]) * spec.AX12_NO_LOAD_SPEED, BARE)
    assert over[0] < 0.0 and over[1] == pytest.approx(-STALL)
    # Driven backwards (moving against the duty), torque stays capped at stall.
    assert servo_torque(full, 0.0, -spec.AX12_NO_LOAD_SPEED, BARE) == pytest.approx(STALL)


def test_back_emf_damps_inside_margin() -> None:
    tau = servo_torque(0.0, 0.0, 0.5)
    assert tau == pytest.approx(-DEFAULT_SERVO.back_emf_damping * 0.5)


def test_voltage_scales_stall_torque_and_no_load_speed() -> None:
    volts = spec.AX12_VOLTAGE_MIN
    p = ServoParams(voltage=volts)
    scale = volts / spec.AX12_VOLTAGE_MAX
    assert servo_torque(1.0, 0.0, 0.0, p) == pytest.approx(STALL * scale)
    assert servo_torque(1.0, 0.0, spec.AX12_NO_LOAD_SPEED * scale, p) == pytest.approx(
        0.0, abs=1e-12
    )


def test_default_is_the_robot_supply_and_factory_punch() -> None:
    """HAntR's servos: 11.1 V pack (7.5 % under the datasheet's 12 V), Punch register 32."""
    assert DEFAULT_SERVO.voltage == pytest.approx(11.1)
    assert DEFAULT_SERVO.punch == pytest.approx(32 / 1023)
    assert servo_torque(1.0, 0.0, 0.0) == pytest.approx(STALL * 11.1 / 12.0)
    no_load = spec.AX12_NO_LOAD_SPEED * 11.1 / 12.0
    assert servo_torque(1.0, 0.0, no_load) == pytest.approx(0.0, abs=1e-12)


def test_torque_limit_and_punch() -> None:
    p = ServoParams(torque_limit=0.5, voltage=12.0)
    assert servo_torque(1.0, 0.0, 0.0, p) == pytest.approx(0.5 * STALL)
    margin = DEFAULT_SERVO.compliance_margin * TICK
    ramp = DEFAULT_SERVO.punch_ramp * TICK
    stall = STALL * DEFAULT_SERVO.voltage_scale
    punch = DEFAULT_SERVO.punch
    # Inside the margin nothing; past margin + ramp the full punch on top of the slope.
    assert servo_torque(margin * 0.999, 0.0, 0.0) == 0.0
    past = margin + 2 * ramp
    expected = stall * (punch + 2 * ramp / (DEFAULT_SERVO.compliance_slope * TICK))
    assert servo_torque(past, 0.0, 0.0) == pytest.approx(expected, rel=1e-9)
    # Half-way up the ramp, half the punch.
    half = margin + 0.5 * ramp
    expected = stall * (0.5 * punch + 0.5 * ramp / (DEFAULT_SERVO.compliance_slope * TICK))
    assert servo_torque(half, 0.0, 0.0) == pytest.approx(expected, rel=1e-9)


def test_punch_keeps_the_law_continuous_with_finite_gradients() -> None:
    """No jump at the margin, and finite gradients.

    On a 1e-4-tick grid through the margin, neighbouring torques differ by at most the ramp's
    slope times the step; JAX's gradient is finite and matches it.
    """
    margin = DEFAULT_SERVO.compliance_margin * TICK
    step = 1e-4 * TICK
    e = margin + step * np.arange(-20_000, 20_000)
    tau = servo_torque(e, 0.0, 0.0)
    stall = STALL * DEFAULT_SERVO.voltage_scale
    max_slope = stall * (DEFAULT_SERVO.punch / (DEFAULT_SERVO.punch_ramp * TICK))
    max_slope += stall / (DEFAULT_SERVO.compliance_slope * TICK)
    assert np.max(np.abs(np.diff(tau))) <= max_slope * step * (1 + 1e-9)
    grad = jax.grad(lambda x: servo_torque(x, 0.0, 0.0, xp=jnp))
    g = float(grad(jnp.float32(margin + 0.25 * DEFAULT_SERVO.punch_ramp * TICK)))
    assert np.isfinite(g) and g == pytest.approx(max_slope, rel=1e-3)


def test_per_joint_parameter_arrays_broadcast() -> None:
    slopes = np.array([16.0, 32.0, 64.0])
    p = ServoParams(compliance_slope=slopes, voltage=12.0, punch=0.0)
    error = DEFAULT_SERVO.compliance_margin * TICK + 4 * TICK
    tau = servo_torque(np.full((2, 3), error), 0.0, 0.0, p)
    assert tau.shape == (2, 3)
    np.testing.assert_allclose(tau[0], STALL * 4 / slopes)


def test_numpy_and_jax_agree_and_jax_transforms() -> None:
    rng = np.random.default_rng(7)
    goal = rng.uniform(-0.3, 0.3, (8, 24))
    q = rng.uniform(-0.3, 0.3, (8, 24))
    qd = rng.uniform(-8.0, 8.0, (8, 24))
    p = ServoParams(voltage=11.1, punch=0.02)
    ref = servo_torque(goal, q, qd, p)
    fn = jax.jit(lambda g, x, v: servo_torque(g, x, v, p, xp=jnp))
    out = np.asarray(fn(goal, q, qd))
    np.testing.assert_allclose(out, ref, atol=FLOAT32_ATOL)
    # Gradient in the proportional region is -kp (restoring).
    margin = DEFAULT_SERVO.compliance_margin * TICK
    grad = jax.grad(lambda x: servo_torque(0.0, x, 0.0, xp=jnp))(jnp.float32(-(margin + 5 * TICK)))
    assert float(grad) == pytest.approx(-DEFAULT_SERVO.kp, rel=1e-4)  # past the punch ramp


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("compliance_slope", 0.0),
        ("compliance_margin", -1.0),
        ("punch", 1.5),
        ("punch_ramp", 0.0),
        ("voltage", -12.0),
    ],
)
def test_bad_parameters_raise(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        ServoParams(**{field: value})


def test_a_write_inside_a_step_splits_its_impulse() -> None:
    """The torque over a step a goal is written in: each goal's for its share of the step."""
    q, qd = np.zeros(4), np.zeros(4)
    before, after = np.full(4, 0.05), np.full(4, -0.2)
    share = np.array([1.0, 0.0, 0.25, 0.5])
    got = torque_across_write(before, after, share, q, qd)
    old, new = servo_torque(before, q, qd), servo_torque(after, q, qd)
    assert got == pytest.approx(share * old + (1.0 - share) * new, abs=ROUNDING_ATOL)
    assert got[0] == old[0] and got[1] == new[1]  # no write inside, and a write at its start
