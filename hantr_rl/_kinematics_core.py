"""The thesis's leg kinematics written once, over an array namespace ``xp`` (numpy or jax.numpy).

:mod:`hantr_rl.kinematics` binds these functions to ``jax.numpy`` (differentiable, jit/vmap-able)
and :mod:`hantr_rl.kinematics_np` to ``numpy`` (for the robot). Writing the mathematics once keeps
the two from drifting apart; the tests still compare them numerically, and compare both against an
independent literal 4x4 Denavit-Hartenberg product.

Everything is structure-of-arrays: a leg's joint vector ``q[..., j]`` is split into per-joint
arrays and each transform is written out element by element, with the D-H table's exact zeros and
ones folded at trace time (Python level), so no 4x4 matrix is ever built on the hot path.

Functions are total: no input makes them produce NaN or inf. Where a computation would divide by
zero or leave its domain, the inputs are swapped for a safe stand-in *before* the operation (the
"double where" pattern), so that gradients stay finite as well.

This module imports neither numpy nor jax at run time; the namespace is passed in.
"""

from __future__ import annotations

import enum
import math
from typing import Any

from hantr_rl import spec

_ZERO = 0.0  # a Python-level exact zero: terms multiplied by it are dropped at trace time


_MIN_TARGET_OFFSET = 1e-12  # [m] a target closer than this to J0 is "at J0": singular
_MIN_ORIENTATION = 1e-30  # an orientation vector with no component above this is zero
_BEHIND_EPS = 1e-9  # relative: a target this close to the J0 xy plane counts as behind it


class IKStatus(enum.IntEnum):
    """Why an inverse kinematic task did or did not solve; checked in this order."""

    OK = 0
    """Solved, and the solution lies within the joint limits (Table 4)."""
    NONFINITE = 1
    """The target or orientation contains NaN or inf."""
    SINGULAR = 2
    """``o`` is zero, or within ``spec.IKT_MIN_PLANE_ANGLE`` of the line from J0 to ``c``
    (eq. 6): the Femur-Tibia plane is undefined or too sensitive to the target to command."""
    BEHIND_J0 = 3
    """The target is not on the J0 z-positive (radially outward) side of the leg; only with
    ``reach_under=False`` (thesis 3.2.2's restriction, the 3-DoF mode's "no reach under the
    torso")."""
    TOO_FAR = 4
    """Femur and Tibia cannot reach: ``d >= f + t`` (eq. 13 to 16)."""
    TOO_CLOSE = 5
    """The target is too close to the Femur joint: ``d <= |f - t|``."""
    JOINT_LIMITS = 6
    """Solved, but the solution lies outside the joint limits; ``q`` holds that solution."""


# --------------------------------------------------------------------------------------------
# Python-level arithmetic that drops exact-zero terms, so constant zeros cost nothing
# --------------------------------------------------------------------------------------------
def _is_zero(a: Any) -> bool:
    return isinstance(a, float) and a == 0.0


def _mul(a: Any, k: float) -> Any:
    """``a * k`` for a constant ``k``; exact 0 and 1 fold away."""
    if k == 0.0 or _is_zero(a):
        return _ZERO
    if k == 1.0:
        return a
    if k == -1.0:
        return -a
    return a * k


def _add(*terms: Any) -> Any:
    out: Any = _ZERO
    for t in terms:
        if _is_zero(t):
            continue
        out = t if _is_zero(out) else out + t
    return out


def _rot(c: Any, s: Any, x: Any, y: Any) -> tuple[Any, Any]:
    """Rotate the 2-vector (x, y) by the angle whose cosine and sine are ``c``, ``s``."""
    x2 = _add(_prod(c, x), _neg(_prod(s, y)))
    y2 = _add(_prod(s, x), _prod(c, y))
    return x2, y2


def _prod(a: Any, b: Any) -> Any:
    if _is_zero(a) or _is_zero(b):
        return _ZERO
    if isinstance(a, float):
        return _mul(b, a)
    if isinstance(b, float):
        return _mul(a, b)
    return a * b


