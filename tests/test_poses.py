"""Tests of :mod:`hantr_rl.poses`: the sit pose puts the soles where asked, inside the limits."""

from __future__ import annotations

import numpy as np

from hantr_rl import kinematics_np, poses, spec

ATOL_SOLE = 1e-9
"""The IKT's solution reaches the requested sole height to this [m]."""


def test_sit_pose_reaches_the_sole_height_inside_the_limits() -> None:
    for sole in (-spec.MOUNT_HEIGHT, -0.05):
        q = poses.sit_leg_angles(sole)
        assert q is not None and q[0] == 0.0
        foot = kinematics_np.leg_dkt(q, 0)
        assert abs(foot[2] - spec.FOOTTIP_RADIUS - sole) < ATOL_SOLE
        assert abs(foot[1]) < ATOL_SOLE  # radially below the leg
        margin = poses.SIT_LIMIT_CLEARANCE - 1e-12
        assert np.all(q >= spec.JOINT_LOWER_CABLE_SAFE + margin)
        assert np.all(q <= spec.JOINT_UPPER_CABLE_SAFE - margin)
    assert poses.sit_leg_angles(-1.0) is None  # a metre below the torso: out of reach
