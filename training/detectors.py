"""Fitting and scoring the learned strike detectors of :mod:`hantr_rl.strike_detector`.

The data are gait rollouts on the CPU batch with detection off, the simulator's true contact
ending each descent a few periods after touchdown (:func:`training.strikes.rollouts`):
every descent's readings are recorded in the air and in the first periods of contact, and up to
a detector's first detection the closed-loop gait would have seen the same readings. So the
events of :func:`hantr_rl.metrics.strike_events` on this data are those the detector would have
had, for its first detection of each descent.

- :func:`from_rollout` computes the detectors' features exactly as
  :class:`hantr_rl.strike_detector.DetectorRunner` does on the robot (the same history rule:
  an episode reset starts it again), plus the inputs of Table 6 and of the Jacobian-scaled
  threshold (:mod:`hantr_rl.thresholds`), so that all are scored on the same descents.
- :func:`fit_classifier` fits the MLP with optax (Adam, full batch, a weighted logistic loss on
  the periods of segment C: in contact or not).
- :func:`fit_dynamic` fits the free-swing model by least squares on the swinging legs' periods
  in the air, then its margin with optax on the surrogate loss of
  :func:`hantr_rl.thresholds.fit` (a smooth price of a mid-air signal and of each period of a
  contact not signalled).
- :func:`fired` and :func:`events` score any of them: a Table 6-style table name, a
  :class:`hantr_rl.thresholds.ThresholdModel` or a :class:`StrikeDetector`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hantr_rl import _strike_core as _core
from hantr_rl import gait_np, metrics, spec
from hantr_rl import thresholds as th
from hantr_rl.strike_detector import DETECTOR_FILE, FeatureTracker, StrikeDetector

__all__ = ["DETECTOR_FILE", "DetectorData", "fit_and_choose", "fit_classifier", "fit_dynamic"]

TABLES = ("thesis", "runtime")
"""Fixed threshold tables (``spec.STRIKE_THRESHOLD_TABLES``): Table 6 and the runtime loop's."""


@dataclass(frozen=True)
class DetectorData:
    """Per-period inputs and labels of rollouts with detection off, time-major (T, N, 6, ...).

    Attributes:
        features: the detectors' features (T, N, 6, F), :data:`hantr_rl._strike_core.FEATURE_NAMES`.
        threshold_features: :func:`hantr_rl.thresholds.leg_features` (T, N, 6, 5).
        error_ticks: mean absolute regulating error per leg (T, N, 6) [ticks].
        contact: the simulator's true foot contact (T, N, 6).
        in_descent: segment C, the detection window (T, N, 6).
        swinging: segments A to C (T, N, 6).
        done: episode ends (T, N).
        speed: commanded foottip speed of each environment (N,) [m/s].
        dt: control period [s].
    """

    features: np.ndarray
    threshold_features: np.ndarray
    error_ticks: np.ndarray
    contact: np.ndarray
    in_descent: np.ndarray
    swinging: np.ndarray
    done: np.ndarray
    speed: np.ndarray
    dt: float

    def select(self, envs: Any) -> DetectorData:
        """The data of some environments (an index or mask on axis N)."""
        return DetectorData(
            self.features[:, envs],
            self.threshold_features[:, envs],
            self.error_ticks[:, envs],
            self.contact[:, envs],
            self.in_descent[:, envs],
            self.swinging[:, envs],
            self.done[:, envs],
            self.speed[envs],
            self.dt,
        )