def _materialise(xp: Any, a: Any, like: Any) -> Any:
    """Turn a folded Python constant or a broadcastable array into one shaped like ``like``."""
    if isinstance(a, float):
        return xp.full(like.shape, a, dtype=like.dtype)
    return _broadcast(xp, a, like.shape)


def _broadcast(xp: Any, a: Any, shape: tuple) -> Any:
    """``xp.broadcast_to(a, shape)``, skipped where ``a`` has the shape already.

    The same array either way (jax.numpy returns ``a`` itself then), but numpy's broadcast_to
    costs microseconds of Python on the robot's six-leg arrays, a dozen times an IKT.
    """
    return a if xp.shape(a) == tuple(shape) else xp.broadcast_to(a, shape)


# --------------------------------------------------------------------------------------------
# Leg placement: the static transform R0 -> J0 (eq. 2)
# --------------------------------------------------------------------------------------------
_LEG_COS = tuple(spec._snap(math.cos(a)) for a in spec.LEG_AZIMUTH)
_LEG_SIN = tuple(spec._snap(math.sin(a)) for a in spec.LEG_AZIMUTH)
_M = tuple(tuple(float(v) for v in row) for row in spec.MOUNT_ROTATION)  # J0 -> azimuth frame


def check_leg(leg: Any) -> None:
    """Validate a concrete leg index on the host; raises ``ValueError`` saying what to fix."""
    import numpy as np  # host-side validation only; numpy is a dependency of every install

    arr = np.asarray(leg)
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"leg must be an integer index 0..5 (or an integer array), got {leg!r}")
    if arr.size and (arr.min() < 0 or arr.max() >= spec.NUM_LEGS):
        raise ValueError(
            f"leg must be in 0..{spec.NUM_LEGS - 1}, got values in {arr.min()}..{arr.max()}"
        )


def _leg_cs(xp: Any, leg: Any, dtype: Any) -> tuple[Any, Any]:
    """Cos and sin of the leg's azimuth; a table lookup, so ``leg`` may be traced."""
    if isinstance(leg, int):
        return _LEG_COS[leg], _LEG_SIN[leg]
    leg = xp.asarray(leg)
    if xp.__name__ == "numpy":
        return _numpy_leg_constants(xp, leg, dtype)[:2]
    # Under XLA a chain of selects over six constants is about 4x faster than a gather.
    c = xp.full(leg.shape, _LEG_COS[0], dtype=dtype)
    s = xp.full(leg.shape, _LEG_SIN[0], dtype=dtype)
    for i in range(1, spec.NUM_LEGS):
        c = xp.where(leg == i, _LEG_COS[i], c)
        s = xp.where(leg == i, _LEG_SIN[i], s)
    return c, s


def _j0_to_r0_point(xp: Any, p: tuple[Any, Any, Any], leg: Any, dtype: Any) -> tuple[Any, ...]:
    """A point given in J0 coordinates, in R0 coordinates."""
    a = tuple(_add(*(_mul(p[k], _M[i][k]) for k in range(3))) for i in range(3))
    a = (_add(a[0], spec.MOUNT_RADIUS), a[1], _add(a[2], spec.MOUNT_HEIGHT))
    cl, sl = _leg_cs(xp, leg, dtype)
    x, y = _rot(cl, sl, a[0], a[1])
    return x, y, a[2]


def _r0_to_j0_vector(xp: Any, v: tuple[Any, Any, Any], leg: Any, dtype: Any) -> tuple[Any, ...]:
    """A free vector given in R0 coordinates, in J0 coordinates (rotation only)."""
    cl, sl = _leg_cs(xp, leg, dtype)
    x, y = _rot(cl, _neg(sl), v[0], v[1])  # undo Rz(leg azimuth)
    a = (x, y, v[2])
    return tuple(_add(*(_mul(a[i], _M[i][k]) for i in range(3))) for k in range(3))  # M^T a


def _neg(a: Any) -> Any:
    return _ZERO if _is_zero(a) else -a


def j0_origin(xp: Any, leg: Any, dtype: Any) -> tuple[Any, Any, Any]:
    """J0's origin in R0 [m]; Python floats for an int leg, arrays for an array leg."""
    return _j0_to_r0_point(xp, (_ZERO, _ZERO, _ZERO), leg, dtype)


