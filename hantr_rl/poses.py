"""Named poses of HAntR computed from the spec: the sit pose's search, shared by model and robot.

The MJCF ``sit`` keyframe (:mod:`envs.hantr_model`) and the runtime's shutdown pose
(:mod:`deploy.runtime`) both come from :func:`sit_leg_angles`; numpy only (the runtime imports it).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from hantr_rl import kinematics_np, spec

SIT_LIMIT_CLEARANCE: Final = math.radians(5.0)
"""Margin the sit pose keeps from every joint limit [rad]."""
SIT_SCAN_STEP: Final = 1e-3
"""Radial resolution of the sit pose search [m]."""


def sit_leg_angles(sole_height: float) -> np.ndarray | None:
    """One leg's sit pose (4,) [rad] with its sole at ``sole_height`` in R0, or ``None``.

    The foot lies radially below its leg (``q0 = 0``, ideal orientation straight down) at the
    smallest radius at which every joint stays :data:`SIT_LIMIT_CLEARANCE` inside the cable-safe
    Table 4 limits. The legs are the same chain rotated about z, so the result holds for all six.

    Args:
        sole_height: z of the foot sphere's lowest point in R0 [m] (negative: below the torso
            origin).
    """
    z = sole_height + spec.FOOTTIP_RADIUS  # E is the foot sphere's centre
    reach = spec.MOUNT_RADIUS + sum(row.x for row in spec.DH)
    radii = np.arange(spec.MOUNT_RADIUS, reach, SIT_SCAN_STEP)
    targets = np.stack([radii, np.zeros_like(radii), np.full_like(radii, z)], axis=-1)
    q, status = kinematics_np.leg_ikt(targets, np.array([0.0, 0.0, -1.0]), 0)
    inside = np.all(
        (q >= spec.JOINT_LOWER_CABLE_SAFE + SIT_LIMIT_CLEARANCE)
        & (q <= spec.JOINT_UPPER_CABLE_SAFE - SIT_LIMIT_CLEARANCE),
        axis=-1,
    )
    ok = np.flatnonzero((status == kinematics_np.IKStatus.OK) & inside)
    return q[ok[0]] if ok.size else None
