"""Rollout metrics for batched episodes, and means with 95% confidence intervals.

Every function takes time-major arrays, ``(T, N, ...)``: ``T`` control steps of period ``dt``
of ``N`` episodes (seeds). Per-episode values come back as ``(N,)``; :func:`summarize` turns
them into a mean with a 95% Student-t interval over the episodes, :func:`ratio_of_means` two
paired sets into a ratio with a 95% bootstrap interval.

Definitions (the benchmark and the thesis experiments use them as written here):

- **Foot strikes** are judged per leg against the simulator's true contacts. A *touchdown* is a
  rising edge of the true contact of a leg that was swinging; a *detection* is a rising edge of
  the detector's output. A detection is a true positive when the foot is in contact at that step;
  otherwise it is a **midair stop** (a false strike: the gait freezes the leg in the air). A
  touchdown is recalled when a detection follows it within ``window`` steps, before the foot
  lifts again; the **latency** is the time from touchdown to that detection.
- **Strike events per descent** (:func:`strike_events`, for the learned detectors of
  :mod:`hantr_rl.strike_detector`, scored on rollouts with detection off): a *descent* is a
  contiguous run of periods of one leg in segment C, the detection window. Its *touchdown* is
  the first period in it with the foot in true contact (a foot that enters C on the ground
  touches down in C's first period). Its *detection* is the first period in it in which the
  detector fires (the gait latches that one: it ends the descent). A detection at or after the
  touchdown is a *true strike*, and its **detection delay** is the periods from touchdown to
  detection times ``dt``; a detection before the touchdown, or in a descent without one, is a
  **false strike** (a mid-air stop); a touchdown without a detection is a *miss*. Precision,
  recall and F1 count these events; mid-air stops are per robot and second.
- A **body lift** is a rising edge of the torso rising more than ``lift_threshold`` above its
  episode median: the symptom of a strike detected late, when the descending leg pushes the
  robot up.
- **Foot slip** is the mean horizontal speed of feet in true contact.
- The **support height** is the torso's height above the plane of the feet that carry it (a
  least-squares plane through the feet in true contact, evaluated under the torso), held at its
  last value while fewer than :data:`MIN_SUPPORT_FEET` touch. On flat ground it is the world
  height up to a constant; up a slope or the steps it stays level where the world height climbs,
  so its spread measures steadiness, not the climb. A plain mean of the feet's heights would
  not: up a slope it saws by the slope times the stride as the support moves under the torso.
  Body lifts and the height std are taken on it.
- **Yaw drift** is the heading's net change per second, unwrapped, from the first step to the
  last: what a straight-walking command turns into; the tracking error is measured along the
  robot's own heading, so drift is not counted twice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Interval:
    """A mean with its 95% confidence interval over episodes."""

    mean: float
    low: float
    high: float
    n: int

    def __str__(self) -> str:
        """``mean [low, high]`` with four significant digits."""
        return f"{self.mean:.4g} [{self.low:.4g}, {self.high:.4g}]"


# Two-sided 97.5% quantiles of Student's t for small samples; the normal 1.96 beyond.
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
         9: 2.262, 10: 2.228, 12: 2.179, 15: 2.131, 20: 2.086, 25: 2.060, 30: 2.042, 40: 2.021,
         60: 2.000, 120: 1.980}  # fmt: skip


def _t975(dof: int) -> float:
    if dof <= 0:
        return math.nan
    keys = sorted(_T975)
    for k in keys:
        if dof <= k:
            return _T975[k]
    return 1.96


def summarize(values: np.ndarray) -> Interval:
    """Mean and 95% Student-t confidence interval of per-episode ``values`` (N,); NaNs dropped."""
    v = np.asarray(values, dtype=float).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    mean = float(v.mean())
    if v.size == 1:
        return Interval(mean, math.nan, math.nan, 1)
    half = _t975(v.size - 1) * float(v.std(ddof=1)) / math.sqrt(v.size)
    return Interval(mean, mean - half, mean + half, int(v.size))


RATIO_BOOTSTRAP_DRAWS = 10_000
"""Resamples of :func:`ratio_of_means`'s bootstrap interval."""


