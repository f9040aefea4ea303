"""Rollout metrics on hand-built episodes whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hantr_rl import metrics

DT = 0.02


def test_summarize_matches_student_t():
    iv = metrics.summarize([1.0, 2.0, 3.0, 4.0])
    half = 3.182 * np.std([1, 2, 3, 4], ddof=1) / 2.0  # t(0.975, 3 dof)
    assert iv.mean == 2.5 and iv.n == 4
    assert iv.low == pytest.approx(2.5 - half) and iv.high == pytest.approx(2.5 + half)
    assert metrics.summarize([np.nan, 5.0]).n == 1 and math.isnan(metrics.summarize([]).mean)
    big = metrics.summarize(np.arange(1000.0))
    assert (big.high - big.mean) == pytest.approx(
        1.96 * np.std(np.arange(1000.0), ddof=1) / math.sqrt(1000)
    )


RATIO_COVERAGE_TOLERANCE = 0.05
"""Allowed shortfall of the bootstrap interval's coverage below its nominal 95 % (it is a
percentile bootstrap of 32 pairs, so a little under nominal is expected)."""


def test_ratio_of_means_pairs_seeds_and_covers_the_true_ratio():
    a, b = np.array([2.0, 4.0, 6.0, np.nan]), np.array([1.0, 2.0, 3.0, 5.0])
    iv = metrics.ratio_of_means(a, b)
    assert iv.mean == pytest.approx(2.0) and iv.n == 3  # the NaN pair is dropped
    assert iv.low == pytest.approx(2.0) and iv.high == pytest.approx(2.0)  # exact pairs: no spread
    assert metrics.ratio_of_means(a, b, seed=3) == iv  # deterministic
    with pytest.raises(ValueError, match="paired"):
        metrics.ratio_of_means(a, b[:2])
    # Coverage: paired seeds whose shared robot variation cancels in the ratio.
    rng = np.random.default_rng(1)
    hits, trials, true = 0, 200, 0.5
    for k in range(trials):
        robot = rng.lognormal(0.0, 0.5, 32)
        x = true * robot * rng.lognormal(0.0, 0.3, 32)
        y = robot * rng.lognormal(0.0, 0.3, 32)
        r = metrics.ratio_of_means(x, y, seed=k)  # E[x] / E[y] = 0.5
        hits += r.low <= true <= r.high
    assert hits / trials >= 0.95 - RATIO_COVERAGE_TOLERANCE


def test_speed_tracking_height():
    t = np.arange(51) * DT
    xy = np.zeros((51, 2, 2))
    xy[:, 0, 0] = 0.3 * t  # episode 0 walks +x at 0.3 m/s
    xy[:, 1, 1] = -0.1 * t  # episode 1 walks -y at 0.1 m/s
    speed = metrics.speed_along(xy, np.array([0.0, -math.pi / 2]), DT)
    np.testing.assert_allclose(speed, [0.3, 0.1], atol=1e-12)
    vel = np.tile([[0.3, 0.0], [0.0, -0.1]], (50, 1, 1))
    np.testing.assert_allclose(
        metrics.tracking_error(vel, np.array([[0.25, 0.0], [0.0, -0.1]])), [0.05, 0.0]
    )
    z = np.stack([0.2 + 0.01 * np.sin(t), np.full(51, 0.2)], axis=1)
    np.testing.assert_allclose(metrics.height_std(z), [np.std(0.01 * np.sin(t)), 0.0], atol=1e-15)
    with pytest.raises(ValueError, match="time-major"):
        metrics.height_std(np.zeros(5))


SLOPE = 0.1
"""Rise of the synthetic slope [m/m]."""


def test_support_height_is_level_up_a_slope_and_holds_through_gaps():
    """Walking up a slope at a steady height: the world z climbs, the support height does not.

    The support tripod's feet move back under the torso as it walks, so their mean height saws
    by the slope times the stride; the plane through them does not.
    """
    t = np.arange(51) * DT
    x = 0.2 * t  # torso x [m]
    az = np.radians(60.0 * np.arange(6))
    stride = 0.06 * ((t * 2.0) % 1.0 - 0.5)  # feet slide back by 60 mm a half period [m]
    fx = x[:, None] + 0.2 * np.cos(az)[None, :] - stride[:, None]
    fy = np.broadcast_to(0.2 * np.sin(az)[None, :], fx.shape)
    feet = np.stack([fx, fy, SLOPE * fx + 0.01], axis=-1)[:, None]  # (T, 1, 6, 3), 10 mm radius
    torso = np.stack([x, np.zeros_like(x), SLOPE * x + 0.2], axis=-1)[:, None]  # (T, 1, 3)
    contact = np.zeros((51, 1, 6), bool)
    contact[:, :, [0, 2, 4]] = True  # a tripod
    contact[0] = False  # no support at the start: NaN until the feet land
    contact[20:23, :, 2:] = False  # two feet only for three steps: held
    h = metrics.support_height(torso, feet, contact)
    assert np.isnan(h[0, 0])
    np.testing.assert_allclose(h[1:, 0], 0.19, atol=1e-12)
    assert metrics.height_std(h)[0] == pytest.approx(0.0, abs=1e-12)
    assert metrics.height_std(torso[..., 2])[0] > 0.5 * SLOPE * 0.2 * t[-1] / math.sqrt(12)
    assert metrics.body_lifts(h, 0.005)[0] == 0
    # Feet on a line (two legs and the one opposite): the level plane through their mean.
    line = contact.copy()
    line[:, :, :] = False
    line[:, :, [0, 3]] = True
    line[:, :, 1] = False
    feet_line = feet.copy()
    feet_line[:, :, 5] = feet[:, :, 0] + 0.5 * (feet[:, :, 3] - feet[:, :, 0])  # midway
    line[:, :, 5] = True
    h_line = metrics.support_height(torso, feet_line, line)
    mean_z = feet_line[:, 0, [0, 3, 5], 2].mean(axis=-1)
    np.testing.assert_allclose(h_line[:, 0], torso[:, 0, 2] - mean_z, atol=1e-12)
    with pytest.raises(ValueError, match="shapes differ"):
        metrics.support_height(torso, feet[:, :, :3], contact)


def test_yaw_drift_unwraps_the_heading():
    t = np.arange(101) * DT
    heading = np.stack([np.angle(np.exp(1j * (3.0 + 0.5 * t))), np.zeros(101)], axis=1)
    np.testing.assert_allclose(metrics.yaw_drift(heading, DT), [0.5, 0.0], atol=1e-12)


def test_strike_stats_counts_known_events():
    # One episode, two legs, 20 steps. Leg 0 swings 0..9 and touches down at step 6; the
    # detector fires at step 8 (latency 2 steps). Leg 1 swings 0..9, the detector fires at step
    # 3 with the foot in the air (a midair stop) and the touchdown at 7 is never detected.
    T = 20
    contact = np.zeros((T, 1, 2), bool)
    detected = np.zeros((T, 1, 2), bool)
    swinging = np.zeros((T, 1, 2), bool)
    swinging[:10] = True
    contact[6:, 0, 0] = True
    detected[8:10, 0, 0] = True
    contact[7:, 0, 1] = True
    detected[3:5, 0, 1] = True
    s = metrics.strike_stats(detected, contact, swinging, DT, window=5)
    assert s.detections[0] == 2 and s.touchdowns[0] == 2
    assert s.precision[0] == pytest.approx(0.5)
    assert s.recall[0] == pytest.approx(0.5)
    assert s.latency[0] == pytest.approx(2 * DT)
    assert s.midair_stops[0] == pytest.approx(1 / (T * DT))
    # A touchdown of a support leg is not a strike to detect.
    s2 = metrics.strike_stats(detected, contact, np.zeros_like(swinging), DT)
    assert s2.touchdowns[0] == 0 and math.isnan(s2.recall[0])
    with pytest.raises(ValueError, match="same"):
        metrics.strike_stats(detected, contact[:5], swinging, DT)


def test_detection_after_the_window_or_after_liftoff_is_missed():
    T = 30
    contact = np.zeros((T, 1, 1), bool)
    contact[5:12, 0, 0] = True  # touches at 5, lifts at 12
    swinging = np.ones((T, 1, 1), bool)
    late = np.zeros((T, 1, 1), bool)
    late[14, 0, 0] = True
    s = metrics.strike_stats(late, contact, swinging, DT, window=20)
    assert s.recall[0] == 0.0 and s.precision[0] == 0.0


def test_lifts_effort_slip_falls():
    z = np.full((40, 1), 0.2)
    z[10:13] = 0.21
    z[30:32] = 0.208
    assert metrics.body_lifts(z, 0.005)[0] == 2
    tsq = np.full((50, 2), 3.0)
    np.testing.assert_allclose(metrics.torque_effort(tsq, DT), [3.0, 3.0])
    feet = np.zeros((11, 1, 2, 2))
    feet[:, 0, 0, 0] = 0.01 * np.arange(11)  # leg 0 slides 0.5 m/s in contact
    contact = np.ones((11, 1, 2), bool)
    np.testing.assert_allclose(metrics.foot_slip(feet, contact, DT), [0.25])
    fell = np.zeros((10, 3), bool)
    fell[7, 1] = True
    np.testing.assert_array_equal(metrics.falls(fell), [0.0, 1.0, 0.0])


def test_heading_is_the_torso_x_axis_about_world_z():
    """A yaw quaternion gives its angle; a pitched and yawed one the yaw of its x axis."""
    angles = np.array([-3.0, -1.0, 0.0, 0.5, 2.5])
    yaw_only = np.stack([np.cos(angles / 2), 0 * angles, 0 * angles, np.sin(angles / 2)], -1)
    np.testing.assert_allclose(metrics.heading(yaw_only), angles, atol=1e-12)
    yaw, pitch = 0.7, 0.3  # Rz(yaw) Ry(pitch): x axis (cos p cos y, cos p sin y, -sin p)
    qz = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    qy = np.array([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0])
    w1, x1, y1, z1 = qz
    w2, x2, y2, z2 = qy
    q = np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )
    assert metrics.heading(q) == pytest.approx(yaw, abs=1e-12)
