"""numpy twin of :mod:`hantr_rl.gait` for the robot's runtime: same names, same results.

It imports no jax (a test checks), so the thesis's tripod gait runs on the robot's ARM computer
with numpy alone. One call of :func:`step` is one control period for one robot (24 servos);
floats are float64. The gait is described in :mod:`hantr_rl._gait_core`.

    params = GaitParams(direction=math.radians(90), control_period=spec.CONTROL_PERIOD)
    state = gait_np.init_state(params)
    state, q_goal, info = gait_np.step(params, state, present_ticks, goal_ticks)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hantr_rl import _gait_core as _core
from hantr_rl._gait_core import (
    COMMAND_MIN_SPEED,
    COMMAND_TREAD_FOOTTIP_SPEED,
    DESCEND,
    FREEZE_RULES,
    JOINED,
    MAX_HALF_TURN,
    MODES,
    RISE,
    SEGMENT_NAMES,
    STRIKE_TABLES,
    SUPPORT,
    SUPPORT_HEIGHT_RULES,
    TRAVEL,
    GaitArrays,
    GaitParams,
    GaitPlan,
    GaitState,
    follows_table6,
    strike_threshold,
    table6_threshold,
)

__all__ = [
    "COMMAND_MIN_SPEED",
    "COMMAND_TREAD_FOOTTIP_SPEED",
    "DESCEND",
    "FREEZE_RULES",
    "STRIKE_TABLES",
    "SUPPORT_HEIGHT_RULES",
    "JOINED",
    "MAX_HALF_TURN",
    "MODES",
    "RISE",
    "SEGMENT_NAMES",
    "SUPPORT",
    "TRAVEL",
    "GaitArrays",
    "GaitParams",
    "GaitPlan",
    "GaitState",
    "arrays",
    "command_arrays",
    "follows_table6",
    "init_state",
    "leg_errors",
    "step",
    "strike_threshold",
    "table6_threshold",
    "target_heights",
]


def arrays(params: GaitParams | GaitArrays) -> GaitArrays:
    """:class:`GaitArrays` of ``params`` as float64 numpy arrays."""
    if isinstance(params, GaitArrays):
        return params
    if not isinstance(params, GaitParams):
        raise TypeError(f"params must be GaitParams or GaitArrays, got {type(params).__name__}")
    return _core.to_arrays(np, params, np.float64)


def command_arrays(
    params: GaitParams | GaitArrays, command: Any, table6: bool | None = None
) -> GaitArrays:
    """``params`` set to walk at the body velocity command (vx, vy[, yaw rate]) [m/s, rad/s].

    See :func:`hantr_rl._gait_core.command_arrays`. ``table6`` (whether the threshold follows
    Table 6 at the new foottip speed) defaults to ``params.threshold_ticks is None`` for
    :class:`GaitParams`; pass it explicitly for :class:`GaitArrays`.
    """
    table6 = _core.follows_table6(params, table6)
    return _core.command_arrays(np, arrays(params), np.asarray(command), table6)


def init_state(params: GaitParams | GaitArrays) -> GaitState:
    """The gait's state before the first period: feet on the nominal footprints (Table 7)."""
    with np.errstate(all="ignore"):  # masked-out IKT lanes may compute inf before replacement
        return _core.init_state(np, arrays(params))


def step(
    params: GaitParams | GaitArrays,
    state: GaitState,
    present_ticks: np.ndarray,
    goal_ticks: np.ndarray,
    threshold_ticks: np.ndarray | None = None,
    detected: np.ndarray | None = None,
) -> tuple[GaitState, np.ndarray, dict[str, Any]]:
    """One control period of the seamless tripod gait.

    Args:
        params: gait parameters (convert once with :func:`arrays` in a loop, to save time).
        state: the state after the previous period.
        present_ticks: present positions read from the 24 servos [ticks], (24,), servo ID order.
        goal_ticks: the goals written in the previous period [ticks], (24,).
        threshold_ticks: optional per-leg strike thresholds (6,) [ticks] for this period (an
            adaptive model such as :class:`hantr_rl.thresholds.ThresholdModel`); ``None``
            uses ``params``' fixed threshold.
        detected: optional per-leg decisions (6,) bool of a learned strike detector
            (:class:`hantr_rl.strike_detector.DetectorRunner`); they replace the threshold test.

    Returns:
        ``(state, q_goal, info)`` as :func:`hantr_rl.gait.step`: joint goals [rad] (24,).
    """
    present = np.asarray(present_ticks, dtype=np.float64)
    goal = np.asarray(goal_ticks, dtype=np.float64)
    for name, a in (("present_ticks", present), ("goal_ticks", goal)):
        if a.shape != (_core.spec.NUM_JOINTS,):
            raise ValueError(f"{name} must have shape (24,), got {a.shape}")
    p = arrays(params)
    with np.errstate(all="ignore"):
        return _core.step(np, p, state, present, goal, threshold_ticks, detected, _plan(p))


_last_plan: tuple[GaitArrays | None, GaitPlan | None] = (None, None)
"""The last parameters :func:`step` ran and their :func:`hantr_rl._gait_core.plan`: a runtime
walks one command (one :class:`GaitArrays`) for many periods, and the plan was a sixth of a
period's work in numpy. Kept by identity, with the arrays, so it cannot outlive them; one
immutable pair, read once, so that threads stepping other parameters cannot mix them up."""


def _plan(p: GaitArrays) -> GaitPlan:
    global _last_plan
    kept, walk = _last_plan
    if kept is not p or walk is None:
        walk = _core.plan(np, p)
        _last_plan = (p, walk)
    return walk


def target_heights(params: GaitParams | GaitArrays, state: GaitState) -> Any:
    """Foot targets of ``state`` above the nominal support plane [m], (..., 6).

    The swing phase the next :func:`step` sees (a :mod:`hantr_rl.thresholds` feature).
    """
    return _core.target_heights(arrays(params), state)


def leg_errors(present_ticks: np.ndarray, goal_ticks: np.ndarray) -> np.ndarray:
    """Mean absolute regulating error of each leg [ticks]: (..., 24) -> (..., 6)."""
    return _core.leg_errors(np, present_ticks, goal_ticks, np.float64)