def ratio_of_means(a: np.ndarray, b: np.ndarray, seed: int = 0) -> Interval:
    """``mean(a) / mean(b)`` of paired per-episode values (N,), with a 95% bootstrap interval.

    Episode ``i`` of ``a`` and of ``b`` are the same seed (e.g. one randomised robot walked by
    two gaits), so the pairs are resampled together: the percentile interval of the ratio over
    :data:`RATIO_BOOTSTRAP_DRAWS` resamples of the seeds, deterministic for ``seed``. Pairs with
    a NaN on either side are dropped. ``n`` is the number of pairs used.
    """
    a = np.asarray(a, dtype=float).reshape(-1)
    b = np.asarray(b, dtype=float).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"ratio_of_means: a and b must be paired, got {a.shape} and {b.shape}")
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    if a.size == 0 or b.mean() <= 0.0:
        return Interval(math.nan, math.nan, math.nan, int(a.size))
    ratio = float(a.mean() / b.mean())
    if a.size == 1:
        return Interval(ratio, math.nan, math.nan, 1)
    idx = np.random.default_rng(seed).integers(0, a.size, size=(RATIO_BOOTSTRAP_DRAWS, a.size))
    with np.errstate(divide="ignore", invalid="ignore"):
        draws = a[idx].mean(axis=1) / b[idx].mean(axis=1)
    low, high = np.nanpercentile(draws, [2.5, 97.5])
    return Interval(ratio, float(low), float(high), int(a.size))


def _check(name: str, a: np.ndarray, ndim: int) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != ndim:
        raise ValueError(f"{name} must be time-major with {ndim} dimensions, got shape {a.shape}")
    return a


def speed_along(torso_xy: np.ndarray, heading: np.ndarray, dt: float) -> np.ndarray:
    """Mean speed along ``heading`` [m/s] per episode: displacement over duration.

    Args:
        torso_xy: torso position in the world (T, N, 2) [m].
        heading: direction of travel, unit vectors (N, 2) or angles (N,) [rad].
        dt: control period [s].
    """
    torso_xy = _check("torso_xy", torso_xy, 3)
    heading = np.asarray(heading, dtype=float)
    if heading.ndim == 1:
        heading = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    disp = torso_xy[-1] - torso_xy[0]
    return np.einsum("ni,ni->n", disp, heading) / (dt * (torso_xy.shape[0] - 1))


def tracking_error(velocity_xy: np.ndarray, command_xy: np.ndarray) -> np.ndarray:
    """Mean norm of the planar velocity error [m/s] per episode, (T, N, 2) each -> (N,)."""
    velocity_xy = _check("velocity_xy", velocity_xy, 3)
    return np.linalg.norm(velocity_xy - np.asarray(command_xy), axis=-1).mean(axis=0)


MIN_SUPPORT_FEET = 3
"""Feet in contact needed for a support plane: fewer (a fall, a hop) hold the last height."""
_MIN_SPREAD = 1e-6  # [m^4]: a support polygon flatter than this (collinear feet) has no plane


