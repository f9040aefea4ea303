"""The thesis's seamless tripod gait with fixed-threshold foot-strike detection, written once.

The gait of thesis 4.2.2 (Table 7) over an array namespace ``xp`` (``numpy`` or ``jax.numpy``):
:mod:`hantr_rl.gait` binds it to JAX (jit/vmap-able), :mod:`hantr_rl.gait_np` to numpy (for the
robot's runtime). Writing the mathematics once keeps the twins from drifting apart; the tests
still compare them step by step.

The gait, in the torso frame R0 (z up), the direction of travel ``d`` an angle in R0's xy plane:

- The tripods ``spec.TRIPODS`` alternate. Legs of the swinging tripod move through three
  segments: A (rise straight up by ``lift_height``), B (travel horizontally along ``d`` to
  ``descent_backstep`` beyond the touchdown point) and C (descend to ``descent_depth`` below
  the support plane, moving ``descent_backstep`` against ``d``). Each segment is a straight line
  walked at ``foottip_speed``.
- In segment C only (``adaptive`` mode), a leg's strike is detected when its mean absolute
  regulating error ``|goal - present|`` [ticks] over its four joints exceeds ``threshold_ticks``
  (thesis 4.2, Table 6; :func:`step` also takes per-leg thresholds, e.g. from
  :mod:`hantr_rl.thresholds`).
  A striking leg joins the support set (segment J) for the rest of the stride, frozen by one
  of :data:`FREEZE_RULES` (thesis 4.2.2: "we fix current position to former supporting legs";
  which position it does not say): ``measured``, where it touched (the direct kinematics of the
  present reading); ``commanded``, its commanded target at detection; ``restore``, measured,
  and every support leg then returns to the nominal support plane at ``restore_speed``, so the
  torso comes back to its commanded height; ``level``, measured, and when the next stride
  starts its support legs are set to the nominal support plane at once (thesis 4.2.2: at a
  stride's start the support positions are captured, "neglecting yaw and roll rotations by
  assigning fixed resulting foottip height"). A leg that finishes C without a strike joins the
  support at C's end.
- The gait without strike detection has two readings (:data:`MODES`): ``detection_off`` is the
  same gait with the detector switched off (the thesis walked "with adaptive gait enabled and
  disabled"), so every C reaches ``descent_depth`` below the plane and the freeze rule's
  support-height part (``restore``, ``level``) still applies; ``non_adaptive`` is a
  fixed-height gait whose C ends on the nominal support plane.
- Support legs (S and J) translate the support polygon against ``d`` at the speed that moves it
  one stride per nominal swing, as far as the workspace allows: a step that would put any support
  leg outside its workspace (IKT not OK, or outside the cable-safe joint limits) is not taken.
- Turning (``yaw_rate`` non-zero; not in the thesis, whose gait walks straight): the support legs
  also turn the polygon about R0's z axis at ``-yaw_rate``, and a swinging leg touches down where
  its footprint is turned by half the stride's turn (``yaw_rate`` times the nominal swing time
  over two, at most :data:`MAX_HALF_TURN`) and shifted by half the stride, with segment C's
  backstep against that leg's own travel. At ``yaw_rate = 0`` this is the straight gait exactly.
- The stride ends, and the tripods swap, when every swinging leg has joined the support set
  (struck, or finished C). The first stride starts from the nominal footprints, tripod
  ``spec.TRIPODS[1]`` swinging (Table 7).

Foot targets go through the thesis's inverse kinematics with the ideal foottip orientation
``foot_orientation`` (``[0, 0, -1]``: the 3-DoF-like mode with q0 = 0). A leg whose target has no
solution within the limits keeps its previous goal.

Every function here is pure and branch-free on array values (``xp.where`` only), so the JAX
front end jits and vmaps it. This module imports neither numpy nor jax at run time, except numpy
for host-side validation.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

from hantr_rl import _kinematics_core as _kc
from hantr_rl import spec

# --------------------------------------------------------------------------------------------
# Segments (Table 7): S support, A rise, B travel, C descend, J joined the support after landing
# --------------------------------------------------------------------------------------------
SUPPORT, RISE, TRAVEL, DESCEND, JOINED = range(5)
SEGMENT_NAMES = ("S", "A", "B", "C", "J")
"""Letters of the segments by code: the thesis's S, A, B, C and J (landed, now supporting)."""

MODES = ("adaptive", "non_adaptive", "detection_off")
"""Gait modes (see the module docstring): strike detection on; off with C ending on the support
plane; off with C reaching ``descent_depth`` below it, as with detection on."""
FREEZE_RULES = ("measured", "commanded", "restore", "level")
"""How a striking leg is frozen (see the module docstring); codes 0 to 3 in :class:`GaitArrays`."""
FREEZE_MEASURED, FREEZE_COMMANDED, FREEZE_RESTORE, FREEZE_LEVEL = range(len(FREEZE_RULES))
SUPPORT_HEIGHT_RULES = ("restore", "level")
"""The freeze rules that also return the support to the nominal plane: the only part of a rule
that acts when nothing strikes (``detection_off``)."""