def from_rollout(r: Any, speed: np.ndarray) -> DetectorData:
    """The :class:`DetectorData` of a :class:`envs.gait_policy.GaitRollout`.

    ``speed`` (N,) is each environment's commanded foottip speed [m/s].
    """
    present = np.asarray(r.present_ticks, float)
    goal = np.asarray(r.goal_ticks, float)
    t_len, n = present.shape[:2]
    speed = np.broadcast_to(np.asarray(speed, float), (n,))
    feats = np.empty((t_len, n, spec.NUM_LEGS, _core.NUM_FEATURES))
    tracker = FeatureTracker((n,))  # the robot's own history rule, resets included
    for t in range(t_len):
        feats[t] = tracker.features(present[t], goal[t], speed, r.target_height[t])
        tracker.reset(np.asarray(r.done[t], bool))
    previous = np.concatenate([present[:1], present[:-1]], axis=0)
    restarted = np.concatenate([np.ones((1, n), bool), np.asarray(r.done[:-1], bool)], axis=0)
    previous = np.where(restarted[..., None], present, previous)
    thr_feats = th.leg_features(speed[None, :], present, previous, r.dt, r.target_height)
    return DetectorData(
        features=feats,
        threshold_features=thr_feats,
        error_ticks=np.asarray(r.error_ticks, float),
        contact=np.asarray(r.contact, bool),
        in_descent=np.asarray(r.in_descent, bool),
        swinging=np.asarray(r.swinging, bool),
        done=np.asarray(r.done, bool),
        speed=np.array(speed),
        dt=float(r.dt),
    )


def concat(parts: Sequence[DetectorData]) -> DetectorData:
    """Data of equal length side by side along the environment axis."""

    def cat(name: str, axis: int = 1) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in parts], axis=axis)

    return DetectorData(
        cat("features"),
        cat("threshold_features"),
        cat("error_ticks"),
        cat("contact"),
        cat("in_descent"),
        cat("swinging"),
        cat("done"),
        cat("speed", axis=0),
        parts[0].dt,
    )


def _samples(data: DetectorData) -> tuple[np.ndarray, np.ndarray]:
    """Features and contact labels of the periods in segment C (the detection window)."""
    m = data.in_descent
    x, y = data.features[m], data.contact[m]
    if not m.any() or y.all() or not y.any():
        raise ValueError("the data need periods of segment C both in contact and in the air")
    return x, y


