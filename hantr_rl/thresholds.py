"""An adaptive foot-strike threshold from the leg's Jacobian and motion, fitted to true contacts.

The thesis ends its strike-detection work (4.2) by noting that Table 6's fixed thresholds were
not always enough in the faster gait, and that a dynamic threshold might come from the leg's
geometric Jacobian. This module is that model, kept as small as the runtime needs:

    threshold = min_ticks + softplus(w . f)   [ticks]

per leg and control period, compared with the same statistic as the fixed threshold (the mean
absolute regulating error of the leg, :func:`hantr_rl.gait_np.leg_errors`), in segment C only.
The features ``f`` (:data:`FEATURE_NAMES`, each divided by a fixed scale so the weights are of
order one) are:

- ``bias``: 1.
- ``foottip_speed``: the commanded foottip speed [m/s] (Table 6's only input).
- ``joint_speed``: mean absolute joint velocity [rad/s] estimated from two successive present
  readings in ticks: the servo's lag error grows with speed (back-EMF).
- ``jacobian_z``: mean absolute vertical row ``|J[2, j]|`` of the leg's geometric Jacobian at the
  present reading [m/rad]: the joint torque a unit vertical ground force causes, so how strongly a
  strike (and the leg's own weight) shows in the regulating errors.
- ``target_height``: the swing phase, as the foot target's height above the nominal support
  plane [m] (the gait's ``info["target_height"]``): contacts are expected near 0. A height
  rather than a fraction of segment C, so that the model carries over to other descent depths.

Fitting (:func:`fit`, JAX and optax, imported only there) minimises a smooth surrogate over the
samples in segment C of gait rollouts with detection disabled, so that each descent runs into the
ground and both labels occur (``y`` = the simulator's true contact)::

    z = (error - threshold) / temperature
    loss = mean(w_false * (1 - y) * softplus(z) + w_delay * y * softplus(-z))

The first term prices a strike signalled in mid-air (the gait would freeze the leg there), the
second every period a foot in contact goes undetected (detection delay; the body is lifted).

Evaluation (:func:`first_crossings`) latches the first crossing of each descent, as the gait
does. On a rollout with detection disabled, the trajectory is the same as a closed-loop rollout
with the detector up to its first detection, so precision, recall and delay computed this way
(:func:`hantr_rl.metrics.strike_stats`) are those the detector would have had, for that first
detection of each descent.

Everything except :func:`fit` is numpy: the robot's runtime evaluates :meth:`ThresholdModel.
threshold` with :meth:`ThresholdModel.from_arrays` of an exported ``.npz`` (no jax).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from hantr_rl import kinematics_np, spec
from hantr_rl.atomic import write_npz_atomic

FEATURE_NAMES = ("bias", "foottip_speed", "joint_speed", "jacobian_z", "target_height")
FEATURE_SCALE = np.array([1.0, 0.3, 2.0, 0.2, 0.02])
"""Divisors of the raw features (1, m/s, rad/s, m/rad, m): keep the weights of order one."""
NUM_FEATURES = len(FEATURE_NAMES)


def _softplus(x: np.ndarray) -> np.ndarray:
    return np.logaddexp(0.0, x)


def _inv_softplus(y: float) -> float:
    return float(y + math.log(-math.expm1(-y)))


def leg_features(
    foottip_speed: np.ndarray | float,
    present_ticks: np.ndarray,
    previous_ticks: np.ndarray,
    dt: float,
    target_height: np.ndarray,
) -> np.ndarray:
    """Features of every leg (numpy): (..., 24) readings -> (..., 6, F).

    Args:
        foottip_speed: commanded foottip speed [m/s], broadcastable to the batch shape ``...``.
        present_ticks: present positions [ticks], (..., 24), servo ID order.
        previous_ticks: the reading one control period earlier [ticks], (..., 24).
        dt: control period [s].
        target_height: foot targets above the support plane [m], (..., 6) (the gait's
            ``info["target_height"]``).

    Returns:
        Scaled features (..., 6, :data:`NUM_FEATURES`), in :data:`FEATURE_NAMES` order.
    """
    if not dt > 0:
        raise ValueError(f"dt must be > 0 s, got {dt}")
    present = np.asarray(present_ticks, dtype=float)
    batch = present.shape[:-1]
    legs = (spec.NUM_LEGS, spec.JOINTS_PER_LEG)
    q = spec.ticks_to_rad(present).reshape(batch + legs)
    qd = (present - np.asarray(previous_ticks, dtype=float)) * (spec.AX12_RAD_PER_TICK / dt)
    joint_speed = np.abs(qd.reshape(batch + legs)).mean(axis=-1)
    jac = kinematics_np.leg_jacobian(q, np.arange(spec.NUM_LEGS))  # (..., 6, 3, 4)
    jz = np.abs(jac[..., 2, :]).mean(axis=-1)
    speed = np.broadcast_to(np.asarray(foottip_speed, dtype=float)[..., None], jz.shape)
    raw = np.stack(
        [np.ones_like(jz), speed, joint_speed, jz, np.asarray(target_height, dtype=float)], -1
    )
    return raw / FEATURE_SCALE


@dataclass(frozen=True)
class ThresholdModel:
    """The fitted threshold model; plain numpy, for the runtime.

    Attributes:
        weights: (F,) weights of the scaled features, :data:`FEATURE_NAMES` order.
        min_ticks: the threshold never falls below this [ticks].
    """

    weights: np.ndarray
    min_ticks: float = 2.0

    def __post_init__(self) -> None:
        """Check the shapes and values."""
        w = np.asarray(self.weights, dtype=float)
        if w.shape != (NUM_FEATURES,) or not np.all(np.isfinite(w)):
            raise ValueError(f"weights must be {NUM_FEATURES} finite numbers, got {self.weights}")
        if not (math.isfinite(self.min_ticks) and self.min_ticks >= 0):
            raise ValueError(f"min_ticks must be >= 0, got {self.min_ticks}")
        object.__setattr__(self, "weights", w)

    @classmethod
    def constant(cls, ticks: float, min_ticks: float = 2.0) -> ThresholdModel:
        """A model that always answers ``ticks`` (e.g. a Table 6 entry, the fit's start)."""
        if not ticks > min_ticks:
            raise ValueError(f"ticks ({ticks}) must exceed min_ticks ({min_ticks})")
        w = np.zeros(NUM_FEATURES)
        w[0] = _inv_softplus(ticks - min_ticks)
        return cls(w, min_ticks)

    @classmethod
    def imitate(
        cls, features: np.ndarray, thresholds: np.ndarray, min_ticks: float = 2.0
    ) -> ThresholdModel:
        """Least-squares model of given thresholds (e.g. Table 6's): the fit's usual start.

        Solves ``features @ w = softplus^-1(thresholds - min_ticks)``, so the model reproduces
        ``thresholds`` where the features can express them.
        """
        x = np.asarray(features, dtype=float).reshape(-1, NUM_FEATURES)
        t = np.asarray(thresholds, dtype=float).reshape(-1) - min_ticks
        if x.shape[0] != t.shape[0] or not np.all(t > 0):
            raise ValueError("need one threshold above min_ticks per feature row")
        target = t + np.log(-np.expm1(-t))  # softplus^-1
        w, *_ = np.linalg.lstsq(x, target, rcond=None)
        return cls(w, min_ticks)

    def threshold(self, features: np.ndarray) -> np.ndarray:
        """Threshold [ticks] for features (..., F) -> (...)."""
        return self.min_ticks + _softplus(np.asarray(features) @ self.weights)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain numpy arrays describing the model (with the feature contract)."""
        return {
            "weights": self.weights.copy(),
            "min_ticks": np.asarray(self.min_ticks),
            "feature_scale": FEATURE_SCALE.copy(),
            "feature_names": np.asarray(FEATURE_NAMES),
        }

    @classmethod
    def from_arrays(cls, arrays: Any) -> ThresholdModel:
        """Inverse of :meth:`to_arrays`; refuses arrays made for other features."""
        names = tuple(str(n) for n in np.asarray(arrays["feature_names"]))
        scale = np.asarray(arrays["feature_scale"], dtype=float)
        if names != FEATURE_NAMES or not np.array_equal(scale, FEATURE_SCALE):
            raise ValueError(
                f"threshold model was made for features {names} scaled {scale}, this code "
                f"computes {FEATURE_NAMES} scaled {FEATURE_SCALE}: refit or update the code"
            )
        return cls(np.asarray(arrays["weights"], dtype=float), float(arrays["min_ticks"]))

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_arrays` to an ``.npz`` file atomically (temporary file + rename)."""
        write_npz_atomic(path, self.to_arrays())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ThresholdModel:
        """Read a model written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            return cls.from_arrays({k: data[k] for k in data.files})


@dataclass(frozen=True)
class StrikeDataset:
    """Per-step samples of rollouts with detection disabled, time-major (T, N, 6, ...).

    Attributes:
        features: scaled features (T, N, 6, F).
        error_ticks: mean absolute regulating error per leg (T, N, 6) [ticks].
        in_descent: the leg was in segment C (the detection window) (T, N, 6).
        contact: the simulator's true foot contact (T, N, 6).
        swinging: the leg was in segment A, B or C (T, N, 6).
        dt: control period [s].
    """

    features: np.ndarray
    error_ticks: np.ndarray
    in_descent: np.ndarray
    contact: np.ndarray
    swinging: np.ndarray
    dt: float

    def select(self, envs: Any) -> StrikeDataset:
        """The samples of some environments (an index or mask on axis N)."""
        return StrikeDataset(
            self.features[:, envs],
            self.error_ticks[:, envs],
            self.in_descent[:, envs],
            self.contact[:, envs],
            self.swinging[:, envs],
            self.dt,
        )


def dataset(
    present_ticks: np.ndarray,
    error_ticks: np.ndarray,
    in_descent: np.ndarray,
    target_height: np.ndarray,
    contact: np.ndarray,
    swinging: np.ndarray,
    foottip_speed: np.ndarray,
    dt: float,
) -> StrikeDataset:
    """Build a :class:`StrikeDataset` from a gait rollout's arrays.

    Args:
        present_ticks: readings (T, N, 24) [ticks]; step 0's previous reading is itself.
        error_ticks: per-leg mean absolute regulating error (T, N, 6) [ticks].
        in_descent: segment C flags (T, N, 6).
        target_height: foot targets above the support plane (T, N, 6) [m].
        contact: true contacts (T, N, 6).
        swinging: swing flags (T, N, 6).
        foottip_speed: commanded foottip speed of each environment (N,) [m/s].
        dt: control period [s].
    """
    present = np.asarray(present_ticks, dtype=float)
    previous = np.concatenate([present[:1], present[:-1]], axis=0)
    speed = np.broadcast_to(np.asarray(foottip_speed, dtype=float), present.shape[1:2])
    feats = leg_features(speed[None, :], present, previous, dt, target_height)
    return StrikeDataset(
        features=feats,
        error_ticks=np.asarray(error_ticks, dtype=float),
        in_descent=np.asarray(in_descent, bool),
        contact=np.asarray(contact, bool),
        swinging=np.asarray(swinging, bool),
        dt=float(dt),
    )


def first_crossings(
    error_ticks: np.ndarray, threshold_ticks: np.ndarray, in_descent: np.ndarray
) -> np.ndarray:
    """Where a latched detector fires: the first step of each descent with error > threshold.

    Args:
        error_ticks: (T, N, L) [ticks].
        threshold_ticks: (T, N, L) or broadcastable [ticks].
        in_descent: (T, N, L) detection window.

    Returns:
        (T, N, L) bool, at most one True per contiguous run of ``in_descent``.
    """
    window = np.asarray(in_descent, bool)
    over = window & (np.asarray(error_ticks) > np.asarray(threshold_ticks))
    fired = np.zeros_like(over)
    latched = np.zeros(over.shape[1:], bool)
    for t in range(over.shape[0]):
        latched &= window[t]  # a new descent re-arms the detector
        fired[t] = over[t] & ~latched
        latched |= over[t]
    return fired


def table6_thresholds(data: StrikeDataset) -> np.ndarray:
    """Table 6's fixed thresholds at each sample's commanded foottip speed (T, N, 6) [ticks]."""
    speed = data.features[..., FEATURE_NAMES.index("foottip_speed")] * FEATURE_SCALE[1]
    return np.interp(speed, spec.STRIKE_THRESHOLD_SPEEDS, spec.STRIKE_THRESHOLD_TICKS)


def score(model: ThresholdModel | np.ndarray, data: StrikeDataset, window: int = 10) -> Any:
    """:func:`hantr_rl.metrics.strike_stats` of first crossings on ``data``.

    ``model`` is a :class:`ThresholdModel` or thresholds (T, N, 6) [ticks], e.g.
    :func:`table6_thresholds`.
    """
    from hantr_rl import metrics

    thr = model.threshold(data.features) if isinstance(model, ThresholdModel) else model
    fired = first_crossings(data.error_ticks, thr, data.in_descent)
    return metrics.strike_stats(fired, data.contact, data.swinging, data.dt, window=window)


def surrogate_loss(
    model: ThresholdModel | np.ndarray,
    data: StrikeDataset,
    w_false: float = 1.0,
    w_delay: float = 1.0,
    temperature: float = 2.0,
) -> float:
    """The training objective of :func:`fit` (numpy), for comparing models on held-out data."""
    thr = model.threshold(data.features) if isinstance(model, ThresholdModel) else model
    z = (data.error_ticks - thr) / temperature
    y = data.contact.astype(float)
    per = w_false * (1.0 - y) * _softplus(z) + w_delay * y * _softplus(-z)
    m = data.in_descent
    return float(per[m].mean())


def fit(
    data: StrikeDataset,
    init: ThresholdModel,
    *,
    w_false: float = 1.0,
    w_delay: float = 1.0,
    temperature: float = 2.0,
    steps: int = 500,
    learning_rate: float = 0.05,
) -> ThresholdModel:
    """Fit the weights with optax (Adam, full batch) on the samples in segment C.

    Args:
        data: samples from rollouts with detection disabled (see the module docstring).
        init: starting model (e.g. :meth:`ThresholdModel.constant` of a Table 6 entry); its
            ``min_ticks`` is kept.
        w_false: weight of a mid-air signal (false strike).
        w_delay: weight of a contact period without a signal (delay).
        temperature: width of the smooth step [ticks].
        steps: optimiser steps.
        learning_rate: Adam step size.

    Returns:
        The fitted :class:`ThresholdModel` (numpy weights).
    """
    import jax
    import jax.numpy as jnp
    import optax

    m = np.asarray(data.in_descent, bool)
    if not m.any():
        raise ValueError("the dataset has no samples in segment C")
    y = data.contact[m].astype(np.float32)
    if y.min() == y.max():
        raise ValueError("the dataset needs samples both in contact and in the air")
    x = jnp.asarray(data.features[m], jnp.float32)
    err = jnp.asarray(data.error_ticks[m], jnp.float32)
    yj = jnp.asarray(y)
    floor = float(init.min_ticks)

    def loss(w: jax.Array) -> jax.Array:
        thr = floor + jax.nn.softplus(x @ w)
        z = (err - thr) / temperature
        per = w_false * (1.0 - yj) * jax.nn.softplus(z) + w_delay * yj * jax.nn.softplus(-z)
        return jnp.mean(per)

    opt = optax.adam(learning_rate)
    w = jnp.asarray(init.weights, jnp.float32)
    state = opt.init(w)

    @jax.jit
    def update(w: jax.Array, state: Any) -> tuple[jax.Array, Any]:
        g = jax.grad(loss)(w)
        upd, state = opt.update(g, state, w)
        return optax.apply_updates(w, upd), state

    for _ in range(steps):
        w, state = update(w, state)
    return ThresholdModel(np.asarray(w, dtype=float), floor)