# --------------------------------------------------------------------------------------------
# Denavit-Hartenberg steps (eq. 3), as point maps
# --------------------------------------------------------------------------------------------
def _joint_cs(xp: Any, row: spec.DHRow, qj: Any) -> tuple[Any, Any]:
    """Cos and sin of ``theta + q``, with the constant offset folded in by the sum formulas."""
    cq, sq = xp.cos(qj), xp.sin(qj)
    return _joint_cs_from(row, cq, sq)


def _joint_cs_from(row: spec.DHRow, cq: Any, sq: Any) -> tuple[Any, Any]:
    ct, st = spec._snap(math.cos(row.theta)), spec._snap(math.sin(row.theta))
    c = _add(_mul(cq, ct), _neg(_mul(sq, st)))
    s = _add(_mul(sq, ct), _mul(cq, st))
    return c, s


def _dh_forward(row: spec.DHRow, c: Any, s: Any, p: tuple[Any, Any, Any]) -> tuple[Any, ...]:
    """Map a point from frame j+1 into frame j: ``Rz(t) Tz(d) Tx(x) Rx(alpha) p``."""
    ca, sa = row.cos_alpha, row.sin_alpha
    px = _add(p[0], row.x)
    py = _add(_mul(p[1], ca), _neg(_mul(p[2], sa)))
    pz = _add(_mul(p[1], sa), _mul(p[2], ca))
    x, y = _rot(c, s, px, py)
    return x, y, _add(pz, row.d)


def _dh_inverse(row: spec.DHRow, c: Any, s: Any, p: tuple[Any, Any, Any]) -> tuple[Any, ...]:
    """Map a point from frame j into frame j+1 (the inverse of :func:`_dh_forward`)."""
    ca, sa = row.cos_alpha, row.sin_alpha
    x, y = _rot(c, _neg(s), p[0], p[1])
    z = _add(p[2], -row.d if row.d else _ZERO)
    x = _add(x, -row.x if row.x else _ZERO)
    # Rx(alpha)^T
    y2 = _add(_mul(y, ca), _mul(z, sa))
    z2 = _add(_neg(_mul(y, sa)), _mul(z, ca))
    return x, y2, z2


# --------------------------------------------------------------------------------------------
# Direct kinematics
# --------------------------------------------------------------------------------------------
def leg_dkt(xp: Any, q: Any, leg: Any) -> Any:
    """Foottip position of ``leg`` in R0 [m] (eq. 5); ``q`` (..., 4) [rad] -> (..., 3)."""
    q = xp.asarray(q)
    dtype = q.dtype
    p: tuple[Any, Any, Any] = (_ZERO, _ZERO, _ZERO)
    for j in reversed(range(spec.JOINTS_PER_LEG)):
        c, s = _joint_cs(xp, spec.DH[j], q[..., j])
        p = _dh_forward(spec.DH[j], c, s, p)
    p = _j0_to_r0_point(xp, p, leg, dtype)
    like = q[..., 0] + xp.zeros(xp.shape(leg), dtype=dtype)
    return xp.stack([_materialise(xp, v, like) for v in p], axis=-1)


