"""The frontier search of eq. 20: frontiers bracket the workspace to the search resolution."""

from __future__ import annotations

import numpy as np
import pytest

from hantr_rl import kinematics_np as kn
from hantr_rl import spec, workspace

DOWN = np.array([0.0, 0.0, -1.0])


@pytest.fixture(scope="module")
def section():
    return workspace.xz_section(leg=0, n_rays=61)


def _rays(fr, leg=0):
    psi = spec.LEG_AZIMUTH[leg]
    radial = np.array([np.cos(psi), np.sin(psi), 0.0])
    dirs = np.cos(fr.angles)[:, None] * radial + np.sin(fr.angles)[:, None] * np.array([0, 0, 1.0])
    return spec.WORKSPACE_PIVOT_X * radial, dirs


def test_outer_frontier_brackets_the_workspace(section):
    outer, _ = section
    assert outer.found.mean() > 0.9
    pivot, dirs = _rays(outer)
    u = outer.distance[outer.found]
    d = dirs[outer.found]
    inside = workspace.reachable(pivot + u[:, None] * d, 0, DOWN)
    beyond = workspace.reachable(pivot + (u + spec.WORKSPACE_MIN_STEP)[:, None] * d, 0, DOWN)
    assert inside.all() and not beyond.any()
    # Nothing farther out along a ray is reachable either (checked on a coarse grid).
    for k in (2, 5, 20, 100):
        far = pivot + (u + k * spec.WORKSPACE_STEP)[:, None] * d
        assert not workspace.reachable(far, 0, DOWN).any()


def test_inner_frontier_brackets_the_hole(section):
    outer, inner = section
    pivot, dirs = _rays(inner)
    both = inner.found & outer.found
    assert both.mean() > 0.8
    u = inner.distance[both]
    d = dirs[both]
    assert workspace.reachable(pivot + u[:, None] * d, 0, DOWN).all()
    assert not workspace.reachable(
        pivot + (u - spec.WORKSPACE_MIN_STEP)[:, None] * d, 0, DOWN
    ).any()
    assert np.all(u <= outer.distance[both])


def test_reach_matches_leg_lengths(section):
    """In leg 0's vertical plane the farthest reachable point is within f + t of the Femur joint."""
    outer, _ = section
    pts = outer.points[outer.found]
    q, status = kn.leg_ikt(pts, DOWN, 0)
    assert np.all(status == kn.IKStatus.OK)
    j2 = kn.leg_frames(q, 0)[:, 2, :3, 3]
    dist = np.linalg.norm(pts - j2, axis=1)
    assert np.all(dist < spec.FEMUR_LENGTH + spec.TIBIA_LENGTH)
    assert dist.max() > spec.FEMUR_LENGTH + spec.TIBIA_LENGTH - 2 * spec.WORKSPACE_MIN_STEP


def test_bad_arguments():
    with pytest.raises(ValueError, match="kind must be"):
        workspace.frontier(0, np.zeros(3), np.eye(3)[0], np.eye(3)[2], np.zeros(1), kind="middle")
    with pytest.raises(ValueError, match="orthonormal"):
        workspace.frontier(0, np.zeros(3), np.eye(3)[0], np.eye(3)[0], np.zeros(1))


def test_plot_command_writes_png(tmp_path):
    out = tmp_path / "ws.png"
    assert workspace.main(["--out", str(out), "--rays", "31"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name != "ws.png"]  # no temporary left behind
