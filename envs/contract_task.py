"""The simulated task a policy bundle's contract describes, and the check that a task matches it.

A bundle (:mod:`deploy.bundle`) carries the sim-to-real contract it was trained under
(:class:`hantr_rl.contract.Contract`: control period, action mode and scale, command scales, the
IMU, the gait under a residual policy). To run the bundle in the simulator (the benchmark, the
viewer, a rendered video, the pre-trained bundle's test) the task must be configured as that
contract says, whatever today's defaults are: :func:`task_config` does it, and
:func:`check_contract` refuses a task that observes or acts otherwise, with what to do about it.

Every caller that evaluates a bundle in simulation goes through these two, so there is one
reading of a contract on the simulator's side (the robot's is :mod:`deploy.controllers`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from envs.locomotion import Locomotion, LocomotionConfig


def task_config(base: LocomotionConfig, contract: Any) -> LocomotionConfig:
    """``base`` (terrain, randomisation, episode length...) set to the contract's task.

    Args:
        base: the task to evaluate on.
        contract: a :class:`hantr_rl.contract.Contract` (``Bundle.contract``).

    Returns:
        ``base`` with the contract's period, action mode and scale, IMU use, gait clock,
        command scales and (``residual``) gait.
    """
    c = contract
    mode = c.action_mode
    scale = (
        {"joint_action_scale": c.action_scale}
        if mode == "joint"
        else {"foottip_action_scale": c.action_scale}
        if mode in ("foottip", "residual")
        else {}
    )
    if mode == "residual":  # the gait under the policy, as exported
        scale["gait"] = c.gait
        scale["gait_turns"] = c.gait_turns
    return dataclasses.replace(
        base,
        ctrl_dt=c.control_period,
        action_mode=mode,
        use_imu=c.needs_imu,
        gait_frequency=c.gait_frequency,
        command=dataclasses.replace(
            base.command, max_speed=c.max_speed, max_yaw_rate=c.max_yaw_rate
        ),
        **scale,
    )


def policy_action(bundle: Any, state: np.ndarray) -> np.ndarray:
    """A bundle's mean action (N, A), float32, for actor observations ``state`` (N, S).

    Clipped as its contract says: how every simulator-side caller evaluates a bundle.
    """
    lo, hi = bundle.contract.action_clip
    return np.clip(bundle.policy(state), lo, hi).astype(np.float32)


def check_contract(contract: Any, task: Locomotion) -> None:
    """Raise ``ValueError`` unless ``task`` observes and acts as the bundle's contract says."""
    ours = [(s.name, s.size, float(s.scale)) for s in task.observation_layout()]
    theirs = [(s.name, s.size, float(s.scale)) for s in contract.segments]
    if ours != theirs:
        raise ValueError(
            f"the bundle's observation layout {theirs} differs from the task's {ours}: export the "
            "bundle again with this version of hantr-rl"
        )
    home = np.asarray(task.home_q).reshape(-1)
    if not np.allclose(contract.default_pose, home, atol=1e-9):
        raise ValueError("the bundle's default pose differs from the task's home pose")
    if contract.action_mode == "residual" and contract.gait != task.gait_params:
        raise ValueError(
            f"the bundle's gait {contract.gait} differs from the task's {task.gait_params}"
        )
    if contract.action_mode == "residual" and contract.gait_turns != task.contract.gait_turns:
        raise ValueError(
            f"the bundle's gait {'turns' if contract.gait_turns else 'walks straight'}, the "
            "task's does not: configure the task with envs.contract_task.task_config"
        )
    if contract.action_size != task.action_size:
        raise ValueError(
            f"the bundle acts with {contract.action_size} numbers, the task takes "
            f"{task.action_size}"
        )