def support_height(torso: np.ndarray, feet: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """The torso's height above the plane of its feet in contact, under the torso [m], (T, N).

    The plane ``z = a (x - x_t) + b (y - y_t) + c`` is fitted by least squares to the feet in
    true contact, with ``x_t, y_t`` the torso's position, so ``c`` is the plane's height under the
    torso. Up a slope it is the slope; over steps, the flight of steps the feet stand on. Where
    the feet in contact lie on a line, the plane is the level one through their mean height.

    Args:
        torso: torso position in the world (T, N, 3) [m].
        feet: foot positions in the world (T, N, L, 3) [m].
        contact: true foot contact (T, N, L).

    Returns:
        (T, N); NaN until :data:`MIN_SUPPORT_FEET` feet first touch, then held through steps
        with fewer.
    """
    torso = _check("torso", torso, 3)
    feet = _check("feet", feet, 4)
    contact = _check("contact", contact, 3).astype(bool)
    if feet.shape[:3] != contact.shape or feet.shape[:2] != torso.shape[:2]:
        raise ValueError(
            f"shapes differ: torso {torso.shape}, feet {feet.shape}, contact {contact.shape}"
        )
    w = contact.astype(float)
    dx = feet[..., 0] - torso[..., None, 0]
    dy = feet[..., 1] - torso[..., None, 1]
    z = feet[..., 2]
    n = w.sum(axis=-1)

    def total(v: np.ndarray) -> np.ndarray:
        return (w * v).sum(axis=-1)

    # Normal equations of the weighted fit, one 3 x 3 system per step and episode.
    sx, sy, sz = total(dx), total(dy), total(z)
    a = np.stack(
        [
            np.stack([total(dx * dx), total(dx * dy), sx], axis=-1),
            np.stack([total(dx * dy), total(dy * dy), sy], axis=-1),
            np.stack([sx, sy, n], axis=-1),
        ],
        axis=-2,
    )
    rhs = np.stack([total(dx * z), total(dy * z), sz], axis=-1)
    ok = (n >= MIN_SUPPORT_FEET) & (np.abs(np.linalg.det(a)) > _MIN_SPREAD)
    eye = np.broadcast_to(np.eye(3), a.shape)
    c = np.linalg.solve(np.where(ok[..., None, None], a, eye), rhs[..., None])[..., 2, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        level = sz / n
    under = np.where(ok, c, level)
    h = np.where(n >= MIN_SUPPORT_FEET, torso[..., 2] - under, np.nan)
    for t in range(1, h.shape[0]):  # hold the last support height through a gap
        h[t] = np.where(np.isnan(h[t]), h[t - 1], h[t])
    return h


def height_std(height: np.ndarray) -> np.ndarray:
    """Standard deviation of a torso height over time [m] per episode, (T, N) -> (N,).

    NaN steps (no support height yet, :func:`support_height`) are left out.
    """
    h = _check("height", height, 2)
    with np.errstate(invalid="ignore"):
        return np.nanstd(h, axis=0) if np.isnan(h).any() else h.std(axis=0)


def heading(quat: np.ndarray) -> np.ndarray:
    """Heading [rad] of the torso's x axis about world z, of unit (w, x, y, z) quaternions.

    ``quat`` (..., 4) -> (...,): MuJoCo's free-joint orientation, the yaw that
    :func:`yaw_drift` takes.
    """
    w, x, y, z = np.moveaxis(np.asarray(quat), -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_drift(heading: np.ndarray, dt: float) -> np.ndarray:
    """Absolute net heading change per second [rad/s] per episode, (T, N) [rad] -> (N,)."""
    h = np.unwrap(_check("heading", heading, 2), axis=0)
    return np.abs(h[-1] - h[0]) / (dt * (h.shape[0] - 1))


def _rising(x: np.ndarray) -> np.ndarray:
    x = x.astype(bool)
    prev = np.concatenate([np.zeros_like(x[:1]), x[:-1]], axis=0)
    return x & ~prev


@dataclass(frozen=True)
class StrikeStats:
    """Foot-strike detection against true contacts, per episode (N,) each.

    Attributes:
        precision: true detections / all detections (NaN with no detection).
        recall: recalled touchdowns / touchdowns (NaN with no touchdown).
        latency: mean touchdown-to-detection delay of recalled touchdowns [s].
        midair_stops: detections with the foot in the air, per second [1/s].
        detections: number of detections.
        touchdowns: number of touchdowns.
    """

    precision: np.ndarray
    recall: np.ndarray
    latency: np.ndarray
    midair_stops: np.ndarray
    detections: np.ndarray
    touchdowns: np.ndarray


def strike_stats(
    detected: np.ndarray,
    contact: np.ndarray,
    swinging: np.ndarray,
    dt: float,
    window: int = 10,
) -> StrikeStats:
    """Score a strike detector against the simulator's true contacts.

    Args:
        detected: detector output per leg (T, N, L), truthy while a strike is signalled.
        contact: true foot contact (T, N, L).
        swinging: whether each leg is in its swing phase (T, N, L); touchdowns of support legs
            (e.g. re-contact after a slip) are not strikes to detect.
        dt: control period [s].
        window: steps after a touchdown within which a detection recalls it.
    """
    detected = _check("detected", detected, 3).astype(bool)
    contact = _check("contact", contact, 3).astype(bool)
    swinging = _check("swinging", swinging, 3).astype(bool)
    if not (detected.shape == contact.shape == swinging.shape):
        raise ValueError(
            f"detected {detected.shape}, contact {contact.shape} and swinging {swinging.shape} "
            "must have the same (T, N, L) shape"
        )
    t_len, n, _ = detected.shape
    det = _rising(detected)
    touch = _rising(contact) & swinging
    true_det = det & contact
    n_det = det.sum(axis=(0, 2))
    n_true = true_det.sum(axis=(0, 2))
    n_touch = touch.sum(axis=(0, 2))
    recalled = np.zeros(n)
    lat_sum = np.zeros(n)
    for t in np.argwhere(touch):
        ti, ni, li = t
        end = min(t_len, ti + window + 1)
        seg_det = det[ti:end, ni, li]
        seg_contact = contact[ti:end, ni, li]
        lifted = np.flatnonzero(~seg_contact)
        stop = lifted[0] if lifted.size else seg_det.size
        hits = np.flatnonzero(seg_det[:stop])
        # A detection already on at touchdown (a rising edge before it) counts as immediate.
        already = detected[ti, ni, li] and not det[ti, ni, li]
        if hits.size:
            recalled[ni] += 1
            lat_sum[ni] += hits[0] * dt
        elif already:
            recalled[ni] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(n_det > 0, n_true / np.maximum(n_det, 1), np.nan)
        recall = np.where(n_touch > 0, recalled / np.maximum(n_touch, 1), np.nan)
        latency = np.where(recalled > 0, lat_sum / np.maximum(recalled, 1), np.nan)
    duration = t_len * dt
    return StrikeStats(
        precision=precision,
        recall=recall,
        latency=latency,
        midair_stops=(n_det - n_true) / duration,
        detections=n_det,
        touchdowns=n_touch,
    )


@dataclass(frozen=True)
class StrikeEvents:
    """Event counts of a strike detector per leg, and its delays (see the module docstring).

    Attributes:
        true_strikes: (L,) detections at or after the touchdown.
        false_strikes: (L,) detections before the touchdown or without one (mid-air stops).
        misses: (L,) touchdowns without a detection.
        delays: (K,) detection delay of every true strike [s].
        robot_seconds: episodes times their scored length [s], the mid-air rate's denominator.
    """

    true_strikes: np.ndarray
    false_strikes: np.ndarray
    misses: np.ndarray
    delays: np.ndarray
    robot_seconds: float

    def f1(self, per_leg: bool = False) -> float | np.ndarray:
        """F1 of the events: pooled over the legs, or per leg (L,); NaN without events."""
        tp, fp, fn = (
            (self.true_strikes, self.false_strikes, self.misses)
            if per_leg
            else (self.true_strikes.sum(), self.false_strikes.sum(), self.misses.sum())
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(tp + fp + fn > 0, 2.0 * tp / (2.0 * tp + fp + fn), np.nan)

    def summary(self) -> dict[str, float]:
        """Pooled precision, recall, F1, the worst leg's F1, the median delay [s], mid-air/s."""
        tp, fp, fn = self.true_strikes.sum(), self.false_strikes.sum(), self.misses.sum()
        nan = float("nan")
        return {
            "precision": float(tp / (tp + fp)) if tp + fp else nan,
            "recall": float(tp / (tp + fn)) if tp + fn else nan,
            "f1": float(self.f1()),
            "f1_worst_leg": float(np.nanmin(self.f1(per_leg=True))),
            "delay_median": float(np.median(self.delays)) if self.delays.size else nan,
            "midair_per_s": float(fp / self.robot_seconds),
            "touchdowns": float(tp + fn),
        }


def strike_events(
    fired: np.ndarray,
    contact: np.ndarray,
    in_descent: np.ndarray,
    dt: float,
    done: np.ndarray | None = None,
) -> StrikeEvents:
    """Score a detector's output by descents (see the module docstring's definitions).

    Args:
        fired: the detector's decision each period (T, N, L), before any latching.
        contact: true foot contact (T, N, L).
        in_descent: the detection window, segment C (T, N, L).
        dt: control period [s].
        done: episode ends (T, N), optional: a descent that an episode end or the rollout's end
            cuts short is not scored.
    """
    fired = _check("fired", fired, 3).astype(bool)
    contact = _check("contact", contact, 3).astype(bool)
    window = _check("in_descent", in_descent, 3).astype(bool)
    if not (fired.shape == contact.shape == window.shape):
        raise ValueError(
            f"fired {fired.shape}, contact {contact.shape} and in_descent {window.shape} must "
            "have the same (T, N, L) shape"
        )
    if not dt > 0:
        raise ValueError(f"dt must be > 0 s, got {dt}")
    t_len, n, legs = fired.shape
    cut = np.zeros((t_len, n), bool) if done is None else np.asarray(done, bool)
    if cut.shape != (t_len, n):
        raise ValueError(f"done must be (T, N) = {(t_len, n)}, got {cut.shape}")
    tp, fp, fn = np.zeros(legs), np.zeros(legs), np.zeros(legs)
    delays = []
    starts = window & ~np.concatenate([np.zeros((1, n, legs), bool), window[:-1]], axis=0)
    for t0, i, leg in np.argwhere(starts):
        t = t0
        while t < t_len and window[t, i, leg]:
            t += 1
        if t == t_len or cut[t0:t, i].any():
            continue  # cut short: its outcome is unknown
        hits = np.flatnonzero(fired[t0:t, i, leg])
        touch = np.flatnonzero(contact[t0:t, i, leg])
        if hits.size and (not touch.size or hits[0] < touch[0]):
            fp[leg] += 1
        elif touch.size and hits.size:
            tp[leg] += 1
            delays.append((hits[0] - touch[0]) * dt)
        elif touch.size:
            fn[leg] += 1
    return StrikeEvents(tp, fp, fn, np.asarray(delays, float), float(n * t_len * dt))


def body_lifts(height: np.ndarray, lift_threshold: float = 0.005) -> np.ndarray:
    """Number of times per episode the torso rises ``lift_threshold`` [m] above its median.

    ``height`` (T, N) [m] is a torso height (the world's or :func:`support_height`); NaN steps
    never count.
    """
    z = _check("height", height, 2)
    with np.errstate(invalid="ignore"):
        median = np.nanmedian(z, axis=0) if np.isnan(z).any() else np.median(z, axis=0)
        return _rising(z - median > lift_threshold).sum(axis=0)


def torque_effort(torque_sq: np.ndarray, dt: float) -> np.ndarray:
    """Time integral of the summed squared joint torques per second [N^2 m^2].

    Args:
        torque_sq: sum over joints of squared torques at each step (T, N) [N^2 m^2].
        dt: control period [s].
    """
    t = _check("torque_sq", torque_sq, 2)
    return t.sum(axis=0) * dt / (t.shape[0] * dt)


def foot_slip(feet_xy: np.ndarray, contact: np.ndarray, dt: float) -> np.ndarray:
    """Mean horizontal speed of feet in contact [m/s] per episode.

    Args:
        feet_xy: foot positions in the world (T, N, L, 2) [m].
        contact: true contact (T, N, L).
        dt: control period [s].
    """
    feet_xy = _check("feet_xy", feet_xy, 4)
    contact = _check("contact", contact, 3).astype(bool)
    speed = np.linalg.norm(np.diff(feet_xy, axis=0), axis=-1) / dt  # (T-1, N, L)
    both = contact[1:] & contact[:-1]  # in contact across the step
    with np.errstate(invalid="ignore"):
        return np.where(
            both.any(axis=(0, 2)), (speed * both).sum(axis=(0, 2)) / both.sum(axis=(0, 2)), 0.0
        )


def falls(fell: np.ndarray) -> np.ndarray:
    """Whether each episode fell (tipped or touched down with the torso), (T, N) -> (N,) 0/1."""
    return _check("fell", fell, 2).astype(bool).any(axis=0).astype(float)