def leg_frames(xp: Any, q: Any, leg: Any) -> Any:
    """All link frames of ``leg`` in R0 (eq. 4): ``q`` (..., 4) -> (..., 5, 4, 4).

    Frame ``k`` is ``S * DH_0(q_0) ... DH_{k-1}(q_{k-1})``: k = 0 is J0 (the static transform),
    k = 1..3 are J1..J3 (J2 is the Femur joint, J3 the knee), k = 4 is the foottip frame E.
    Revolute joint j turns about the z axis of frame j.
    """
    q = xp.asarray(q)
    dtype = q.dtype
    like = q[..., 0] + xp.zeros(xp.shape(leg), dtype=dtype)
    zero, one = xp.zeros_like(like), xp.ones_like(like)
    # Frame 0: the static transform, its columns are J0's axes in R0.
    cols = []
    for k in range(3):
        e = tuple(1.0 if i == k else _ZERO for i in range(3))
        origin = j0_origin(xp, leg, dtype)
        pt = _j0_to_r0_point(xp, e, leg, dtype)
        cols.append(tuple(_add(pt[i], _neg(origin[i])) for i in range(3)))
    rot = [[_materialise(xp, cols[k][i], like) for k in range(3)] for i in range(3)]
    org = [_materialise(xp, v, like) for v in j0_origin(xp, leg, dtype)]
    frames = [_homogeneous(xp, rot, org, zero, one)]
    for j, row in enumerate(spec.DH):
        c, s = _joint_cs(xp, row, q[..., j])
        ca, sa = row.cos_alpha, row.sin_alpha
        # Local DH matrix rows (eq. 3).
        local_r = [
            [c, _neg(_prod(s, ca)), _prod(s, sa)],
            [s, _prod(c, ca), _neg(_prod(c, sa))],
            [_ZERO, sa, ca],
        ]
        local_t = [_prod(c, row.x), _prod(s, row.x), row.d]
        new_rot = [
            [_add(*(_prod(rot[i][m], local_r[m][k]) for m in range(3))) for k in range(3)]
            for i in range(3)
        ]
        new_org = [
            _add(org[i], *(_prod(rot[i][m], local_t[m]) for m in range(3))) for i in range(3)
        ]
        rot = [[_materialise(xp, v, like) for v in r] for r in new_rot]
        org = [_materialise(xp, v, like) for v in new_org]
        frames.append(_homogeneous(xp, rot, org, zero, one))
    return xp.stack(frames, axis=-3)


def _homogeneous(xp: Any, rot: list, org: list, zero: Any, one: Any) -> Any:
    rows = [xp.stack([rot[i][0], rot[i][1], rot[i][2], org[i]], axis=-1) for i in range(3)]
    rows.append(xp.stack([zero, zero, zero, one], axis=-1))
    return xp.stack(rows, axis=-2)


def leg_jacobian_geometric(xp: Any, q: Any, leg: Any) -> Any:
    """Translational geometric Jacobian of the foottip in R0, (..., 3, 4) [m/rad].

    Column j is ``z_j x (p_E - o_j)`` with ``z_j``, ``o_j`` the axis and origin of frame j.
    """
    f = leg_frames(xp, q, leg)
    p_e = f[..., 4, :3, 3]
    cols = [xp.cross(f[..., j, :3, 2], p_e - f[..., j, :3, 3]) for j in range(spec.JOINTS_PER_LEG)]
    return xp.stack(cols, axis=-1)


# --------------------------------------------------------------------------------------------
# Joint limits (Table 4)
# --------------------------------------------------------------------------------------------
def leg_reachable(
    xp: Any,
    q: Any,
    *,
    cable_safe: bool = False,
    dof3: bool = False,
    tol: float = spec.KINEMATICS_EPS,
) -> Any:
    """Whether ``q`` (..., 4) [rad] lies within Table 4's limits (inclusive, ``tol`` [rad]).

    ``cable_safe`` limits Coxa to +-90 deg (the real robot's cable); ``dof3`` additionally demands
    ``q0 = 0`` (within ``tol``), the thesis's 3-DoF mode. NaN is never reachable.
    """
    q = xp.asarray(q)
    lo = spec.JOINT_LOWER_CABLE_SAFE if cable_safe else spec.JOINT_LOWER
    hi = spec.JOINT_UPPER_CABLE_SAFE if cable_safe else spec.JOINT_UPPER
    ok = None
    for j in range(spec.JOINTS_PER_LEG):
        okj = (q[..., j] >= float(lo[j]) - tol) & (q[..., j] <= float(hi[j]) + tol)
        ok = okj if ok is None else ok & okj
    if dof3:
        ok = ok & (xp.abs(q[..., 0]) <= tol)
    return ok


