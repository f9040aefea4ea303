"""JAX and numpy kinematics against each other, the thesis's check value and a literal D-H product.

Tolerances are named: float64 agreement between implementations is 1e-9 m (the issue's bound);
round trips in float64 are held to 1e-9 m / 1e-9 rad; float32 results to 1e-5 m against float64.
"""

from __future__ import annotations

import math

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hantr_rl import kinematics as kj
from hantr_rl import kinematics_np as kn
from hantr_rl import spec
from hantr_rl.kinematics import IKStatus

TOL_F64_M = 1e-9  # metres: JAX vs numpy, float64
TOL_F64_RAD = 1e-9  # radians: IKT(DKT(q)) round trip, float64
TOL_F32_M = 1e-5  # metres: float32 vs float64
TOL_CHECK_MM = 5e-4  # the thesis's check value has three decimals [mm]
TOL_FD = 1e-7  # Jacobian vs central differences, h = 1e-6 (error ~h^2 plus rounding)

# Poses in "ordinary ranges": a concave leg (knee up, Tibia bend theta3 + q3 < 0) that points
# outward; the IKT's upper circle intersection (eq. 17) is exactly this family.
ORDINARY_LO = np.radians([-60.0, -60.0, -60.0, -40.0])
ORDINARY_HI = np.radians([60.0, 60.0, 100.0, 50.0])

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(autouse=True, scope="module")
def x64():
    """Run this module with JAX's float64 enabled (float32 is still tested explicitly)."""
    with jax.enable_x64(True):
        yield


