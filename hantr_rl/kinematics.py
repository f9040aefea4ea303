"""Differentiable HAntR leg kinematics in JAX (thesis 3.2): DKT, IKT, limits and Jacobian.

Pure functions of arrays that broadcast over leading dimensions; the caller jits and vmaps.
``leg`` may be a Python int, an integer array, or a traced integer (under ``vmap`` over legs).
Concrete leg indices are validated on the host; traced ones cannot be, and are clamped by JAX's
gather semantics. Results keep the input's float dtype (float32 or float64).

The numpy twin :mod:`hantr_rl.kinematics_np` has the same names and results; both are written
once in :mod:`hantr_rl._kinematics_core`.

Frames: R0 is the torso frame (z up); J0..J3 and E are each leg's D-H frames (eq. 4). Units: m, rad.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hantr_rl import _kinematics_core as _core
from hantr_rl import spec
from hantr_rl._kinematics_core import IKStatus

__all__ = [
    "IKStatus",
    "body_dkt",
    "body_ikt",
    "j0_origin",
    "leg_dkt",
    "leg_frame",
    "leg_frames",
    "leg_ikt",
    "leg_jacobian",
    "leg_reachable",
]

_LEGS = jnp.arange(spec.NUM_LEGS)


def _check_leg(leg: int | jax.Array) -> None:
    if isinstance(leg, jax.core.Tracer):
        return
    _core.check_leg(leg)


def _float(x: jax.Array) -> jax.Array:
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def leg_dkt(q: jax.Array, leg: int | jax.Array) -> jax.Array:
    """Foottip position of ``leg`` in R0 (thesis eq. 5).

    Args:
        q: joint angles (Coxa, Trochanter, Femur, Tibia) [rad], shape (..., 4).
        leg: leg index 0..5, broadcastable with ``q[..., 0]``.

    Returns:
        Foottip point E in R0 [m], shape (..., 3).
    """
    _check_leg(leg)
    return _core.leg_dkt(jnp, _float(q), leg)


def leg_frames(q: jax.Array, leg: int | jax.Array) -> jax.Array:
    """Homogeneous frames J0, J1, J2, J3, E of ``leg`` in R0 (eq. 4): (..., 4) -> (..., 5, 4, 4).

    Frame ``k`` is the static transform times the first ``k`` D-H matrices; joint j turns about
    frame j's z axis, J2 is the Femur joint, J3 the knee, frame 4 the foottip E.
    """
    _check_leg(leg)
    return _core.leg_frames(jnp, _float(q), leg)


def leg_frame(q: jax.Array, leg: int | jax.Array, k: int) -> jax.Array:
    """Frame ``k`` (0 = J0, 1..3 = J1..J3, 4 = foottip E) of ``leg`` in R0, (..., 4, 4) [m]."""
    if not 0 <= k <= spec.JOINTS_PER_LEG:
        raise ValueError(f"frame index k must be in 0..{spec.JOINTS_PER_LEG}, got {k}")
    return leg_frames(q, leg)[..., k, :, :]


def j0_origin(leg: int | jax.Array) -> jax.Array:
    """Origin of J0 (Coxa-Trochanter axes' intersection) of ``leg`` in R0 [m], (..., 3)."""
    _check_leg(leg)
    leg = jnp.asarray(leg)
    return jnp.stack(jnp.broadcast_arrays(*_core.j0_origin(jnp, leg, jnp.result_type(float))), -1)


def leg_jacobian(q: jax.Array, leg: int | jax.Array) -> jax.Array:
    """Translational geometric Jacobian ``d c / d q`` of the foottip in R0, by autodiff.

    Args:
        q: joint angles [rad], (..., 4).
        leg: leg index 0..5, broadcastable with ``q[..., 0]``.

    Returns:
        (..., 3, 4) [m/rad]; column j is the foottip velocity per unit rate of joint j.
    """
    _check_leg(leg)
    single = jax.jacfwd(lambda qq, ll: _core.leg_dkt(jnp, qq, ll))
    return jnp.vectorize(single, signature="(4),()->(3,4)")(_float(q), jnp.asarray(leg))


def leg_reachable(
    q: jax.Array, *, cable_safe: bool = False, dof3: bool = False, tol: float = spec.KINEMATICS_EPS
) -> jax.Array:
    """Whether ``q`` (..., 4) [rad] lies within the joint limits of Table 4, inclusive of ``tol``.

    Args:
        q: joint angles [rad], (..., 4).
        cable_safe: limit Coxa to +-90 deg, the real robot's cable-safe range (thesis 4.1).
        dof3: the thesis's 3-DoF mode: additionally require ``q0 = 0`` (within ``tol``).
        tol: tolerance on every limit [rad].

    Returns:
        Boolean array (...,); NaN angles are never reachable.
    """
    return _core.leg_reachable(jnp, _float(q), cable_safe=cable_safe, dof3=dof3, tol=tol)


def leg_ikt(
    c: jax.Array, o: jax.Array, leg: int | jax.Array, *, reach_under: bool = True
) -> tuple[jax.Array, jax.Array]:
    """Inverse kinematics with the ideal foottip orientation constraint (thesis eq. 6 to 19).

    The Femur-Tibia plane is the plane through J0 that contains ``c`` and the direction ``o``;
    Coxa and Trochanter set that plane (Coxa always within +-90 deg, so the cable-safe limit holds),
    Femur and Tibia solve the planar circle intersection with the knee "up" (concave leg).
    ``o = [0, 0, -1]`` gives ``q0 = 0``, the thesis's 3-DoF (PhantomX-like) mode. Targets under
    the torso (radially inside J0) are solved unless ``reach_under`` is False.

    Total: no NaN or inf for any input, and finite gradients w.r.t. ``c`` and ``o``.

    Args:
        c: target foottip position in R0 [m], (..., 3).
        o: ideal foottip orientation, a free vector in R0 of any length, (..., 3).
        leg: leg index 0..5, broadcastable with ``c[..., 0]``.
        reach_under: solve targets radially inside J0 (default); False refuses them with
            ``BEHIND_J0`` (thesis 3.2.2's restriction, kept by its 3-DoF slope gait).

    Returns:
        ``(q, status)``: joint angles (..., 4) [rad] and an int32 :class:`IKStatus` (...,).
        ``status == 0`` means solved within the limits; for ``JOINT_LIMITS`` ``q`` is the
        solution outside the limits, for every other failure ``q`` is zero.
    """
    _check_leg(leg)
    return _core.leg_ikt(jnp, _float(c), _float(o), leg, reach_under=reach_under)


def body_dkt(q: jax.Array) -> jax.Array:
    """All six foottips in R0 [m]: ``q`` (..., 6, 4) or (..., 24) [rad] -> (..., 6, 3)."""
    q = _float(q)
    if q.shape[-1] == spec.NUM_JOINTS:
        q = q.reshape(q.shape[:-1] + (spec.NUM_LEGS, spec.JOINTS_PER_LEG))
    return _core.leg_dkt(jnp, q, _LEGS)


def body_ikt(
    c: jax.Array, o: jax.Array, *, reach_under: bool = True
) -> tuple[jax.Array, jax.Array]:
    """IKT of all six legs: ``c`` (..., 6, 3) [m], ``o`` (..., 3) or (..., 6, 3).

    Returns ``q`` (..., 6, 4) [rad] and ``status`` (..., 6); see :func:`leg_ikt`.
    """
    o = _float(o)
    if o.ndim == 1 or o.shape[-2:] != (spec.NUM_LEGS, 3):
        o = o[..., None, :]
    return _core.leg_ikt(jnp, _float(c), o, _LEGS, reach_under=reach_under)