# --------------------------------------------------------------------------------------------
# Inverse kinematics with the ideal foottip orientation (eq. 6 to 19, as in hantr-facts.md)
# --------------------------------------------------------------------------------------------
def leg_ikt(xp: Any, c: Any, o: Any, leg: Any, *, reach_under: bool = True) -> tuple[Any, Any]:
    """Joint angles that put the foottip of ``leg`` at ``c`` with the FTP containing ``o``.

    The equations solve one branch of the leg's joint space (the one the thesis chooses): Coxa
    within +-90 deg (eq. 7's directionless plane normal, n_x >= 0 in J0 coordinates) and the
    knee bent upwards (eq. 17's "upper" point, Tibia angle below its straight-knee value
    ``-theta_3``). On that branch every target is solved, inside J0's radius (under the torso)
    as well as outside; the only refusals are the singular set (``o`` within
    ``spec.IKT_MIN_PLANE_ANGLE`` of ``c - J0``), targets out of the Femur-Tibia annulus, and
    non-finite input.

    Args:
        xp: array namespace.
        c: target foottip position in R0 [m], (..., 3).
        o: ideal foottip orientation, a free vector in R0 (any length), (..., 3).
        leg: leg index 0..5, an int or an integer array broadcastable with ``c[..., 0]``.
        reach_under: solve targets radially inside J0 too (default). ``False`` refuses them
            with ``BEHIND_J0``: the thesis's 3.2.2 restriction, which its 4-DoF slope gait
            lifted ("was allowed to reach under the robot body") and its 3-DoF one kept.

    Returns:
        ``(q, status)``: ``q`` (..., 4) [rad], finite for every input; ``status`` (...,) int32
        :class:`IKStatus`. Where ``status`` is neither OK nor JOINT_LIMITS, ``q`` is zero.
    """
    c = xp.asarray(c)
    o = xp.asarray(o)
    dtype = xp.result_type(c.dtype, o.dtype, xp.float32)
    c = c if c.dtype == dtype else c.astype(dtype)
    o = o if o.dtype == dtype else o.astype(dtype)
    shape = xp.broadcast_shapes(c.shape[:-1], o.shape[:-1], xp.shape(leg))
    c = _broadcast(xp, c, shape + (3,))
    o = _broadcast(xp, o, shape + (3,))
    f, t = spec.FEMUR_LENGTH, spec.TIBIA_LENGTH
    sin_guard = math.sin(spec.IKT_MIN_PLANE_ANGLE)

    finite = xp.all(xp.isfinite(c), axis=-1) & xp.all(xp.isfinite(o), axis=-1)
    # Stand-in target: straight out and down, o = -z, valid for every leg.
    if xp.__name__ == "numpy" and not isinstance(leg, int):  # constants of the legs, kept
        _, _, c0, stand_in = _numpy_leg_constants(xp, xp.asarray(leg), dtype, shape)
        cs = xp.where(finite[..., None], c, stand_in)
    else:  # XLA folds them
        c0 = _materialise_vec(xp, j0_origin(xp, leg, dtype), shape, dtype)
        cs = xp.where(finite[..., None], c, c0 + _reachable_offset(xp, leg, dtype, shape))
    os_ = xp.where(finite[..., None], o, xp.asarray([0.0, 0.0, -1.0], dtype))

    # Work in J0 coordinates from here on.
    v = _r0_to_j0_vector(xp, tuple(cs[..., i] - c0[..., i] for i in range(3)), leg, dtype)
    w = _r0_to_j0_vector(xp, (os_[..., 0], os_[..., 1], os_[..., 2]), leg, dtype)
    v = tuple(_materialise(xp, a, cs[..., 0]) for a in v)
    w = tuple(_materialise(xp, a, cs[..., 0]) for a in w)
    # Scale both vectors to a max-norm of 1 before squaring: the tests stay scale-free, cannot
    # overflow, and do not depend on whether the backend flushes subnormals to zero (XLA does).
    v_max = xp.maximum(xp.maximum(xp.abs(v[0]), xp.abs(v[1])), xp.abs(v[2]))
    w_max = xp.maximum(xp.maximum(xp.abs(w[0]), xp.abs(w[1])), xp.abs(w[2]))
    v_zero = ~(v_max > _MIN_TARGET_OFFSET)
    w_zero = ~(w_max > _MIN_ORIENTATION)
    v_inv = 1.0 / xp.where(v_zero, 1.0, v_max)
    w_inv = 1.0 / xp.where(w_zero, 1.0, w_max)
    vs = (v[0] * v_inv, v[1] * v_inv, v[2] * v_inv)
    ws = (w[0] * w_inv, w[1] * w_inv, w[2] * w_inv)
    n = (
        vs[1] * ws[2] - vs[2] * ws[1],
        vs[2] * ws[0] - vs[0] * ws[2],
        vs[0] * ws[1] - vs[1] * ws[0],
    )
    n2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2]  # eq. 6, before normalising
    vv = vs[0] * vs[0] + vs[1] * vs[1] + vs[2] * vs[2]
    ww = ws[0] * ws[0] + ws[1] * ws[1] + ws[2] * ws[2]
    # |v x o| = |v||o| sin(angle): singular when the angle falls below the guard.
    singular = v_zero | w_zero | ~(n2 > (sin_guard * sin_guard) * vv * ww)
    behind = ~(vs[2] > _BEHIND_EPS) if not reach_under else None

    ok_n = ~singular
    n2s = xp.where(ok_n, n2, 1.0)
    inv_n = 1.0 / xp.sqrt(n2s)
    nx = xp.where(ok_n, n[0] * inv_n, 1.0)
    ny = xp.where(ok_n, n[1] * inv_n, 0.0)
    nz = xp.where(ok_n, n[2] * inv_n, 0.0)
    sign = xp.where(nx < 0, -1.0, 1.0)  # eq. 7, applied in J0 coordinates (hantr-facts.md)
    nx, ny, nz = nx * sign, ny * sign, nz * sign
    h2 = nx * nx + ny * ny
    ok_h = h2 > 1e-30
    h = xp.sqrt(xp.where(ok_h, h2, 1.0))
    cq0 = xp.where(ok_h, nx / h, 1.0)
    sq0 = xp.where(ok_h, ny / h, 0.0)
    h = xp.where(ok_h, h, 0.0)
    q0 = xp.arctan2(ny, nx)  # eq. 11
    q1 = xp.arctan2(nz, h)  # eq. 11: arcsin(n_z), written as atan2 for finite gradients at +-1
    cq1, sq1 = h, nz

    # c' in the J2 frame of [q0, q1, 0, 0] (eq. 12).
    p: tuple[Any, ...] = v
    c_0, s_0 = _joint_cs_from(spec.DH[0], cq0, sq0)
    p = _dh_inverse(spec.DH[0], c_0, s_0, p)
    c_1, s_1 = _joint_cs_from(spec.DH[1], cq1, sq1)
    p = _dh_inverse(spec.DH[1], c_1, s_1, p)
    bx, by = _materialise(xp, p[0], nx), _materialise(xp, p[1], nx)

    # Planar circle intersection (eq. 13 to 17), centres 0 and c', radii f and t.
    d2 = bx * bx + by * by
    too_far = ~(d2 < (f + t) ** 2)
    too_close = ~(d2 > (f - t) ** 2)
    ok_d = ~too_far & ~too_close
    mid = 0.5 * (f + t + abs(f - t))
    bxs = xp.where(ok_d, bx, mid)
    bys = xp.where(ok_d, by, 0.0)
    d = xp.sqrt(xp.where(ok_d, d2, mid * mid))
    m = (f * f - t * t) / (2.0 * d) + 0.5 * d  # eq. 13
    ux, uy = bxs / d, bys / d
    hv = xp.sqrt(xp.maximum(f * f - m * m, 0.0))  # eq. 15
    xx = m * ux - hv * uy  # eq. 17: S + R2(90 deg) v (c'/d)
    xy = m * uy + hv * ux
    # eq. 18 and 19, with the theta offsets applied as rotations before atan2 so that both angles
    # come out in [-pi, pi] without a wrap: q2 is the angle of X turned by -theta2, q3 the angle
    # from X to (c' - X) turned by -theta3.
    c2, s2 = math.cos(spec.DH[2].theta), math.sin(spec.DH[2].theta)
    c3, s3 = math.cos(spec.DH[3].theta), math.sin(spec.DH[3].theta)
    q2 = xp.arctan2(c2 * xy - s2 * xx, c2 * xx + s2 * xy)
    tx, ty = bxs - xx, bys - xy
    tx, ty = c3 * tx + s3 * ty, c3 * ty - s3 * tx
    q3 = xp.arctan2(xx * ty - xy * tx, xx * tx + xy * ty)
    q = xp.stack([q0, q1, q2, q3], axis=-1)
    within = leg_reachable(xp, q)

    status = xp.full(shape, int(IKStatus.OK), dtype=xp.int32)
    for bad, code in (
        (~within, IKStatus.JOINT_LIMITS),
        (too_close, IKStatus.TOO_CLOSE),
        (too_far, IKStatus.TOO_FAR),
        (behind, IKStatus.BEHIND_J0),
        (singular, IKStatus.SINGULAR),
        (~finite, IKStatus.NONFINITE),
    ):  # later entries take precedence
        if bad is not None:
            status = xp.where(bad, int(code), status)
    solved = (status == int(IKStatus.OK)) | (status == int(IKStatus.JOINT_LIMITS))
    q = xp.where(solved[..., None], q, 0.0)
    return q, status