DEFAULT_CONTROL_PERIOD = 0.02
"""Default control period [s]: the simulated environment's ``LocomotionConfig.ctrl_dt`` (a test
checks they agree); the robot's runtime may pass ``spec.CONTROL_PERIOD`` instead."""

_REACH_TOL = 1e-6
"""[m] a segment's end counts as reached within this: removes the knife edge where the distance
left is an exact multiple of the step, at which float rounding could split the twins."""
_TINY = 1e-12


def home_footprints() -> Any:
    """Foottips of the home pose ``spec.HOME_JOINT_ANGLES`` (MJCF keyframe) in R0 [m], (6, 3)."""
    import numpy as np

    q = np.asarray(spec.HOME_JOINT_ANGLES, dtype=float).reshape(spec.NUM_LEGS, spec.JOINTS_PER_LEG)
    return _kc.leg_dkt(np, q, np.arange(spec.NUM_LEGS))


STRIKE_TABLES = tuple(spec.STRIKE_THRESHOLD_TABLES)
"""Names of the strike threshold tables, the bus schedules they were made for: ``thesis``
(Table 6) and ``runtime`` (``spec.STRIKE_THRESHOLD_TABLES``)."""


def strike_threshold(foottip_speed: float, table: str = "thesis") -> float:
    """The fixed strike threshold [ticks] of ``table`` at ``foottip_speed`` [m/s].

    Linear between the table's speeds (``spec.STRIKE_THRESHOLD_SPEEDS``); beyond its ends the
    nearest entry holds (the thesis gives no value outside 0.1 to 0.8 m/s).
    """
    import numpy as np

    if table not in spec.STRIKE_THRESHOLD_TABLES:
        raise ValueError(f"strike threshold table must be one of {STRIKE_TABLES}, got {table!r}")
    ticks = spec.STRIKE_THRESHOLD_TABLES[table]
    return float(np.interp(foottip_speed, spec.STRIKE_THRESHOLD_SPEEDS, ticks))


def table6_threshold(foottip_speed: float) -> float:
    """Table 6's fixed strike threshold [ticks] at ``foottip_speed`` [m/s] (the thesis's loop)."""
    return strike_threshold(foottip_speed, "thesis")