def dh_matrix(row: spec.DHRow, qj: float) -> np.ndarray:
    """Eq. 3 written out literally: an independent reference for the kinematics."""
    t, a, r, d = row.theta + qj, row.alpha, row.x, row.d
    return np.array(
        [
            [math.cos(t), -math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), r * math.cos(t)],
            [math.sin(t), math.cos(t) * math.cos(a), -math.cos(t) * math.sin(a), r * math.sin(t)],
            [0.0, math.sin(a), math.cos(a), d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def reference_frames(q: np.ndarray, leg: int) -> list[np.ndarray]:
    """Eq. 2 and 4: the static transform times the first k D-H matrices, for k = 0..4."""
    frames = [spec.static_transform(leg)]
    for j in range(4):
        frames.append(frames[-1] @ dh_matrix(spec.DH[j], float(q[j])))
    return frames


def random_q(rng: np.random.Generator, n: int, lo=spec.JOINT_LOWER, hi=spec.JOINT_UPPER):
    return rng.uniform(lo, hi, (n, 4))


legs_st = st.integers(0, spec.NUM_LEGS - 1)


TINY_INPUT = 1e-150
"""Inputs below this magnitude are drawn as exact zeros: their products can be subnormal."""


def finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Floats in [lo, hi], without subnormals, nor values whose products can be subnormal.

    XLA's CPU backend flushes subnormals to zero and numpy does not, so at a singular point (a
    target at J0, say) a 1e-311 component picks the other branch of an atan2 in one twin only.
    The same holds for a normal 2.2e-308 beside a 1: their product in eq. 7's cross product is
    subnormal (found by this test: orientation (-2.2e-308, 0.59, -2.2e-308), target at R0's
    origin, q0 = +-90 deg in the twins). No sensor or command reaches 1e-150 of a metre or
    radian; the twins agree on everything else.
    """
    floats = st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False)
    return floats.map(lambda x: 0.0 if abs(x) < TINY_INPUT else x)


q_st = hnp.arrays(np.float64, (4,), elements=finite(-math.pi, math.pi))

# The JAX twins, compiled once for the property tests' hundreds of examples of one shape (op by
# op, each example took tens of milliseconds of dispatch).
JIT_DKT = jax.jit(kj.leg_dkt)
JIT_FRAMES = jax.jit(kj.leg_frames)
JIT_IKT = jax.jit(kj.leg_ikt)


# --------------------------------------------------------------------------------------------
# Direct kinematics
# --------------------------------------------------------------------------------------------
def test_check_value_at_zero_pose():
    """hantr-facts.md: leg 0's foottip at q = 0 is (198.421, 0, -188.682) mm; leg l rotated."""
    check = np.array([198.421, 0.0, -188.682])
    for leg in range(spec.NUM_LEGS):
        a = leg * math.pi / 3
        rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        expected = rz @ check
        np.testing.assert_allclose(1e3 * kn.leg_dkt(np.zeros(4), leg), expected, atol=TOL_CHECK_MM)
        np.testing.assert_allclose(
            1e3 * np.asarray(kj.leg_dkt(jnp.zeros(4), leg)), expected, atol=TOL_CHECK_MM
        )


@settings(max_examples=200, deadline=None)
@given(q=q_st, leg=legs_st)
def test_frames_match_literal_dh_product(q, leg):
    ref = np.stack(reference_frames(q, leg))
    np.testing.assert_allclose(kn.leg_frames(q, leg), ref, atol=TOL_F64_M)
    np.testing.assert_allclose(kn.leg_dkt(q, leg), ref[4, :3, 3], atol=TOL_F64_M)


@settings(max_examples=200, deadline=None)
@given(
    q=hnp.arrays(np.float64, (16, 4), elements=finite(-4.0, 4.0)),
    legs=hnp.arrays(np.int64, (16,), elements=legs_st),
)
def test_dkt_jax_matches_numpy_float64(q, legs):
    np.testing.assert_allclose(
        np.asarray(JIT_DKT(q, legs)), kn.leg_dkt(q, legs), atol=TOL_F64_M, rtol=0
    )
    np.testing.assert_allclose(
        np.asarray(JIT_FRAMES(q, legs)), kn.leg_frames(q, legs), atol=TOL_F64_M, rtol=0
    )


def test_body_dkt_is_six_leg_dkts():
    rng = np.random.default_rng(1)
    q = random_q(rng, 5 * 6).reshape(5, 6, 4)
    per_leg = np.stack([kn.leg_dkt(q[:, leg], leg) for leg in range(6)], axis=1)
    np.testing.assert_allclose(kn.body_dkt(q), per_leg, atol=TOL_F64_M)
    np.testing.assert_allclose(kn.body_dkt(q.reshape(5, 24)), per_leg, atol=TOL_F64_M)
    np.testing.assert_allclose(np.asarray(kj.body_dkt(q)), per_leg, atol=TOL_F64_M)


def test_leg_frame_and_j0_origin():
    q = np.array([0.1, 0.2, 0.3, 0.4])
    for k in range(5):
        np.testing.assert_allclose(kn.leg_frame(q, 2, k), reference_frames(q, 2)[k], atol=TOL_F64_M)
    np.testing.assert_allclose(
        np.asarray(kj.leg_frame(q, 2, 3)), reference_frames(q, 2)[3], atol=TOL_F64_M
    )
    for leg in range(6):
        np.testing.assert_allclose(kn.j0_origin(leg), spec.static_transform(leg)[:3, 3], atol=1e-15)
        np.testing.assert_allclose(
            np.asarray(kj.j0_origin(leg)), spec.static_transform(leg)[:3, 3], atol=1e-15
        )
    with pytest.raises(ValueError, match="k must be in 0..4"):
        kn.leg_frame(q, 0, 5)


def test_jit_vmap_and_dtypes():
    rng = np.random.default_rng(2)
    q = random_q(rng, 600)
    legs = np.arange(600) % 6
    ref = kn.leg_dkt(q, legs)
    out64 = jax.jit(jax.vmap(kj.leg_dkt))(jnp.asarray(q), jnp.asarray(legs))
    out32 = jax.jit(jax.vmap(kj.leg_dkt))(jnp.asarray(q, jnp.float32), jnp.asarray(legs, jnp.int32))
    assert out64.dtype == jnp.float64 and out32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out64), ref, atol=TOL_F64_M)
    np.testing.assert_allclose(np.asarray(out32), ref, atol=TOL_F32_M)
    # vmap over the six legs of one pose, leg traced.
    per_leg = jax.vmap(kj.leg_dkt, in_axes=(None, 0))(jnp.asarray(q[0]), jnp.arange(6))
    np.testing.assert_allclose(
        np.asarray(per_leg), kn.body_dkt(np.tile(q[0], (6, 1))), atol=TOL_F64_M
    )
    # IKT under jit + vmap, float32 and float64.
    o = np.tile([0.0, 0.0, -1.0], (600, 1))
    qi64, st64 = jax.jit(jax.vmap(kj.leg_ikt))(jnp.asarray(ref), jnp.asarray(o), jnp.asarray(legs))
    qi32, st32 = jax.jit(jax.vmap(kj.leg_ikt))(
        jnp.asarray(ref, jnp.float32), jnp.asarray(o, jnp.float32), jnp.asarray(legs, jnp.int32)
    )
    qn, stn = kn.leg_ikt(ref, o, legs)
    assert qi32.dtype == jnp.float32 and st32.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(st64), stn)
    np.testing.assert_allclose(np.asarray(qi64), qn, atol=TOL_F64_RAD)
    ok = (stn == 0) & (np.asarray(st32) == 0)
    assert ok.mean() > 0.3
    c32 = kn.leg_dkt(np.asarray(qi32, np.float64)[ok], legs[ok])
    np.testing.assert_allclose(c32, ref[ok], atol=TOL_F32_M)


