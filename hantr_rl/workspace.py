"""Leg workspace sections by the thesis's frontier search (eq. 20), and the Fig. 13 plot.

Rays start at a pivot ``P`` and run in a plane; along each ray the search marches with a step of
30 mm and halves the step each time it crosses the frontier, down to 0.1 mm (thesis 3.2.3):

- the *outer* frontier starts far away (100 m, certainly unreachable) and marches inwards,
- the *inner* frontier starts at ``P`` and marches outwards.

A point is reachable when the IKT (:func:`hantr_rl.kinematics_np.leg_ikt`) solves it with the
given foottip orientation ``o`` within the joint limits. All rays are searched at once (numpy).

Run ``python -m hantr_rl.workspace --out workspace.png`` (or ``hantr-workspace``) to draw leg 0's
section in the R0 xz plane like the thesis's Fig. 13, and print a short kinematics demo.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np

from hantr_rl import kinematics_np as kn
from hantr_rl import spec
from hantr_rl.atomic import atomic_path


@dataclass(frozen=True)
class Frontier:
    """One frontier of a workspace section.

    Attributes:
        angles: ray angles alpha [rad], (n,), measured in the plane from ``e1`` towards ``e2``.
        distance: distance u from the pivot to the frontier along each ray [m], (n,); NaN where
            the ray never meets a reachable point.
        points: frontier points in R0 [m], (n, 3); NaN rows where ``found`` is False.
        found: whether the ray meets the workspace, (n,).
    """

    angles: np.ndarray
    distance: np.ndarray
    points: np.ndarray
    found: np.ndarray


def reachable(c: np.ndarray, leg: int, o: np.ndarray) -> np.ndarray:
    """Whether the foottip targets ``c`` (..., 3) [m] of ``leg`` solve within the joint limits."""
    _, status = kn.leg_ikt(c, o, leg)
    return status == kn.IKStatus.OK


def frontier(
    leg: int,
    pivot: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    angles: np.ndarray,
    *,
    kind: str = "outer",
    o: np.ndarray = (0.0, 0.0, -1.0),
    step: float = spec.WORKSPACE_STEP,
    min_step: float = spec.WORKSPACE_MIN_STEP,
    far: float = spec.WORKSPACE_FAR,
) -> Frontier:
    """Search the outer or inner frontier of ``leg``'s workspace along rays (thesis eq. 20).

    Ray ``i`` is ``X = pivot + u (cos a_i e1 + sin a_i e2)``, ``u >= 0``.

    Args:
        leg: leg index 0..5.
        pivot: ray origin P in R0 [m], (3,).
        e1: first in-plane direction (alpha = 0), unit, in R0, (3,).
        e2: second in-plane direction (alpha = 90 deg), orthogonal to ``e1``, in R0, (3,).
        angles: ray angles [rad], (n,).
        kind: ``"outer"`` (march in from ``far``) or ``"inner"`` (march out from ``pivot``).
        o: ideal foottip orientation for the IKT, in R0, (3,).
        step: initial step [m]; halved at each crossing.
        min_step: resolution [m]: the search stops once the frontier is bracketed this tightly.
        far: start of the outer search [m]; also the end of the inner search.

    Returns:
        The :class:`Frontier`; ``distance`` is the last reachable u found, within ``min_step``
        of the true frontier.
    """
    if kind not in ("outer", "inner"):
        raise ValueError(f"kind must be 'outer' or 'inner', got {kind!r}")
    if not (0 < min_step <= step < far):
        raise ValueError(f"need 0 < min_step <= step < far, got {min_step}, {step}, {far}")
    kn.leg_dkt(np.zeros(4), leg)  # validates leg
    pivot, e1, e2 = (np.asarray(v, dtype=float) for v in (pivot, e1, e2))
    if abs(np.dot(e1, e2)) > 1e-9 or not np.allclose([e1 @ e1, e2 @ e2], 1.0):
        raise ValueError("e1 and e2 must be orthonormal")
    angles = np.asarray(angles, dtype=float)
    o = np.asarray(o, dtype=float)
    dirs = np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2

    def ok(u: np.ndarray) -> np.ndarray:
        return reachable(pivot + u[:, None] * dirs, leg, o)

    n = angles.size
    sign = -1.0 if kind == "outer" else 1.0
    u = np.full(n, far if kind == "outer" else 0.0)  # the last point known unreachable
    s = np.full(n, step)
    u_ok = np.full(n, np.nan)
    active = ~ok(u)  # a ray already reachable at its start has no frontier to find from there
    while np.any(active):
        cand = u + sign * s
        out_of_range = (cand < 0.0) | (cand > far)
        hit = ok(cand) & ~out_of_range
        # Crossed: remember the reachable point, go back to the last unreachable one, halve.
        u_ok = np.where(active & hit, cand, u_ok)
        s = np.where(active & hit, 0.5 * s, s)
        u = np.where(active & ~hit, cand, u)
        # Stop once the bracket [u_ok, u] (as wide as the last step tried) is within min_step.
        active &= ~out_of_range & (s > 0.5 * min_step)
    found = np.isfinite(u_ok)
    points = np.where(found[:, None], pivot + np.nan_to_num(u_ok)[:, None] * dirs, np.nan)
    return Frontier(angles=angles, distance=u_ok, points=points, found=found)


def xz_section(
    leg: int = 0, n_rays: int = 181, o: np.ndarray = (0.0, 0.0, -1.0)
) -> tuple[Frontier, Frontier]:
    """Outer and inner frontiers of ``leg`` in its vertical plane (the R0 xz plane for leg 0).

    The pivot is P = [105 mm, 0, 0] turned to the leg's azimuth; the rays sweep the radially
    outward half plane, alpha from -90 deg (down) to +90 deg (up), as in the thesis.
    """
    psi = float(spec.LEG_AZIMUTH[leg])
    radial = np.array([np.cos(psi), np.sin(psi), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    pivot = spec.WORKSPACE_PIVOT_X * radial
    angles = np.linspace(-np.pi / 2, np.pi / 2, n_rays)
    outer = frontier(leg, pivot, radial, up, angles, kind="outer", o=o)
    inner = frontier(leg, pivot, radial, up, angles, kind="inner", o=o)
    return outer, inner


def plot_xz_section(path: str, leg: int = 0, n_rays: int = 181) -> tuple[Frontier, Frontier]:
    """Draw ``leg``'s workspace section with the leg at q = 0 to a PNG at ``path``.

    The file is written to a temporary name and renamed, so it is never left half-written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outer, inner = xz_section(leg, n_rays)
    psi = float(spec.LEG_AZIMUTH[leg])
    radial = np.array([np.cos(psi), np.sin(psi), 0.0])

    def to_plane(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return 1e3 * (p @ radial), 1e3 * p[..., 2]

    fig, ax = plt.subplots(figsize=(7, 7.5), dpi=120)
    for fr, colour, label in (
        (outer, "tab:blue", "outer frontier"),
        (inner, "tab:red", "inner frontier"),
    ):
        x, z = to_plane(fr.points[fr.found])
        ax.plot(x, z, ".-", color=colour, ms=2, lw=1, label=label)
    frames = kn.leg_frames(np.zeros(4), leg)
    x, z = to_plane(frames[:, :3, 3])
    ax.plot(x, z, "k-o", lw=2, ms=4, label="leg at q = 0 (J0, J1, J2, knee, E)")
    ax.plot(*to_plane(spec.WORKSPACE_PIVOT_X * radial), "g+", ms=10, label="pivot P")
    j0_plane = 1e3 * spec.MOUNT_RADIUS
    ax.axvline(j0_plane, color="grey", ls=":", lw=1, label="J0 plane (the 3-DoF limit)")
    ax.set_xlabel("radial distance from the torso centre [mm]")
    ax.set_ylabel("z in R0 [mm]")
    ax.set_title(f"HAntR leg {leg}: workspace section, o = [0, 0, -1] (thesis Fig. 13, eq. 20)")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)
    return outer, inner