@dataclass(frozen=True)
class GaitParams:
    """Parameters of the seamless tripod gait, SI units, validated on construction.

    Attributes:
        stride: foottip travel per stride in R0 along the direction of travel [m]; 0 treads in
            place. Support legs move it back, swinging legs forward.
        lift_height: rise of segment A above the support plane [m].
        descent_depth: how far below the support plane segment C reaches [m] (``adaptive``
            and ``detection_off`` modes; in ``non_adaptive`` mode C ends on the plane).
        descent_backstep: how far segment C moves against the direction of travel [m].
        foottip_speed: speed of a swinging foottip along its segments [m/s]; also selects the
            Table 6 threshold.
        direction: direction of travel, angle in the R0 xy plane from x [rad].
        yaw_rate: the body's turning rate about R0's z axis [rad/s], counter-clockwise positive
            (0: the thesis's straight gait); see the module docstring. The nominal trajectory's
            reachability is checked for the straight gait only: a turning leg whose target
            leaves the workspace keeps its previous goal, as any leg does.
        body_height: torso origin above the support plane [m]; ``None``: the home pose's.
        stance_radius: radial distance of the nominal footprints from the torso axis [m];
            ``None``: the home pose's.
        threshold_ticks: strike threshold on the mean absolute regulating error of a leg
            [ticks]; ``None``: ``strike_table`` interpolated at ``foottip_speed``.
        strike_table: the threshold table followed when ``threshold_ticks`` is ``None``,
            named by the bus schedule it was made for (:data:`STRIKE_TABLES`): ``thesis``
            (Table 6, errors read right after the write in the thesis's 50 ms loop) or
            ``runtime`` (the same rule on the runtime's read-decide-write loop, where errors
            are read 14 to 17 ms after the write). Set it to the loop the gait runs on.
        mode: one of :data:`MODES`: ``"adaptive"`` (strike detection in C),
            ``"non_adaptive"`` (no detection, fixed foot height) or ``"detection_off"`` (the
            adaptive gait with its detector off: C reaches ``descent_depth``).
        freeze: where a striking leg is frozen, one of :data:`FREEZE_RULES`. Default
            ``level``, chosen by measurement (``experiments.adaptive``, 32 paired seeds, the
            thesis's loop, 0.3 m/s; docs/thesis_experiments.md): the lowest torso height variance of
            the four rules, 7.5 mm^2 on flat ground and 12.8 on rough (``restore`` 16.4 and 20.6,
            ``commanded`` 11.6 and 18.8, ``measured`` 50.1 and 57.5), at the commanded height
            (198 mm against the non-adaptive gait's 197 mm). Its cost: 0.96 mid-air stops a
            second on flat ground against ``restore``'s 0.56 (strike precision 0.83 against
            0.90).
        restore_speed: with ``freeze="restore"``, the vertical speed at which support legs
            return to the nominal support plane [m/s].
        control_period: time between two calls of ``step`` [s].
        foot_orientation: ideal foottip orientation ``o`` for the IKT, R0, any length.
    """

    stride: float = 0.06
    lift_height: float = 0.03
    descent_depth: float = 0.02
    descent_backstep: float = 0.01
    foottip_speed: float = 0.3
    direction: float = 0.0
    yaw_rate: float = 0.0
    body_height: float | None = None
    stance_radius: float | None = None
    threshold_ticks: float | None = None
    strike_table: Literal["thesis", "runtime"] = "thesis"
    mode: Literal["adaptive", "non_adaptive", "detection_off"] = "adaptive"
    freeze: Literal["measured", "commanded", "restore", "level"] = "level"
    restore_speed: float = 0.02
    control_period: float = DEFAULT_CONTROL_PERIOD
    foot_orientation: tuple[float, float, float] = field(default=(0.0, 0.0, -1.0))

    def __post_init__(self) -> None:
        """Check every value and the nominal trajectory's reachability; say what to fix."""
        import numpy as np

        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(f"GaitParams: {msg}")

        def num(name: str) -> float:
            v = getattr(self, name)
            need(
                isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool),
                f"{name} must be a number, got {v!r}",
            )
            need(math.isfinite(float(v)), f"{name} must be finite, got {v!r}")
            return float(v)

        need(self.mode in MODES, f"mode must be one of {MODES}, got {self.mode!r}")
        need(
            self.strike_table in STRIKE_TABLES,
            f"strike_table must be one of {STRIKE_TABLES}, got {self.strike_table!r}",
        )
        need(
            self.freeze in FREEZE_RULES,
            f"freeze must be one of {FREEZE_RULES}, got {self.freeze!r}",
        )
        need(num("restore_speed") > 0.0, f"restore_speed must be > 0 m/s, got {self.restore_speed}")
        need(num("stride") >= 0.0, f"stride must be >= 0 m, got {self.stride}")
        need(num("lift_height") > 0.0, f"lift_height must be > 0 m, got {self.lift_height}")
        need(num("descent_depth") >= 0.0, f"descent_depth must be >= 0 m, got {self.descent_depth}")
        need(
            num("descent_backstep") >= 0.0,
            f"descent_backstep must be >= 0 m, got {self.descent_backstep}",
        )
        need(num("foottip_speed") > 0.0, f"foottip_speed must be > 0 m/s, got {self.foottip_speed}")
        num("direction")
        num("yaw_rate")
        need(
            num("control_period") > 0.0,
            f"control_period must be > 0 s, got {self.control_period}",
        )
        for name in ("body_height", "stance_radius", "threshold_ticks"):
            if getattr(self, name) is not None:
                need(num(name) > 0.0, f"{name} must be > 0 (or None for the default)")
        o = np.asarray(self.foot_orientation, dtype=float)
        need(
            o.shape == (3,) and bool(np.all(np.isfinite(o))) and float(np.abs(o).max()) > 0.0,
            f"foot_orientation must be a finite non-zero 3-vector, got {self.foot_orientation!r}",
        )
        step = self.foottip_speed * self.control_period
        need(
            step < self.lift_height,
            f"foottip_speed * control_period ({step:.4g} m) must be below lift_height "
            f"({self.lift_height} m): lower the speed or the period, or lift higher",
        )
        self._check_reachable()

    # ---------------------------------------------------------------- derived values
    @property
    def resolved_body_height(self) -> float:
        """Torso origin above the support plane [m] (the home pose's if not given)."""
        if self.body_height is not None:
            return float(self.body_height)
        return float(-home_footprints()[0, 2])

    @property
    def resolved_stance_radius(self) -> float:
        """Radius of the nominal footprints [m] (the home pose's if not given)."""
        if self.stance_radius is not None:
            return float(self.stance_radius)
        f = home_footprints()[0]
        return float(math.hypot(f[0], f[1]))

    @property
    def resolved_threshold_ticks(self) -> float:
        """Strike threshold [ticks] (``strike_table`` at ``foottip_speed`` if not given)."""
        if self.threshold_ticks is not None:
            return float(self.threshold_ticks)
        return strike_threshold(self.foottip_speed, self.strike_table)

    @property
    def adaptive(self) -> bool:
        """Whether strike detection is on."""
        return self.mode == "adaptive"

    @property
    def descends(self) -> bool:
        """Whether segment C reaches ``descent_depth`` below the support plane."""
        return self.mode != "non_adaptive"

    @property
    def depth(self) -> float:
        """How far below the support plane segment C ends [m]."""
        return self.descent_depth if self.descends else 0.0

    def footprints(self) -> Any:
        """Nominal footprints in R0 [m], numpy (6, 3): on the support plane, at the stance."""
        import numpy as np

        r = self.resolved_stance_radius
        az = spec.LEG_AZIMUTH
        z = np.full(spec.NUM_LEGS, -self.resolved_body_height)
        return np.stack([r * np.cos(az), r * np.sin(az), z], axis=-1)

    def support_speed(self) -> float:
        """Speed at which support legs move the polygon [m/s]: one stride per nominal swing."""
        return float(_support_speed(math, *self._timing_args()))

    @classmethod
    def for_body_speed(cls, speed: float, **fields: Any) -> GaitParams:
        """Parameters whose nominal support speed is ``speed`` [m/s].

        The support speed is proportional to the foottip speed, so only ``foottip_speed`` is
        solved for; every other field is ``fields`` or its default. E.g.
        ``GaitParams.for_body_speed(0.2, mode="non_adaptive", direction=math.pi / 2)``.
        """
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0.0):
            raise ValueError(f"GaitParams.for_body_speed: speed must be > 0 m/s, got {speed!r}")
        fields.pop("foottip_speed", None)
        base = cls(**fields)
        if base.stride <= 0.0:
            raise ValueError("GaitParams.for_body_speed: a gait with stride 0 does not travel")
        return dataclasses.replace(
            base, foottip_speed=base.foottip_speed * speed / base.support_speed()
        )

    def _timing_args(self) -> tuple[float, ...]:
        return (
            self.stride,
            self.lift_height,
            self.depth,
            self.descent_backstep,
            self.foottip_speed,
        )

    def _check_reachable(self) -> None:
        """The nominal trajectory's corners must be within every leg's workspace."""
        import numpy as np

        feet = self.footprints()
        d = np.array([math.cos(self.direction), math.sin(self.direction), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        depth = self.depth
        half = 0.5 * self.stride * d
        corners = {
            "footprint": 0.0 * d,
            "stride start (support end)": -half,
            "top of segment A": -half + self.lift_height * up,
            "end of segment B": half + self.descent_backstep * d + self.lift_height * up,
            "end of segment C": half - depth * up,
        }
        o = np.asarray(self.foot_orientation, dtype=float)
        legs = np.arange(spec.NUM_LEGS)
        for what, offset in corners.items():
            with np.errstate(all="ignore"):
                q, status = _kc.leg_ikt(np, feet + offset, o, legs)
            ok = (status == int(_kc.IKStatus.OK)) & _kc.leg_reachable(np, q, cable_safe=True)
            if not np.all(ok):
                leg = int(np.flatnonzero(~ok)[0])
                raise ValueError(
                    f"GaitParams: the {what} of leg {leg} at {np.round(feet[leg] + offset, 4)} m "
                    f"(IKT status {_kc.IKStatus(int(status[leg])).name}) is outside the workspace "
                    f"for direction {math.degrees(self.direction):.1f} deg: reduce stride "
                    f"({self.stride} m), lift_height or descent_depth, or change body_height / "
                    "stance_radius"
                )


class GaitArrays(NamedTuple):
    """:class:`GaitParams` as a pytree of arrays, for jit and vmap (stack for a batch).

    Every field is an array of shape (...,) except ``footprints`` (..., 6, 3) and
    ``foot_orientation`` (..., 3); ``adaptive`` (detection on) and ``descends`` (C reaches
    ``descent_depth``) are boolean; ``threshold_table`` (..., 4) holds the ticks of
    :attr:`GaitParams.strike_table` at ``spec.STRIKE_THRESHOLD_SPEEDS``. Units as in
    :class:`GaitParams`.
    """

    stride: Any
    lift_height: Any
    descent_depth: Any
    descent_backstep: Any
    foottip_speed: Any
    direction: Any
    yaw_rate: Any
    threshold_ticks: Any
    threshold_table: Any
    adaptive: Any
    descends: Any
    freeze: Any
    restore_speed: Any
    control_period: Any
    footprints: Any
    foot_orientation: Any


class GaitState(NamedTuple):
    """The gait's state between control periods (a pytree of arrays).

    Attributes:
        feet: foottip targets in R0 [m], (6, 3).
        segment: per-leg segment code (6,) int32: SUPPORT, RISE, TRAVEL, DESCEND or JOINED.
        seg_end: end point of each swinging leg's current segment in R0 [m], (6, 3).
        swing_tripod: index into ``spec.TRIPODS`` of the swinging tripod, () int32.
        q_goal: the last joint goals [rad], (24,) in servo ID order (kept where the IKT fails).
        stride: number of completed strides, () int32.
        step: number of control periods so far, () int32.
    """

    feet: Any
    segment: Any
    seg_end: Any
    swing_tripod: Any
    q_goal: Any
    stride: Any
    step: Any


def to_arrays(xp: Any, params: GaitParams, dtype: Any) -> GaitArrays:
    """Host-side conversion of validated :class:`GaitParams` to :class:`GaitArrays`."""
    return GaitArrays(
        stride=xp.asarray(params.stride, dtype=dtype),
        lift_height=xp.asarray(params.lift_height, dtype=dtype),
        descent_depth=xp.asarray(params.descent_depth, dtype=dtype),
        descent_backstep=xp.asarray(params.descent_backstep, dtype=dtype),
        foottip_speed=xp.asarray(params.foottip_speed, dtype=dtype),
        direction=xp.asarray(params.direction, dtype=dtype),
        yaw_rate=xp.asarray(params.yaw_rate, dtype=dtype),
        threshold_ticks=xp.asarray(params.resolved_threshold_ticks, dtype=dtype),
        threshold_table=xp.asarray(spec.STRIKE_THRESHOLD_TABLES[params.strike_table], dtype=dtype),
        adaptive=xp.asarray(params.adaptive),
        descends=xp.asarray(params.descends),
        freeze=xp.asarray(FREEZE_RULES.index(params.freeze), dtype=xp.int32),
        restore_speed=xp.asarray(params.restore_speed, dtype=dtype),
        control_period=xp.asarray(params.control_period, dtype=dtype),
        footprints=xp.asarray(params.footprints(), dtype=dtype),
        foot_orientation=xp.asarray(params.foot_orientation, dtype=dtype),
    )


def _swing_path(xp: Any, stride: Any, lift: Any, depth: Any, back: Any) -> Any:
    """Nominal swing path [m]: A (lift) + B (stride + backstep) + C (the slanted descent)."""
    return lift + stride + back + xp.sqrt(back * back + (lift + depth) * (lift + depth))


def _support_speed(xp: Any, stride: Any, lift: Any, depth: Any, back: Any, speed: Any) -> Any:
    """One stride per nominal swing [m/s]."""
    return stride * speed / _swing_path(xp, stride, lift, depth, back)


MAX_HALF_TURN = 0.1
"""[rad] most a footprint is turned for a touchdown (half a stride's turn): 20 mm along the arc
at the home stance's 0.2 m radius, half the default training stride. A yaw rate whose half-turn
per nominal swing is larger turns this much a stride (the gait turns slower than commanded)."""


COMMAND_MIN_SPEED = 1e-3
"""[m/s] body speed commands below this tread in place (stride 0) along the base direction."""
COMMAND_TREAD_FOOTTIP_SPEED = 0.1
"""[m/s] foottip speed of treading in place (the slowest Table 6 speed)."""
_MAX_STEP_FRACTION = 0.95  # of lift_height per period: GaitParams' validity bound, with margin


def follows_table6(params: GaitParams | GaitArrays, table6: bool | None = None) -> bool:
    """Whether :func:`command_arrays` re-reads the strike table at a new foottip speed (host).

    ``table6`` given wins; else a :class:`GaitParams` without an explicit ``threshold_ticks``
    follows its ``strike_table``. :class:`GaitArrays` have lost that distinction, so they need
    ``table6``.
    """
    if table6 is not None:
        return bool(table6)
    if not isinstance(params, GaitParams):
        raise TypeError("command_arrays: pass table6 explicitly with GaitArrays")
    return params.threshold_ticks is None


def command_arrays(xp: Any, p: GaitArrays, command: Any, table6: bool) -> GaitArrays:
    """The gait ``p`` set to walk at a body velocity command (traceable, branch-free).

    The direction of travel becomes the command's, and the foottip speed the one whose nominal
    support speed (:meth:`GaitParams.support_speed`, the relation
    :meth:`GaitParams.for_body_speed` inverts) is the commanded speed; a command below
    :data:`COMMAND_MIN_SPEED` treads in place. The foottip speed is capped where one period's
    step would reach ``lift_height`` (the gait's validity bound). A command's yaw rate becomes
    the gait's ``yaw_rate`` (treading in place, the gait turns on the spot). This is how the
    ``residual`` action mode of :mod:`envs.locomotion` and the robot's runtime derive the gait
    under a policy from the same command, so both must call it.

    Args:
        xp: array namespace.
        p: base gait parameters (their ``direction`` is kept for treading in place).
        command: (3,) body velocity command (vx, vy, yaw rate) in R0 [m/s, m/s, rad/s], or
            (2,) (vx, vy), which keeps ``p.yaw_rate``.
        table6: whether the strike threshold follows ``p.threshold_table`` (Table 6 or the
            runtime loop's, :attr:`GaitParams.strike_table`) at the new foottip speed (a base
            without an explicit ``threshold_ticks``); else ``p.threshold_ticks`` is kept.
    """
    dtype = p.footprints.dtype
    vx = xp.asarray(command[0], dtype=dtype)
    vy = xp.asarray(command[1], dtype=dtype)
    yaw_rate = p.yaw_rate if len(command) < 3 else xp.asarray(command[2], dtype=dtype)
    speed = xp.sqrt(vx * vx + vy * vy)
    moving = speed > COMMAND_MIN_SPEED
    depth = xp.where(p.descends, p.descent_depth, 0.0 * p.descent_depth)
    path = (
        p.lift_height
        + p.stride
        + p.descent_backstep
        + xp.sqrt(p.descent_backstep * p.descent_backstep + (p.lift_height + depth) ** 2)
    )
    top = _MAX_STEP_FRACTION * p.lift_height / p.control_period
    foottip = speed * path / xp.maximum(p.stride, _TINY)
    foottip = xp.where(moving, foottip, COMMAND_TREAD_FOOTTIP_SPEED + 0.0 * foottip)
    foottip = xp.clip(foottip, 0.0, top)
    threshold = p.threshold_ticks
    if table6:
        threshold = xp.interp(
            foottip, xp.asarray(spec.STRIKE_THRESHOLD_SPEEDS, dtype=dtype), p.threshold_table
        ).astype(dtype)
    return p._replace(
        stride=xp.where(moving, p.stride, 0.0 * p.stride).astype(dtype),
        foottip_speed=foottip.astype(dtype),
        direction=xp.where(moving, xp.arctan2(vy, vx), p.direction).astype(dtype),
        yaw_rate=xp.asarray(yaw_rate, dtype=dtype),
        threshold_ticks=threshold,
    )


def _tripod_mask(xp: Any, swing_tripod: Any) -> Any:
    """(6,) bool: which legs belong to tripod ``swing_tripod`` (0 or 1) of ``spec.TRIPODS``."""
    masks = [[leg in tri for leg in range(spec.NUM_LEGS)] for tri in spec.TRIPODS]
    return xp.where(swing_tripod == 1, xp.asarray(masks[1]), xp.asarray(masks[0]))


def _ik(xp: Any, feet: Any, o: Any) -> tuple[Any, Any]:
    """IKT of the six legs: goals (..., 6, 4) [rad] and whether each is usable (OK, cable-safe).

    ``feet``: targets in R0 (..., 6, 3) [m]; the usable flags are (..., 6).
    """
    q, status = _kc.leg_ikt(xp, feet, o, xp.arange(spec.NUM_LEGS))
    ok = (status == int(_kc.IKStatus.OK)) & _kc.leg_reachable(xp, q, cable_safe=True)
    return q, ok


def _turned(xp: Any, points: Any, angle: Any) -> Any:
    """Points (6, 3) turned by ``angle`` [rad] about R0's z axis (counter-clockwise)."""
    return _turned_cs(xp, points, xp.cos(angle), xp.sin(angle))


def _turned_cs(xp: Any, points: Any, c: Any, s: Any) -> Any:
    """Points (6, 3) turned about R0's z axis by the angle of cosine ``c`` and sine ``s``."""
    x, y = points[:, 0], points[:, 1]
    return xp.stack([c * x - s * y, s * x + c * y, points[:, 2]], axis=-1)


def _with_z(xp: Any, xy_from: Any, z: Any) -> Any:
    """Points (6, 3) with x, y of ``xy_from`` (6, 3) and height ``z`` (6,)."""
    return xp.stack([xy_from[:, 0], xy_from[:, 1], z], axis=-1)


class GaitPlan(NamedTuple):
    """What a period of the gait needs from its parameters alone (no state): :func:`plan`.

    The same every period while the parameters stay, which on the robot is while the command
    does; the numpy twin keeps it, so the runtime computes it once a command, not once a period.

    Attributes:
        d: direction of travel in R0 (3,).
        z_plane: the nominal support plane's height in R0 [m] (6,).
        depth: how far C descends below the plane [m] (0 unless ``descends``).
        c_len: C's nominal length [m].
        shift: the support's translation a period in R0 [m] (3,).
        turn_cos, turn_sin: of the support's turn a period (``-yaw_rate * control_period``).
        dz_max: ``restore``'s largest height change a period [m].
        step_len: a swinging leg's step a period [m].
        end_b: B's end in R0 [m] (6, 3); its height is the state's (the leg's rise).
        end_c: C's end in R0 [m] (6, 3).
    """

    d: Any
    z_plane: Any
    depth: Any
    c_len: Any
    shift: Any
    turn_cos: Any
    turn_sin: Any
    dz_max: Any
    step_len: Any
    end_b: Any
    end_c: Any


def plan(xp: Any, p: GaitArrays) -> GaitPlan:
    """The parameter-only part of :func:`step` (pure); see :class:`GaitPlan`."""
    d = xp.stack([xp.cos(p.direction), xp.sin(p.direction), xp.zeros_like(p.direction)])
    z_plane = p.footprints[:, 2]
    depth = xp.where(p.descends, p.descent_depth, 0.0 * p.descent_depth)
    c_len = xp.sqrt(
        p.descent_backstep * p.descent_backstep + (p.lift_height + depth) * (p.lift_height + depth)
    )
    v_support = _support_speed(
        xp, p.stride, p.lift_height, depth, p.descent_backstep, p.foottip_speed
    )
    turn = -p.yaw_rate * p.control_period
    # The touchdown: the footprint turned by half the stride's turn, shifted by half the stride.
    swing_time = _swing_path(xp, p.stride, p.lift_height, depth, p.descent_backstep) / xp.maximum(
        p.foottip_speed, _TINY
    )
    half_turn = xp.clip(0.5 * p.yaw_rate * swing_time, -MAX_HALF_TURN, MAX_HALF_TURN)
    turned = _turned(xp, p.footprints, half_turn)
    touchdown = turned + (0.5 * p.stride) * d  # (6, 3), on the support plane
    # Segment C's backstep runs against each leg's own travel (d while not turning).
    travel = turned - _turned(xp, p.footprints, -half_turn) + p.stride * d
    travel_len = xp.sqrt(xp.sum(travel * travel, axis=-1, keepdims=True))
    own = (p.yaw_rate != 0.0) & (travel_len > _TINY)
    d_leg = xp.where(own, travel / xp.where(own, travel_len, 1.0), d)
    return GaitPlan(
        d=d,
        z_plane=z_plane,
        depth=depth,
        c_len=c_len,
        shift=-(v_support * p.control_period) * d,
        turn_cos=xp.cos(turn),
        turn_sin=xp.sin(turn),
        dz_max=p.restore_speed * p.control_period,
        step_len=p.foottip_speed * p.control_period,
        end_b=touchdown + p.descent_backstep * d_leg,
        end_c=_with_z(xp, touchdown, z_plane - depth),
    )


def init_state(xp: Any, p: GaitArrays) -> GaitState:
    """The state before the first control period: all feet on the nominal footprints.

    Table 7's first stride: ``spec.TRIPODS[1]`` starts segment A, ``spec.TRIPODS[0]`` supports.
    """
    feet = p.footprints
    dtype = feet.dtype
    swing_tripod = xp.asarray(1, dtype=xp.int32)
    swinging = _tripod_mask(xp, swing_tripod)
    segment = xp.where(swinging, RISE, SUPPORT).astype(xp.int32)
    top = feet[:, 2] + p.lift_height
    seg_end = _with_z(xp, feet, top)
    q, _ = _ik(xp, feet, p.foot_orientation)
    return GaitState(
        feet=feet,
        segment=segment,
        seg_end=seg_end.astype(dtype),
        swing_tripod=swing_tripod,
        q_goal=q.reshape(spec.NUM_JOINTS).astype(dtype),
        stride=xp.asarray(0, dtype=xp.int32),
        step=xp.asarray(0, dtype=xp.int32),
    )


def target_heights(p: GaitArrays, s: GaitState) -> Any:
    """Foot targets of ``s`` above the nominal support plane [m], (..., 6).

    The swing phase the next :func:`step` sees: a feature of :mod:`hantr_rl.thresholds`.
    """
    return s.feet[..., 2] - p.footprints[..., 2]


def leg_errors(xp: Any, present_ticks: Any, goal_ticks: Any, dtype: Any) -> Any:
    """Mean absolute regulating error ``|goal - present|`` per leg [ticks], (..., 24) -> (..., 6).

    Summed in ``spec.STRIKE_READ_ORDER`` (Femur first), the order the runtime reads the joints.
    """
    err = xp.abs(xp.asarray(goal_ticks, dtype=dtype) - xp.asarray(present_ticks, dtype=dtype))
    err = err.reshape(err.shape[:-1] + (spec.NUM_LEGS, spec.JOINTS_PER_LEG))
    total = err[..., spec.STRIKE_READ_ORDER[0]]
    for j in spec.STRIKE_READ_ORDER[1:]:
        total = total + err[..., j]
    return total / float(spec.JOINTS_PER_LEG)


def step(
    xp: Any,
    p: GaitArrays,
    s: GaitState,
    present_ticks: Any,
    goal_ticks: Any,
    threshold_ticks: Any = None,
    detected: Any = None,
    walk: GaitPlan | None = None,
) -> tuple[GaitState, Any, dict[str, Any]]:
    """One control period of the gait (pure, branch-free).

    Args:
        xp: array namespace.
        p: gait parameters as arrays.
        s: state after the previous period.
        present_ticks: present positions read from the servos [ticks], (24,), servo ID order.
        goal_ticks: the goals written last period [ticks], (24,).
        threshold_ticks: optional per-leg strike thresholds (6,) [ticks] for this period, e.g.
            from :mod:`hantr_rl.thresholds`; ``None`` uses ``p.threshold_ticks``.
        detected: optional per-leg strike decisions (6,) bool of a learned detector
            (:mod:`hantr_rl.strike_detector`); given, they replace the threshold test (still only
            in segment C, and only in ``adaptive`` mode).
        walk: :func:`plan` of ``p``, if the caller keeps it; ``None`` makes it here.

    Returns:
        ``(state, q_goal, info)``: the new state, joint goals for the next period [rad] (24,),
        and ``info`` with per-leg ``segment`` (6,) int32 after the step, ``swinging`` (6,) (in
        A, B or C when the reading came in), ``in_descent`` (6,) (in C then: the detection
        window), ``descent_phase`` (6,) (fraction of C done then, against its nominal length;
        0 outside C), ``target_height`` (6,) (the foot target then, above the nominal support
        plane [m]), ``strike`` (6,) (detected this period),
        ``error_ticks`` (6,), ``threshold_ticks`` (6,), ``feet`` (6, 3) targets in R0 [m],
        ``ik_ok`` (6,), and the scalars ``stride_switch`` and ``support_moved``.
    """
    dtype = p.footprints.dtype
    legs = xp.arange(spec.NUM_LEGS)
    seg = s.segment
    feet = s.feet
    seg_end = s.seg_end
    w = plan(xp, p) if walk is None else walk
    z_plane = w.z_plane  # (6,) the nominal support plane, R0

    # 1. Strike detection from positional error only, in segment C.
    present = xp.asarray(present_ticks, dtype=dtype)
    error = leg_errors(xp, present, goal_ticks, dtype)
    swinging = (seg == RISE) | (seg == TRAVEL) | (seg == DESCEND)
    in_descent = seg == DESCEND  # the detection window
    threshold = p.threshold_ticks if threshold_ticks is None else threshold_ticks
    threshold = xp.broadcast_to(xp.asarray(threshold, dtype=dtype), (spec.NUM_LEGS,))
    over = (error > threshold) if detected is None else xp.asarray(detected, dtype=bool)
    strike = p.adaptive & in_descent & over
    # Fraction of segment C done, against its nominal length (0 outside C).
    left = xp.sqrt(xp.sum((seg_end - feet) * (seg_end - feet), axis=-1) + _TINY * _TINY)
    descent_phase = xp.where(in_descent, xp.clip(1.0 - left / w.c_len, 0.0, 1.0), 0.0)
    target_height = feet[:, 2] - z_plane  # the target above the nominal support plane
    q_present = ((present - spec.AX12_CENTER_TICK) * spec.AX12_RAD_PER_TICK).reshape(
        spec.NUM_LEGS, spec.JOINTS_PER_LEG
    )
    measured = _kc.leg_dkt(xp, q_present, legs)  # where the feet really are
    to_measured = strike & (p.freeze != FREEZE_COMMANDED)
    feet = xp.where(to_measured[:, None], measured, feet)
    seg = xp.where(strike, JOINED, seg)

    # 2. Stride switch once every swinging leg has joined the support.
    in_swing_tripod = _tripod_mask(xp, s.swing_tripod)
    switch = xp.all(xp.where(in_swing_tripod, seg == JOINED, True))
    swing_tripod = xp.where(switch, 1 - s.swing_tripod, s.swing_tripod).astype(xp.int32)
    starting = switch & _tripod_mask(xp, swing_tripod)
    seg = xp.where(switch, xp.where(starting, RISE, SUPPORT), seg)
    top = xp.maximum(feet[:, 2], z_plane) + p.lift_height
    seg_end = xp.where(starting[:, None], _with_z(xp, feet, top), seg_end)
    # "level": the new support triplet gets the nominal height (thesis 4.2.2).
    leveling = switch & (seg == SUPPORT) & (p.freeze == FREEZE_LEVEL)
    feet = _with_z(xp, feet, xp.where(leveling, z_plane, feet[:, 2]))

    # 3. Support polygon: translate against d, unless a support leg would leave its workspace.
    support = (seg == SUPPORT) | (seg == JOINED)
    # Turning: the polygon also turns by -yaw_rate * period about R0's z axis.
    turned_feet = _turned_cs(xp, feet, w.turn_cos, w.turn_sin)
    candidate = xp.where(support[:, None], turned_feet + w.shift, feet)
    # "restore": support legs also return to the nominal plane, at most restore_speed.
    dz = xp.clip(z_plane - candidate[:, 2], -w.dz_max, w.dz_max)
    restoring = support & (p.freeze == FREEZE_RESTORE)
    candidate = _with_z(xp, candidate, candidate[:, 2] + xp.where(restoring, dz, 0.0 * dz))

    # 4. Swinging legs walk their segment's straight line at foottip_speed. They are exactly
    # the legs outside the support, so step 3's choice does not change where they go.
    moving = ~support
    vec = seg_end - feet
    dist2 = xp.sum(vec * vec, axis=-1)
    dist = xp.sqrt(xp.where(dist2 > _TINY * _TINY, dist2, 1.0))
    reached = ~(dist2 > _TINY * _TINY) | (dist <= w.step_len + _REACH_TOL)
    frac = xp.where(reached, 1.0, w.step_len / dist)
    swung = xp.where(moving[:, None], feet + vec * frac[:, None], feet)
    swung = xp.where((moving & reached)[:, None], seg_end, swung)  # land exactly on the corner
    # B and C end where the plan says (the touchdown point), B at the height A rose to.
    end_b = _with_z(xp, w.end_b, seg_end[:, 2])
    done = moving & reached
    seg_end = xp.where((done & (seg == RISE))[:, None], end_b, seg_end)
    seg_end = xp.where((done & (seg == TRAVEL))[:, None], w.end_c, seg_end)
    nxt = xp.where(seg == RISE, TRAVEL, xp.where(seg == TRAVEL, DESCEND, JOINED))
    seg = xp.where(done, nxt, seg).astype(xp.int32)

    # 5. Joint goals, with the support moved (first row) or held (second) in one IKT call:
    # the support's step is taken only if every support leg solves, and one call of twice the
    # legs costs numpy on the robot little more than one of six (its cost is per operation).
    moved_feet = xp.where(support[:, None], candidate, swung)
    q_both, ok_both = _ik(xp, xp.stack([moved_feet, swung]), p.foot_orientation)
    moved = xp.all(xp.where(support, ok_both[0], True))
    feet = xp.where(moved, moved_feet, swung)
    q = xp.where(moved, q_both[0], q_both[1])
    ok = xp.where(moved, ok_both[0], ok_both[1])
    # A leg without a valid solution keeps its previous goal.
    prev = s.q_goal.reshape(spec.NUM_LEGS, spec.JOINTS_PER_LEG)
    q_goal = xp.where(ok[:, None], q, prev).reshape(spec.NUM_JOINTS).astype(dtype)

    state = GaitState(
        feet=feet.astype(dtype),
        segment=seg,
        seg_end=seg_end.astype(dtype),
        swing_tripod=swing_tripod,
        q_goal=q_goal,
        stride=(s.stride + switch.astype(xp.int32)).astype(xp.int32),
        step=(s.step + 1).astype(xp.int32),
    )
    info = {
        "segment": seg,
        "swinging": swinging,
        "in_descent": in_descent,
        "descent_phase": descent_phase.astype(dtype),
        "target_height": target_height.astype(dtype),
        "strike": strike,
        "error_ticks": error,
        "feet": state.feet,
        "ik_ok": ok,
        "threshold_ticks": threshold,
        "stride_switch": switch,
        "support_moved": moved,
    }
    return state, q_goal, info
