"""The thesis's seamless tripod gait with fixed-threshold foot-strike detection, in JAX.

Pure functions; the caller jits and vmaps them. The mathematics lives once in
:mod:`hantr_rl._gait_core` (see there for the gait itself); :mod:`hantr_rl.gait_np` is the numpy
twin with the same names and results, for the robot's runtime.

Typical use, batched over environments with different directions::

    arrays = gait.stack_params([GaitParams(direction=a) for a in angles])
    state = jax.vmap(gait.init_state)(arrays)
    step = jax.jit(jax.vmap(gait.step))
    state, q_goal, info = step(arrays, state, present_ticks, goal_ticks)  # (N, 24) each

``params`` may be a validated :class:`GaitParams` (converted on the host, not under ``jit``) or
its array form :class:`GaitArrays` (any leading batch shape, traceable). Floats follow JAX's
default dtype (float32 unless ``jax_enable_x64``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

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
    "GaitState",
    "arrays",
    "command_arrays",
    "follows_table6",
    "init_state",
    "leg_errors",
    "stack_params",
    "step",
    "strike_threshold",
    "table6_threshold",
    "target_heights",
]


def arrays(params: GaitParams | GaitArrays) -> GaitArrays:
    """:class:`GaitArrays` of ``params`` in JAX's default float dtype (host side)."""
    if isinstance(params, GaitArrays):
        return params
    if not isinstance(params, GaitParams):
        raise TypeError(f"params must be GaitParams or GaitArrays, got {type(params).__name__}")
    return _core.to_arrays(jnp, params, jnp.result_type(float))


def stack_params(params: Sequence[GaitParams]) -> GaitArrays:
    """A batch of parameter sets as one :class:`GaitArrays` with a leading axis, for vmap."""
    if not params:
        raise ValueError("stack_params needs at least one GaitParams")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *(arrays(p) for p in params))


def command_arrays(
    params: GaitParams | GaitArrays, command: Any, table6: bool | None = None
) -> GaitArrays:
    """``params`` set to walk at the body velocity command (vx, vy[, yaw rate]) [m/s, rad/s].

    See :func:`hantr_rl._gait_core.command_arrays`. ``table6`` (whether the threshold follows
    Table 6 at the new foottip speed) defaults to ``params.threshold_ticks is None`` for
    :class:`GaitParams`; pass it explicitly for :class:`GaitArrays`.
    """
    table6 = _core.follows_table6(params, table6)
    return _core.command_arrays(jnp, arrays(params), jnp.asarray(command), table6)


def init_state(params: GaitParams | GaitArrays) -> GaitState:
    """The gait's state before the first period: feet on the nominal footprints (Table 7)."""
    return _core.init_state(jnp, arrays(params))


def step(
    params: GaitParams | GaitArrays,
    state: GaitState,
    present_ticks: jax.Array,
    goal_ticks: jax.Array,
    threshold_ticks: jax.Array | None = None,
    detected: jax.Array | None = None,
) -> tuple[GaitState, jax.Array, dict[str, jax.Array]]:
    """One control period of the seamless tripod gait.

    Args:
        params: gait parameters.
        state: the state after the previous period.
        present_ticks: present positions read from the 24 servos [AX-12A ticks], (24,), servo ID
            order ``i = 4 l + j``.
        goal_ticks: the goals written in the previous period [ticks], (24,).
        threshold_ticks: optional per-leg strike thresholds (6,) [ticks] for this period (an
            adaptive model such as :class:`hantr_rl.thresholds.ThresholdModel`); ``None``
            uses ``params``' fixed threshold.
        detected: optional per-leg decisions (6,) bool of a learned strike detector
            (:mod:`hantr_rl.strike_detector`); they replace the threshold test.

    Returns:
        ``(state, q_goal, info)``: the new state, joint goals for the next period [rad] (24,) in
        servo ID order, and per-leg diagnostics: ``segment`` (6,) int32 (codes
        :data:`SEGMENT_NAMES`), ``swinging`` (6,) bool, ``strike`` (6,) bool, ``error_ticks``
        (6,), ``feet`` (6, 3) targets in R0 [m], ``ik_ok`` (6,), ``threshold_ticks``,
        ``stride_switch`` and ``support_moved`` (scalars).
    """
    p = arrays(params)
    return _core.step(
        jnp,
        p,
        state,
        jnp.asarray(present_ticks),
        jnp.asarray(goal_ticks),
        threshold_ticks,
        detected,
    )


def target_heights(params: GaitParams | GaitArrays, state: GaitState) -> Any:
    """Foot targets of ``state`` above the nominal support plane [m], (..., 6).

    The swing phase the next :func:`step` sees (a :mod:`hantr_rl.thresholds` feature).
    """
    return _core.target_heights(arrays(params), state)


def leg_errors(present_ticks: jax.Array, goal_ticks: jax.Array) -> jax.Array:
    """Mean absolute regulating error of each leg [ticks]: (..., 24) -> (..., 6)."""
    present = jnp.asarray(present_ticks, dtype=jnp.result_type(float))
    return _core.leg_errors(jnp, present, goal_ticks, present.dtype)