def _materialise_vec(xp: Any, p: tuple[Any, Any, Any], shape: tuple, dtype: Any) -> Any:
    return xp.stack([_broadcast(xp, xp.asarray(a, dtype=dtype), shape) for a in p], axis=-1)


_NUMPY_LEG_CONSTANTS: dict[tuple, tuple[Any, ...]] = {}
_NUMPY_LEG_CONSTANTS_MAX = 64  # distinct (legs, dtype, shape) kept; a robot uses a handful
_NUMPY_LEG_CONSTANTS_SIZE = 4096  # largest leg array and shape kept: batches are not cached


def _numpy_leg_constants(np_: Any, leg: Any, dtype: Any, shape: tuple = ()) -> tuple[Any, ...]:
    """Per-leg constants for numpy, computed once and kept read-only.

    Cos and sin of each leg's azimuth (``leg``'s shape) and, for a ``shape``, J0's origin and
    the IKT's stand-in target (``shape + (3,)``; None for ``shape`` ()). The robot's controllers
    call the kinematics with the same six legs every cycle, and building these tables anew cost
    a fifth of an IKT.
    """
    dt = np_.dtype(dtype)
    small = leg.size <= _NUMPY_LEG_CONSTANTS_SIZE and math.prod(shape) <= _NUMPY_LEG_CONSTANTS_SIZE
    key = (leg.shape, leg.tobytes(), leg.dtype.str, dt.str, tuple(shape)) if small else None
    hit = _NUMPY_LEG_CONSTANTS.get(key) if small else None
    if hit is not None:
        return hit
    cl = np_.asarray(_LEG_COS, dtype=dt)[leg]
    sl = np_.asarray(_LEG_SIN, dtype=dt)[leg]
    c0 = stand_in = None
    if shape:
        c0 = _materialise_vec(np_, j0_origin(np_, leg, dt), tuple(shape), dt)
        stand_in = c0 + _reachable_offset(np_, leg, dt, tuple(shape))
    out = tuple(None if a is None else _read_only(a) for a in (cl, sl, c0, stand_in))
    if small:
        if len(_NUMPY_LEG_CONSTANTS) >= _NUMPY_LEG_CONSTANTS_MAX:
            _NUMPY_LEG_CONSTANTS.clear()
        _NUMPY_LEG_CONSTANTS[key] = out
    return out


def _read_only(a: Any) -> Any:
    a.setflags(write=False)
    return a


def _reachable_offset(xp: Any, leg: Any, dtype: Any, shape: tuple) -> Any:
    """A reachable offset from J0 in R0: 0.2 m radially outward and 0.15 m down."""
    cl, sl = _leg_cs(xp, leg, dtype)
    return _materialise_vec(xp, (_prod(cl, 0.2), _prod(sl, 0.2), -0.15), shape, dtype)