def test_invalid_leg_is_a_clear_error():
    for bad in (6, -1, np.array([0, 7])):
        with pytest.raises(ValueError, match="leg must be in 0..5"):
            kn.leg_dkt(np.zeros(4), bad)
        with pytest.raises(ValueError, match="leg must be in 0..5"):
            kj.leg_dkt(jnp.zeros(4), bad)
    with pytest.raises(ValueError, match="integer"):
        kn.leg_dkt(np.zeros(4), 1.5)


# --------------------------------------------------------------------------------------------
# Jacobian
# --------------------------------------------------------------------------------------------
def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    q = random_q(rng, 60)
    legs = np.arange(60) % 6
    h = 1e-6
    fd = np.stack(
        [
            (kn.leg_dkt(q + h * np.eye(4)[j], legs) - kn.leg_dkt(q - h * np.eye(4)[j], legs))
            / (2 * h)
            for j in range(4)
        ],
        axis=-1,
    )
    np.testing.assert_allclose(kn.leg_jacobian(q, legs), fd, atol=TOL_FD)
    np.testing.assert_allclose(np.asarray(kj.leg_jacobian(q, legs)), fd, atol=TOL_FD)
    # The numpy twin's analytic z_j x (p - o_j) and JAX's autodiff agree to rounding.
    np.testing.assert_allclose(
        np.asarray(kj.leg_jacobian(q, legs)), kn.leg_jacobian(q, legs), atol=TOL_F64_M
    )
    assert kj.leg_jacobian(q, legs).shape == (60, 3, 4)


# --------------------------------------------------------------------------------------------
# Inverse kinematics
# --------------------------------------------------------------------------------------------
def tibia_direction(q: np.ndarray, legs: np.ndarray) -> np.ndarray:
    f = kn.leg_frames(q, legs)
    return f[..., 4, :3, 3] - f[..., 3, :3, 3]


# The branch the thesis's IKT solves, and its singular set, stated in joint space. A margin
# keeps float rounding at an edge from deciding the test.
BRANCH_MARGIN = math.radians(1.0)  # [rad] distance kept from every edge below
STRAIGHT_KNEE = -spec.DH[3].theta  # q3 at which the knee is straight (60.5 deg) [rad]
TOL_F32_RAD = 1e-3  # radians: float32 IKT(DKT(q)) round trip (measured worst 1.2e-4)
MIN_RECOVERED = 0.999  # the issue's bound on the share of in-branch poses recovered