def _atomic_savefig(fig, path: str) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")


def main(argv: list[str] | None = None) -> int:
    """Kinematics demo: check values, an IKT round trip, and the workspace plot of a leg."""
    ap = argparse.ArgumentParser(description="HAntR kinematics demo and leg workspace section plot")
    ap.add_argument("--out", default="out/workspace_leg0.png", help="PNG to write")
    ap.add_argument("--leg", type=int, default=0, choices=range(spec.NUM_LEGS))
    ap.add_argument("--rays", type=int, default=181, help="number of rays of the frontier search")
    args = ap.parse_args(argv)

    print("foottips at q = 0 in R0 [mm] (thesis check value for leg 0: 198.421, 0, -188.682):")
    for leg, c in enumerate(kn.body_dkt(np.zeros((spec.NUM_LEGS, 4)))):
        print(f"  leg {leg}: {np.array2string(1e3 * c, precision=3, suppress_small=True)}")
    q = np.array([0.3, -0.2, 0.4, 0.2])
    frames = kn.leg_frames(q, args.leg)
    c, tibia = frames[4, :3, 3], frames[4, :3, 3] - frames[3, :3, 3]
    q_back, status = kn.leg_ikt(c, tibia, args.leg)
    print(
        f"IKT(DKT(q)) with o = Tibia direction: q = {q} -> {np.round(q_back, 9)} "
        f"({kn.IKStatus(int(status)).name})"
    )
    q3, status = kn.leg_ikt(c, np.array([0.0, 0.0, -1.0]), args.leg)
    print(
        f"same target, o = [0, 0, -1] (3-DoF mode): q = {np.round(q3, 6)} "
        f"({kn.IKStatus(int(status)).name})"
    )
    print("Jacobian d c / d q at that pose [mm/rad]:")
    print(np.array2string(1e3 * kn.leg_jacobian(q, args.leg), precision=1, suppress_small=True))
    outer, inner = plot_xz_section(args.out, args.leg, args.rays)
    print(
        f"workspace section of leg {args.leg}: outer frontier on {outer.found.sum()} of "
        f"{outer.found.size} rays, inner on {inner.found.sum()}; max reach from P "
        f"{1e3 * np.nanmax(outer.distance):.1f} mm; wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
