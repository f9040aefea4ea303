"""numpy twin of :mod:`hantr_rl.kinematics`, for the robot's runtime: same names, same results.

It imports no jax (a test checks), so it runs on the robot's ARM computer with numpy alone. All
functions broadcast over leading dimensions and are vectorised; SI units (metres, radians).
"""

from __future__ import annotations

import numpy as np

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

_LEGS = np.arange(spec.NUM_LEGS)


def _float(x: np.ndarray | float) -> np.ndarray:
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def leg_dkt(q: np.ndarray, leg: int | np.ndarray) -> np.ndarray:
    """Foottip of ``leg`` in R0 [m] (thesis eq. 5): ``q`` (..., 4) [rad] -> (..., 3)."""
    _core.check_leg(leg)
    return _core.leg_dkt(np, _float(q), leg)


def leg_frames(q: np.ndarray, leg: int | np.ndarray) -> np.ndarray:
    """Frames J0, J1, J2, J3, E of ``leg`` in R0 (eq. 4): (..., 4) -> (..., 5, 4, 4)."""
    _core.check_leg(leg)
    return _core.leg_frames(np, _float(q), leg)


def leg_frame(q: np.ndarray, leg: int | np.ndarray, k: int) -> np.ndarray:
    """Frame ``k`` (0 = J0 ... 4 = foottip E) of ``leg`` in R0, (..., 4, 4)."""
    if not 0 <= k <= spec.JOINTS_PER_LEG:
        raise ValueError(f"frame index k must be in 0..{spec.JOINTS_PER_LEG}, got {k}")
    return leg_frames(q, leg)[..., k, :, :]


def j0_origin(leg: int | np.ndarray) -> np.ndarray:
    """Origin of J0 (Coxa-Trochanter axes' intersection) of ``leg`` in R0 [m], (..., 3)."""
    _core.check_leg(leg)
    return np.stack(np.broadcast_arrays(*_core.j0_origin(np, np.asarray(leg), np.float64)), -1)


def leg_jacobian(q: np.ndarray, leg: int | np.ndarray) -> np.ndarray:
    """Translational geometric Jacobian d c / d q of the foottip in R0, (..., 3, 4) [m/rad]."""
    _core.check_leg(leg)
    return _core.leg_jacobian_geometric(np, _float(q), leg)


def leg_reachable(
    q: np.ndarray, *, cable_safe: bool = False, dof3: bool = False, tol: float = spec.KINEMATICS_EPS
) -> np.ndarray:
    """Whether ``q`` (..., 4) [rad] lies within Table 4's limits (inclusive of ``tol`` [rad]).

    ``cable_safe`` limits Coxa to +-90 deg; ``dof3`` also demands q0 = 0 (the 3-DoF mode).
    """
    return _core.leg_reachable(np, _float(q), cable_safe=cable_safe, dof3=dof3, tol=tol)


def leg_ikt(
    c: np.ndarray, o: np.ndarray, leg: int | np.ndarray, *, reach_under: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse kinematics with an ideal foottip orientation (thesis eq. 6 to 19).

    Args:
        c: target foottip in R0 [m], (..., 3).
        o: ideal foottip orientation in R0 (any length), (..., 3); ``[0, 0, -1]`` gives q0 = 0.
        leg: leg index 0..5 (int or integer array).
        reach_under: solve targets radially inside J0 (default); False refuses them with
            ``BEHIND_J0`` (thesis 3.2.2's restriction, kept by its 3-DoF slope gait).

    Returns:
        ``(q, status)``: joint angles (..., 4) [rad], always finite, and an int32
        :class:`IKStatus` per leg (0 = solved within the limits).
    """
    _core.check_leg(leg)
    with np.errstate(all="ignore"):  # masked-out lanes may compute inf before being replaced
        return _core.leg_ikt(np, _float(c), _float(o), leg, reach_under=reach_under)


def body_dkt(q: np.ndarray) -> np.ndarray:
    """All six foottips in R0 [m]: ``q`` (..., 6, 4) or (..., 24) [rad] -> (..., 6, 3)."""
    q = _float(q)
    if q.shape[-1] == spec.NUM_JOINTS:
        q = q.reshape(q.shape[:-1] + (spec.NUM_LEGS, spec.JOINTS_PER_LEG))
    return _core.leg_dkt(np, q, _LEGS)


def body_ikt(
    c: np.ndarray, o: np.ndarray, *, reach_under: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """IKT of all six legs: ``c`` (..., 6, 3) [m], ``o`` (..., 3) or (..., 6, 3).

    Returns ``q`` (..., 6, 4) [rad] and ``status`` (..., 6); see :func:`leg_ikt`.
    """
    o = _float(o)
    if o.ndim == 1 or o.shape[-2:] != (spec.NUM_LEGS, 3):
        o = o[..., None, :]
    with np.errstate(all="ignore"):
        return _core.leg_ikt(np, _float(c), o, _LEGS, reach_under=reach_under)