def box_poses(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses uniform over the whole joint-limit box (Table 4), and random legs."""
    rng = np.random.default_rng(seed)
    return rng.uniform(spec.JOINT_LOWER, spec.JOINT_UPPER, (n, 4)), rng.integers(0, 6, n)


def in_branch(q: np.ndarray) -> np.ndarray:
    """Poses on the IKT's branch, away from its edges.

    Coxa within +-90 deg (eq. 7 makes the plane normal directionless: n_x >= 0 in J0), the knee
    bent upwards (eq. 17's upper point: q3 below the straight knee), and Trochanter away from
    +-90 deg, where the plane normal is vertical and Coxa is undefined (eq. 11).
    """
    m = BRANCH_MARGIN
    return (
        (np.abs(q[:, 0]) < 0.5 * math.pi - m)
        & (q[:, 3] < STRAIGHT_KNEE - m)
        & (np.abs(q[:, 1]) < 0.5 * math.pi - m)
    )


def plane_angle(c: np.ndarray, o: np.ndarray, legs: np.ndarray) -> np.ndarray:
    """Angle between ``o`` and the line J0-foottip, folded into [0, 90 deg] [rad]."""
    v = c - kn.j0_origin(legs)
    cos = np.einsum("ni,ni->n", v, o) / (np.linalg.norm(v, axis=-1) * np.linalg.norm(o, axis=-1))
    a = np.arccos(np.clip(cos, -1.0, 1.0))
    return np.minimum(a, math.pi - a)


def radially_inside_j0(c: np.ndarray, legs: np.ndarray) -> np.ndarray:
    """Foottips under the torso: radially inside J0, where the old IKT refused (BEHIND_J0)."""
    f0 = kn.leg_frames(np.zeros((len(legs), 4)), legs)[:, 0]
    return np.einsum("ni,ni->n", c - f0[:, :3, 3], f0[:, :3, 2]) < 0.0


def in_plane_orientation(q: np.ndarray, legs: np.ndarray) -> np.ndarray:
    """A direction in the pose's Femur-Tibia plane perpendicular to J0-foottip.

    Far from eq. 6's singular line by construction, so it tests the branch alone.
    """
    f = kn.leg_frames(q, legs)
    v = f[:, 4, :3, 3] - f[:, 0, :3, 3]
    return np.cross(f[:, 2, :3, 2], v)  # the Femur axis is the plane's normal


@pytest.mark.parametrize("impl", ["numpy", "jax_float64", "jax_float32"])
@pytest.mark.parametrize("orientation", ["tibia", "in_plane"])
def test_ikt_recovers_every_pose_of_its_branch_over_the_joint_box(impl, orientation):
    """DKT then IKT gives q back over the whole joint-limit box, under the torso included.

    The stated singular set: ``o`` within ``spec.IKT_MIN_PLANE_ANGLE`` of the line J0-foottip
    (eq. 6's guard), plus the branch edges of :func:`in_branch`, each with BRANCH_MARGIN.
    With ``o`` = the Tibia direction (the thesis's ideal foottip orientation) the guard covers
    about a fifth of the box, because the J0-foottip line often runs close to the Tibia; the
    in-plane orientation tests the rest of the branch.
    """
    n = 100_000 if impl == "numpy" else 20_000
    q, legs = box_poses(n, seed=11)
    c = kn.leg_dkt(q, legs)
    o = tibia_direction(q, legs) if orientation == "tibia" else in_plane_orientation(q, legs)
    regular = plane_angle(c, o, legs) > spec.IKT_MIN_PLANE_ANGLE + BRANCH_MARGIN
    domain = in_branch(q) & regular
    under = radially_inside_j0(c, legs)
    assert (domain & under).sum() > 0.25 * domain.sum(), "the test must cover under the torso"
    if impl == "numpy":
        q_back, status = kn.leg_ikt(c, o, legs)
        tol = TOL_F64_RAD
    else:
        dtype = jnp.float32 if impl == "jax_float32" else jnp.float64
        ikt = jax.jit(kj.leg_ikt)
        q_back, status = (np.asarray(a) for a in ikt(c.astype(dtype), o.astype(dtype), legs))
        tol = TOL_F32_RAD if impl == "jax_float32" else TOL_F64_RAD
    recovered = (status == IKStatus.OK) & (np.max(np.abs(q_back - q), axis=-1) < tol)
    assert recovered[domain].mean() >= MIN_RECOVERED, np.bincount(status[domain], minlength=7)
    assert recovered[domain & under].mean() >= MIN_RECOVERED
    # Off the branch (Coxa beyond 90 deg, knee bent down) but regular: the IKT still returns
    # the same foottip in the same plane (the other branch's pose) or says it leaves the limits.
    other = ~in_branch(q) & regular & (np.abs(q[:, 1]) < 0.5 * math.pi - BRANCH_MARGIN)
    assert np.all(np.isin(status[other], [IKStatus.OK, IKStatus.JOINT_LIMITS, IKStatus.TOO_FAR]))
    solved = other & (status == IKStatus.OK)
    c_back = kn.leg_dkt(q_back[solved].astype(np.float64), legs[solved])
    np.testing.assert_allclose(c_back, c[solved], atol=TOL_F64_M if tol == TOL_F64_RAD else 1e-4)


def test_ikt_refuses_under_the_torso_only_when_asked():
    """``reach_under=False`` restores thesis 3.2.2's restriction.

    Every in-branch pose with its foottip radially inside J0 is refused with BEHIND_J0, in both
    twins; the others still solve.
    """
    q, legs = box_poses(20_000, seed=12)
    c, o = kn.leg_dkt(q, legs), in_plane_orientation(q, legs)
    under = radially_inside_j0(c, legs)
    clear = in_branch(q)
    for impl in (kn.leg_ikt, kj.leg_ikt):
        q_back, status = (np.asarray(a) for a in impl(c, o, legs, reach_under=False))
        assert np.all(status[clear & under] == IKStatus.BEHIND_J0)
        assert np.all(q_back[clear & under] == 0.0)
        _, free = (np.asarray(a) for a in impl(c, o, legs))
        outside = clear & ~under
        np.testing.assert_array_equal(status[outside], free[outside])


def test_issue_example_under_the_torso_edge_is_solved():
    """The issue's pose under the torso's edge is solved.

    Leg 0 at (-13.5, 43.2, -19.6, -13.2) deg, foottip 24 mm inside J0's radius; it used to come
    back BEHIND_J0.
    """
    q = np.radians([-13.5, 43.2, -19.6, -13.2])
    c = kn.leg_dkt(q, 0)
    np.testing.assert_allclose(1e3 * c, [78.3, -28.8, -176.6], atol=0.1)
    for impl in (kn.leg_ikt, kj.leg_ikt):
        q_back, status = (np.asarray(a) for a in impl(c, tibia_direction(q, 0), 0))
        assert int(status) == IKStatus.OK
        np.testing.assert_allclose(q_back, q, atol=TOL_F64_RAD)


@settings(max_examples=100, deadline=None)
@given(
    c=hnp.arrays(np.float64, (32, 3), elements=finite(-0.5, 0.5)),
    o=hnp.arrays(np.float64, (32, 3), elements=finite(-1.0, 1.0)),
    legs=hnp.arrays(np.int64, (32,), elements=legs_st),
)
def test_ikt_jax_matches_numpy_and_dkt_of_ikt_is_target(c, o, legs):
    qn, sn = kn.leg_ikt(c, o, legs)
    qj, sj = (np.asarray(a) for a in JIT_IKT(c, o, legs))
    np.testing.assert_array_equal(sj, sn)
    np.testing.assert_allclose(qj, qn, atol=TOL_F64_RAD)
    solved = (sn == IKStatus.OK) | (sn == IKStatus.JOINT_LIMITS)
    np.testing.assert_allclose(kn.leg_dkt(qn[solved], legs[solved]), c[solved], atol=TOL_F64_M)
    assert np.all(qn[~solved] == 0.0)
    assert np.all(kn.leg_reachable(qn[sn == IKStatus.OK]))
    assert not np.any(kn.leg_reachable(qn[sn == IKStatus.JOINT_LIMITS]))


def test_dkt_of_ikt_is_target_for_reachable_targets():
    """Targets drawn from the DKT of random in-limit poses: all solve, exactly, in both."""
    rng = np.random.default_rng(5)
    n = 20_000
    q = random_q(rng, n)
    legs = rng.integers(0, 6, n)
    c = kn.leg_dkt(q, legs)
    o = rng.normal(size=(n, 3))
    for impl in (kn.leg_ikt, kj.leg_ikt):
        q_back, status = (np.asarray(a) for a in impl(c, o, legs))
        ok = status == IKStatus.OK
        assert ok.mean() > 0.2
        np.testing.assert_allclose(kn.leg_dkt(q_back[ok], legs[ok]), c[ok], atol=TOL_F64_M)


def test_vertical_orientation_gives_3dof_solution():
    rng = np.random.default_rng(6)
    n = 5000
    q = rng.uniform(ORDINARY_LO, ORDINARY_HI, (n, 4))
    q[:, 0] = 0.0
    legs = rng.integers(0, 6, n)
    c = kn.leg_dkt(q, legs)
    down = np.array([0.0, 0.0, -1.0])
    for impl in (kn.leg_ikt, kj.leg_ikt):
        q_back, status = (np.asarray(a) for a in impl(c, down, legs))
        ok = status == IKStatus.OK
        assert ok.mean() > 0.7
        assert np.max(np.abs(q_back[ok, 0])) < 1e-12
        assert np.all(kn.leg_reachable(q_back[ok], dof3=True))
        np.testing.assert_allclose(kn.leg_dkt(q_back[ok], legs[ok]), c[ok], atol=TOL_F64_M)


def failure_cases() -> list[tuple[str, np.ndarray, np.ndarray, int, IKStatus]]:
    """Targets built from the geometry so that each fails for a known reason."""
    cases = []
    for leg in range(6):
        f0 = spec.static_transform(leg)
        j0, radial = f0[:3, 3], f0[:3, 2]
        down = np.array([0.0, 0.0, -1.0])
        far = j0 + 1.0 * radial
        cases += [
            ("nan target", np.array([np.nan, 0.0, 0.0]), down, leg, IKStatus.NONFINITE),
            (
                "inf orientation",
                j0 + 0.2 * radial,
                np.array([0.0, np.inf, 0.0]),
                leg,
                IKStatus.NONFINITE,
            ),
            (
                "zero orientation",
                j0 + 0.2 * radial + [0, 0, -0.1],
                np.zeros(3),
                leg,
                IKStatus.SINGULAR,
            ),
            ("o along c - J0", j0 + 0.25 * radial, radial, leg, IKStatus.SINGULAR),
            ("target at J0", j0, down, leg, IKStatus.SINGULAR),
            ("out of reach", far + [0, 0, -0.1], down, leg, IKStatus.TOO_FAR),
            ("huge target", 1e30 * radial - [0, 0, 1e29], down, leg, IKStatus.TOO_FAR),
        ]
        # Too close to the Femur joint: a point 50 mm from J2 at q = 0 (|f - t| = 123.9 mm).
        j2, x2 = kn.leg_frame(np.zeros(4), leg, 2)[:3, 3], kn.leg_frame(np.zeros(4), leg, 2)[:3, 0]
        cases.append(("inside the inner circle", j2 + 0.05 * x2, down, leg, IKStatus.TOO_CLOSE))
        # In reach, but the solution folds the Tibia past its limit.
        q_bad = np.array([0.0, 0.0, 0.5, -1.0])  # Tibia at -57 deg, past its -45 deg limit
        cases.append(
            (
                "outside joint limits",
                kn.leg_dkt(q_bad, leg),
                tibia_direction(q_bad, leg),
                leg,
                IKStatus.JOINT_LIMITS,
            )
        )
    return cases


@pytest.mark.parametrize("impl", [kn.leg_ikt, kj.leg_ikt], ids=["numpy", "jax"])
def test_failures_are_flagged_with_the_same_status(impl):
    for name, c, o, leg, expected in failure_cases():
        q, status = (np.asarray(a) for a in impl(c, o, leg))
        assert int(status) == expected, f"{name}, leg {leg}: got {IKStatus(int(status)).name}"
        assert np.all(np.isfinite(q)), name
        if expected != IKStatus.JOINT_LIMITS:
            assert np.all(q == 0.0), name


def adversarial_inputs(n: int, seed: int = 7) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Targets and orientations mixing extremes, specials and near-singular geometry."""
    rng = np.random.default_rng(seed)
    specials = np.array(
        [0.0, -0.0, 1e-300, -1e-300, 1e-30, 1e30, -1e30, 1e300, np.inf, -np.inf, np.nan]
    )
    legs = rng.integers(0, 6, n)
    j0 = kn.j0_origin(legs)
    kind = rng.integers(0, 6, n)
    c = rng.normal(scale=0.3, size=(n, 3))
    o = rng.normal(size=(n, 3))
    pick = rng.integers(0, specials.size, (n, 3))
    mask = rng.random((n, 3)) < 0.3
    c = np.where((kind == 0)[:, None] & mask, specials[pick], c)
    o = np.where((kind == 1)[:, None] & mask, specials[pick], o)
    o = np.where(
        (kind == 2)[:, None], (c - j0) * rng.choice([1.0, -1.0, 1e-20, 1e20], (n, 1)), o
    )  # parallel
    o = np.where(
        (kind == 3)[:, None], (c - j0) + rng.normal(scale=1e-12, size=(n, 3)), o
    )  # near parallel
    c = np.where((kind == 4)[:, None], j0 + rng.normal(scale=1e-12, size=(n, 3)), c)  # at J0
    c = np.where((kind == 5)[:, None], j0 * (1.0 + 1e-9), c)  # on the J0 plane
    return c, o, legs


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_no_nan_over_adversarial_inputs():
    n = 100_000
    c, o, legs = adversarial_inputs(n)
    with np.errstate(all="ignore"):
        qn, sn = kn.leg_ikt(c, o, legs)
    assert np.all(np.isfinite(qn))
    assert set(np.unique(sn)) <= {int(s) for s in IKStatus}
    ikt = jax.jit(kj.leg_ikt)
    for dtype in (jnp.float64, jnp.float32):
        q, s = ikt(jnp.asarray(c, dtype), jnp.asarray(o, dtype), jnp.asarray(legs))
        assert bool(jnp.all(jnp.isfinite(q))), dtype
        assert set(np.unique(np.asarray(s))) <= {int(s) for s in IKStatus}
    # Gradients w.r.t. the target are finite everywhere, too (a subset: jacfwd is 3 passes).
    jac = jax.jit(jax.vmap(jax.jacfwd(lambda cc, oo, ll: kj.leg_ikt(cc, oo, ll)[0])))
    g = jac(jnp.asarray(c[:5000]), jnp.asarray(o[:5000]), jnp.asarray(legs[:5000]))
    assert bool(jnp.all(jnp.isfinite(g)))
    # And of the DKT at extreme joint angles.
    qx = np.nan_to_num(np.concatenate([c, c[:, :1]], axis=1), nan=0.0, posinf=1e6, neginf=-1e6)
    gd = jax.vmap(kj.leg_jacobian)(jnp.asarray(np.clip(qx, -1e6, 1e6)), jnp.asarray(legs))
    assert bool(jnp.all(jnp.isfinite(gd)))


def test_ikt_gradient_is_inverse_of_dkt_jacobian():
    """At valid configurations d q / d c from autodiff through the IKT satisfies J(q) dq/dc = I."""
    rng = np.random.default_rng(8)
    n = 200
    q = rng.uniform(ORDINARY_LO, ORDINARY_HI, (n, 4))
    legs = rng.integers(0, 6, n)
    c = kn.leg_dkt(q, legs)
    o = np.tile([0.0, 0.0, -1.0], (n, 1))
    _, status = kn.leg_ikt(c, o, legs)
    ok = status == IKStatus.OK
    dq_dc = np.asarray(
        jax.vmap(jax.jacfwd(lambda cc, oo, ll: kj.leg_ikt(cc, oo, ll)[0]))(c, o, legs)
    )
    q_back = kn.leg_ikt(c, o, legs)[0]
    jac = kn.leg_jacobian(q_back, legs)
    prod = np.einsum("nij,njk->nik", jac, dq_dc)
    np.testing.assert_allclose(prod[ok], np.broadcast_to(np.eye(3), prod[ok].shape), atol=1e-7)
    # And against central differences of the numpy twin.
    h = 1e-7
    fd = np.stack(
        [
            (
                kn.leg_ikt(c + h * np.eye(3)[i], o, legs)[0]
                - kn.leg_ikt(c - h * np.eye(3)[i], o, legs)[0]
            )
            / (2 * h)
            for i in range(3)
        ],
        axis=-1,
    )
    np.testing.assert_allclose(dq_dc[ok], fd[ok], atol=1e-5, rtol=1e-6)


def test_body_ikt():
    rng = np.random.default_rng(9)
    q = rng.uniform(ORDINARY_LO, ORDINARY_HI, (7, 6, 4))
    q[..., 0] = 0.0
    c = kn.body_dkt(q)
    for impl in (kn.body_ikt, kj.body_ikt):
        q_back, status = (np.asarray(a) for a in impl(c, np.array([0.0, 0.0, -1.0])))
        assert q_back.shape == (7, 6, 4) and status.shape == (7, 6)
        ok = status == 0
        np.testing.assert_allclose(kn.body_dkt(q_back)[ok], c[ok], atol=TOL_F64_M)


# --------------------------------------------------------------------------------------------
# Limits
# --------------------------------------------------------------------------------------------
def test_reachable_limits():
    lo, hi = spec.JOINT_LOWER, spec.JOINT_UPPER
    for impl in (kn.leg_reachable, kj.leg_reachable):
        assert bool(impl(lo)) and bool(impl(hi)) and bool(impl(np.zeros(4)))
        for j in range(4):
            assert not bool(impl(lo - 1e-3 * np.eye(4)[j]))
            assert not bool(impl(hi + 1e-3 * np.eye(4)[j]))
        assert not bool(impl(np.array([np.nan, 0, 0, 0])))
        coxa_100 = np.radians([100.0, 0, 0, 0])
        assert bool(impl(coxa_100)) and not bool(impl(coxa_100, cable_safe=True))
        assert bool(impl(np.radians([90.0, 0, 0, 0]), cable_safe=True))
        assert not bool(impl(np.array([0.01, 0, 0, 0]), dof3=True))
        assert bool(impl(np.array([0.0, 0.3, 0.2, 0.1]), dof3=True))
    np.testing.assert_allclose(np.degrees(spec.JOINT_LOWER_CABLE_SAFE), [-90, -90, -90, -45])
    np.testing.assert_allclose(np.degrees(spec.JOINT_UPPER_CABLE_SAFE), [90, 90, 135, 90])
