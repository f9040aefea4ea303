"""The robot spec against the thesis's tables: units, servo map, ticks, static transform."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hantr_rl import spec

TOL = 1e-12


def test_dh_table_in_si_units():
    """Table 3 in millimetres and degrees, converted once."""
    table_mm_deg = [
        (0, 0, 0, 90),
        (90, -18.5, 25.4, -90),
        (-29.5, 0, 81.6, 0),
        (-60.5, 0, 205.5, 0),
    ]
    for row, (theta, d, x, alpha) in zip(spec.DH, table_mm_deg, strict=True):
        assert row.theta == pytest.approx(math.radians(theta), abs=TOL)
        assert row.d == pytest.approx(d * 1e-3, abs=TOL)
        assert row.x == pytest.approx(x * 1e-3, abs=TOL)
        assert row.alpha == pytest.approx(math.radians(alpha), abs=TOL)
    assert spec.DH[0].cos_alpha == 0.0 and spec.DH[0].sin_alpha == 1.0
    assert spec.FEMUR_LENGTH == pytest.approx(0.0816) and spec.TIBIA_LENGTH == pytest.approx(0.2055)


def test_static_transform_is_eq2():
    for leg in range(6):
        a = math.radians(60 * leg)
        t = spec.static_transform(leg)
        np.testing.assert_allclose(
            t[:3, 3], [0.102 * math.cos(a), 0.102 * math.sin(a), 0.0385], atol=TOL
        )
        # J0's z axis is the Coxa (roll) axis: radial; its y axis points up.
        np.testing.assert_allclose(t[:3, 2], [math.cos(a), math.sin(a), 0.0], atol=TOL)
        np.testing.assert_allclose(t[:3, 1], [0.0, 0.0, 1.0], atol=TOL)
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=TOL)
    with pytest.raises(ValueError, match="leg must be in 0..5"):
        spec.static_transform(6)


def test_servo_id_map_is_eq1():
    ids = [spec.servo_id(leg, j) for leg in range(6) for j in range(4)]
    assert ids == list(range(24)) == list(spec.SERVO_IDS)
    assert spec.servo_id(3, 2) == 14 and spec.leg_joint_of(14) == (3, 2)
    assert all(
        spec.leg_joint_of(spec.servo_id(leg, j)) == (leg, j) for leg in range(6) for j in range(4)
    )
    with pytest.raises(ValueError, match="joint must be in 0..3"):
        spec.servo_id(0, 4)
    with pytest.raises(ValueError, match="servo ID must be in 0..23"):
        spec.leg_joint_of(24)


def test_ticks():
    """512 is 0 rad; 0..1023 spans 300 deg; about 0.29 deg a tick; out of range clips."""
    assert spec.rad_to_ticks(0.0) == 512
    assert spec.ticks_to_rad(512) == 0.0
    assert spec.ticks_to_rad(1023) - spec.ticks_to_rad(0) == pytest.approx(math.radians(300.0))
    assert math.degrees(spec.AX12_RAD_PER_TICK) == pytest.approx(0.2933, abs=1e-4)
    ticks = np.arange(1024)
    np.testing.assert_array_equal(spec.rad_to_ticks(spec.ticks_to_rad(ticks)), ticks)
    np.testing.assert_array_equal(spec.rad_to_ticks([-10.0, 10.0]), [0, 1023])
    assert spec.rad_to_ticks(math.radians(90.0)) == 512 + round(90.0 / (300.0 / 1023))


def test_limits_and_masses():
    np.testing.assert_allclose(np.degrees(spec.JOINT_LOWER), [-135, -90, -90, -45])
    np.testing.assert_allclose(np.degrees(spec.JOINT_UPPER), [135, 90, 135, 90])
    assert math.degrees(spec.COXA_CABLE_LIMIT) == pytest.approx(90.0)
    assert spec.MASS["servo_ax12a"] == pytest.approx(0.0546)
    assert spec.PART_COUNT["servo_ax12a"] == spec.NUM_JOINTS
    legs_and_servos = sum(spec.MASS[k] * n for k, n in spec.PART_COUNT.items())
    # Table 2's parts without the optional electronics agree with the robot as built (2.2 kg).
    assert legs_and_servos == pytest.approx(spec.MASS_AS_BUILT, rel=0.03)
    assert spec.AX12_NO_LOAD_SPEED == pytest.approx(59 * 2 * math.pi / 60)
    assert spec.FOOTTIP_RADIUS == pytest.approx(0.010)