def fit_classifier(
    data: DetectorData,
    *,
    hidden: Sequence[int] = (8,),
    steps: int = 2000,
    learning_rate: float = 3e-3,
    w_false: float = 10.0,
    seed: int = 0,
    bus_schedule: str = "runtime",
) -> StrikeDetector:
    """Fit the MLP classifier with optax (Adam, full batch) on the periods of segment C.

    The loss is the logistic loss of the contact label, a period in the air weighted
    ``w_false`` against one in contact (a mid-air signal freezes the leg in the air).

    Returns:
        A ``classifier`` :class:`StrikeDetector` (decision offset 0: fires at p > 0.5).
    """
    import jax
    import jax.numpy as jnp
    import optax

    x, y = _samples(data)
    x = _core.classifier_inputs(np, x)
    mean, std = x.mean(axis=0), x.std(axis=0)
    std = np.where(std > 1e-9, std, 1.0)  # a constant feature (e.g. one speed) stays as is
    xn = jnp.asarray((x - mean) / std, jnp.float32)
    yj = jnp.asarray(y, jnp.float32)
    sizes = [x.shape[1], *hidden, 1]
    keys = jax.random.split(jax.random.PRNGKey(seed), len(sizes) - 1)
    params = {}
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        params[f"w{i}"] = jax.random.normal(keys[i], (a, b), jnp.float32) / np.sqrt(a)
        params[f"b{i}"] = jnp.zeros(b, jnp.float32)
    # xn is standardised already; the saved detector gets the real mean and std.
    stats = {"mean": jnp.zeros(x.shape[1]), "std": jnp.ones(x.shape[1]), "offset": 0.0}

    def loss(p: dict[str, Any]) -> jax.Array:
        z = _core.mlp_logit(jnp, {**p, **stats}, xn)
        per = yj * jax.nn.softplus(-z) + w_false * (1.0 - yj) * jax.nn.softplus(z)
        return jnp.mean(per)

    opt = optax.adam(learning_rate)
    state = opt.init(params)

    @jax.jit
    def update(p: dict[str, Any], s: Any) -> tuple[dict[str, Any], Any]:
        g = jax.grad(loss)(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s

    for _ in range(steps):
        params, state = update(params, state)
    arrays = {k: np.asarray(v, float) for k, v in params.items()}
    arrays.update(mean=mean, std=std, offset=np.asarray(0.0))
    return StrikeDetector("classifier", arrays, bus_schedule, data.dt)


def fit_dynamic(
    data: DetectorData,
    *,
    steps: int = 500,
    learning_rate: float = 0.05,
    w_false: float = 10.0,
    temperature: float = 1.0,
    bus_schedule: str = "runtime",
) -> StrikeDetector:
    """Fit the free-swing model (least squares) and its margin (optax) of the dynamic detector.

    The model: each joint's step from the swinging legs' periods in the air (not the first
    period after a reset, whose history is a repeat). The margin ``m0 + m1 * speed`` [ticks]:
    the surrogate loss of :func:`hantr_rl.thresholds.fit` on the leg's mean absolute residual
    in segment C, a mid-air period weighted ``w_false`` against a contact period.
    """
    import jax
    import jax.numpy as jnp
    import optax

    fresh = np.concatenate([np.ones((1,) + data.done.shape[1:], bool), data.done[:-1]], axis=0)
    air = data.swinging & ~data.contact & ~fresh[..., None]
    if air.sum() < 10 * spec.JOINTS_PER_LEG:
        raise ValueError("the data have too few swinging periods in the air to fit the model")
    inputs = _core.dynamic_inputs(data.features[air], np)  # (K, 4 joints, 4)
    steps_now = data.features[air][:, _core.DPRESENT : _core.DPRESENT + spec.JOINTS_PER_LEG]
    coef = np.stack(
        [
            np.linalg.lstsq(inputs[:, j, :], steps_now[:, j], rcond=None)[0]
            for j in range(spec.JOINTS_PER_LEG)
        ]
    )
    x, y = _samples(data)
    resid = np.abs(_core.free_swing_residual(np, coef, x)).mean(axis=-1)
    rj, sj, yj = (jnp.asarray(a, jnp.float32) for a in (resid, x[:, _core.SPEED], y))

    def loss(m: jax.Array) -> jax.Array:
        z = (rj - (m[0] + m[1] * sj)) / temperature
        per = w_false * (1.0 - yj) * jax.nn.softplus(z) + yj * jax.nn.softplus(-z)
        return jnp.mean(per)

    opt = optax.adam(learning_rate)
    margin = jnp.asarray([float(np.percentile(resid[~y], 95)), 0.0], jnp.float32)
    state = opt.init(margin)

    @jax.jit
    def update(m: jax.Array, s: Any) -> tuple[jax.Array, Any]:
        g = jax.grad(loss)(m)
        u, s = opt.update(g, s, m)
        return optax.apply_updates(m, u), s

    for _ in range(steps):
        margin, state = update(margin, state)
    arrays = {"coef": coef, "margin": np.asarray(margin, float)}
    return StrikeDetector("dynamic", arrays, bus_schedule, data.dt)


def fired(detector: str | th.ThresholdModel | StrikeDetector, data: DetectorData) -> np.ndarray:
    """The decision of ``detector`` every period (T, N, 6) bool, before any latching.

    ``detector``: a table name of :data:`TABLES` (its fixed threshold at each environment's
    speed), a :class:`hantr_rl.thresholds.ThresholdModel` (the Jacobian-scaled threshold) or a
    :class:`StrikeDetector`.
    """
    if isinstance(detector, StrikeDetector):
        return detector.score(data.features) > 0.0
    if isinstance(detector, th.ThresholdModel):
        return data.error_ticks > detector.threshold(data.threshold_features)
    if detector in TABLES:
        thr = np.array([gait_np.strike_threshold(float(v), detector) for v in data.speed])
        return data.error_ticks > thr[None, :, None]
    raise ValueError(f"unknown detector {detector!r}: a table of {TABLES} or a fitted model")


def events(detector: str | th.ThresholdModel | StrikeDetector, data: DetectorData) -> Any:
    """:func:`hantr_rl.metrics.strike_events` of ``detector`` on ``data``."""
    return metrics.strike_events(
        fired(detector, data), data.contact, data.in_descent, data.dt, data.done
    )


def score_rows(
    candidates: dict[str, str | th.ThresholdModel | StrikeDetector],
    cells: dict[str, DetectorData],
) -> list[dict[str, Any]]:
    """One row per cell, foottip speed and candidate: the events' summary (see metrics)."""
    rows = []
    for cell, data in cells.items():
        for v in np.unique(data.speed):
            sub = data.select(data.speed == v)
            for name, det in candidates.items():
                stats = events(det, sub).summary()
                rows.append({"cell": cell, "foottip_speed": float(v), "detector": name, **stats})
    return rows


def fit_and_choose(
    data: dict[str, DetectorData],
    threshold_model: th.ThresholdModel | None = None,
    *,
    hidden: Sequence[int] = (8,),
    steps: int = 2000,
    seed: int = 0,
    bus_schedule: str = "runtime",
) -> tuple[StrikeDetector, list[dict[str, Any]]]:
    """Fit both learned detectors, score all, keep the learned one with the best held-out F1.

    Fitted on the even environments of every terrain, scored on the odd ones; the merit is the
    mean F1 over the cells, then the mean median delay.

    Args:
        data: terrain name -> data (environments alternate directions of travel, so even and
            odd indices are different directions at every speed, as
            :func:`training.strikes.rollouts` lays them out).
        threshold_model: the Jacobian-scaled threshold to score beside them, if fitted.
        hidden: the classifier's hidden widths (:func:`fit_classifier`).
        steps: the classifier's optimiser steps.
        seed: the classifier's initialisation seed.
        bus_schedule: the schedule the data were read on.

    Returns:
        The chosen detector and the held-out rows of :func:`score_rows` (Table 6, the runtime
        table, the Jacobian-scaled threshold, the dynamic model and the classifier).
    """
    train, test = [], {}
    for name, d in data.items():
        idx = np.arange(d.speed.size)
        train.append(d.select(idx % 2 == 0))
        test[name] = d.select(idx % 2 == 1)
    train_data = concat(train)
    learned = {
        "dynamic": fit_dynamic(train_data, bus_schedule=bus_schedule),
        "classifier": fit_classifier(
            train_data, hidden=hidden, steps=steps, seed=seed, bus_schedule=bus_schedule
        ),
    }
    candidates: dict[str, Any] = {"table6": "thesis", "runtime_table": "runtime"}
    if threshold_model is not None:
        candidates["jacobian"] = threshold_model
    candidates.update(learned)
    rows = score_rows(candidates, test)

    def merit(name: str) -> tuple[float, float]:
        mine = [r for r in rows if r["detector"] == name]
        f1 = np.nanmean([r["f1"] for r in mine])
        delay = np.nanmean([r["delay_median"] for r in mine])
        return (float(f1), -float(delay))

    best = max(learned, key=merit)
    return learned[best], rows


def summary_lines(rows: Sequence[dict[str, Any]]) -> list[str]:
    """One line per cell and detector of :func:`score_rows`' rows: means over the speeds."""
    out = []
    cells = list(dict.fromkeys(r["cell"] for r in rows))
    names = list(dict.fromkeys(r["detector"] for r in rows))
    for cell in cells:
        for name in names:
            mine = [r for r in rows if r["cell"] == cell and r["detector"] == name]

            def mean(key: str, rows: list[dict[str, Any]] = mine) -> float:
                values = [r[key] for r in rows if np.isfinite(r[key])]
                return float(np.mean(values)) if values else float("nan")

            out.append(
                f"{cell:>10} {name:>13}: F1 {mean('f1'):.2f} ({mean('f1_worst_leg'):.2f}), "
                f"delay {1e3 * mean('delay_median'):.0f} ms, mid-air {mean('midair_per_s'):.2f}/s"
            )
    return out
