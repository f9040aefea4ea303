"""Safety layer of the robot runtime: every goal that leaves the runtime passes through here.

:class:`SafetyFilter` is the one gate between a controller (policy, gait, pose ramp) and the
bus. Whatever it is given (NaN, inf, values far outside the joint range, wrong dtype), its
output is finite, inside the joint limits and within a per-joint rate limit of the previous
output; :meth:`SafetyFilter.goal_ticks` converts that to AX-12A ticks that are themselves inside
the limits (rounding toward the inside, never across a limit). The default limits are thesis
Table 4 with the Coxa cable limit of +-90 deg (thesis 4.1), from :mod:`hantr_rl.spec`.

:class:`SafetyMonitor` decides, once per control cycle, whether the runtime may run its
controller, must hold the last safe goal, or must stop (ramp to the sit pose, torque off):

* watchdog: a servo whose feedback is older than ``hold_after`` makes the runtime hold; older
  than ``stop_after`` (persistent bus errors, a servo gone) it stops;
* temperature: at ``temperature_warn`` a warning names the servos, at ``temperature_stop`` (below
  the AX-12A's own shutdown at ``spec.AX12_TEMPERATURE_LIMIT``) it stops;
* voltage: below ``voltage_min`` or above ``voltage_max`` it stops;
* IMU (when the runtime has one, :mod:`deploy.imu`): data older than ``imu_hold_after`` make it
  hold, older than ``imu_stop_after`` (the MTi silent or unplugged) stop; a torso tilted more
  than ``max_tilt`` from upright stops, which sits the robot down.

numpy and :mod:`hantr_rl.spec` only: this runs on the robot.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from hantr_rl import spec

TEMPERATURE_WARN_MARGIN: Final = 10.0
"""Warn this far below the servo's temperature limit [deg C]."""
TEMPERATURE_STOP_MARGIN: Final = 5.0
"""Stop this far below the servo's temperature limit, before the firmware cuts torque [deg C]."""
DEFAULT_HOLD_AFTER: Final = 0.25
"""Feedback older than this makes the runtime hold its last safe goal [s]."""
DEFAULT_STOP_AFTER: Final = 1.0
"""Feedback older than this makes the runtime stop: sit, torque off [s]."""
DEFAULT_IMU_HOLD_AFTER: Final = 0.1
"""IMU data older than this make the runtime hold [s]: ten samples at the MTi's factory 100 Hz,
five control cycles at 50 Hz; a policy's gyro must not be older."""
DEFAULT_IMU_STOP_AFTER: Final = DEFAULT_STOP_AFTER
"""IMU data older than this make the runtime stop [s], as the servo watchdog does."""
DEFAULT_MAX_TILT: Final = spec.THESIS_SLOPE_3DOF[0]
"""Torso tilt from upright that sits the robot down [rad]: 37.2 deg, the lower of the two slopes
at which the thesis's robot began to fall (Table 8, 3 DoF; 43.5 deg with 4 DoF)."""
_TICK_EPS: Final = 1e-9  # relative slack so a limit exactly on a tick keeps that tick


def _per_joint(values: np.ndarray | Sequence[float] | float, name: str) -> np.ndarray:
    """Broadcast per-joint (4,), per-servo (24,) or scalar values to (24,) float."""
    a = np.asarray(values, dtype=float)
    if a.ndim == 0:
        return np.full(spec.NUM_JOINTS, float(a))
    if a.shape == (spec.JOINTS_PER_LEG,):
        return np.tile(a, spec.NUM_LEGS)
    if a.shape == (spec.NUM_JOINTS,):
        return a.copy()
    raise ValueError(
        f"{name} must be a scalar, {spec.JOINTS_PER_LEG} per-joint or {spec.NUM_JOINTS}"
        f" per-servo values, got shape {a.shape}"
    )


@dataclass(frozen=True)
class SafetyLimits:
    """Limits the runtime never crosses; all arrays (24,) in servo ID order, SI units.

    Attributes:
        lower: lowest goal per servo [rad]; default Table 4 with the Coxa cable limit.
        upper: highest goal per servo [rad].
        max_rate: largest goal change per second per servo [rad/s]; default the AX-12A's
            no-load speed, so no goal runs ahead of what the servo can follow.
        temperature_warn: warn at or above this temperature [deg C].
        temperature_stop: stop at or above this temperature [deg C].
        voltage_min: stop below this supply voltage [V] (the AX-12A's rated minimum).
        voltage_max: stop above this supply voltage [V] (a charged 3-cell pack).
        hold_after: feedback age that makes the runtime hold [s].
        stop_after: feedback age that makes the runtime stop [s].
        max_tilt: torso tilt from upright beyond which the runtime stops (sits down) [rad].
        imu_hold_after: IMU data age that makes the runtime hold [s].
        imu_stop_after: IMU data age that makes the runtime stop [s].
    """

    lower: np.ndarray = field(default_factory=lambda: _per_joint(spec.JOINT_LOWER_CABLE_SAFE, ""))
    upper: np.ndarray = field(default_factory=lambda: _per_joint(spec.JOINT_UPPER_CABLE_SAFE, ""))
    max_rate: np.ndarray = field(default_factory=lambda: _per_joint(spec.AX12_NO_LOAD_SPEED, ""))
    temperature_warn: float = spec.AX12_TEMPERATURE_LIMIT - TEMPERATURE_WARN_MARGIN
    temperature_stop: float = spec.AX12_TEMPERATURE_LIMIT - TEMPERATURE_STOP_MARGIN
    voltage_min: float = spec.AX12_VOLTAGE_MIN
    voltage_max: float = spec.PACK_MAX_VOLTAGE
    hold_after: float = DEFAULT_HOLD_AFTER
    stop_after: float = DEFAULT_STOP_AFTER
    max_tilt: float = DEFAULT_MAX_TILT
    imu_hold_after: float = DEFAULT_IMU_HOLD_AFTER
    imu_stop_after: float = DEFAULT_IMU_STOP_AFTER

    def __post_init__(self) -> None:
        """Broadcast and validate; raise ValueError saying what to fix."""
        lower = _per_joint(self.lower, "lower")
        upper = _per_joint(self.upper, "upper")
        rate = _per_joint(self.max_rate, "max_rate")
        table_lo = _per_joint(spec.JOINT_LOWER, "")
        table_hi = _per_joint(spec.JOINT_UPPER, "")
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            raise ValueError("joint limits must be finite")
        if np.any(lower > upper):
            bad = np.flatnonzero(lower > upper).tolist()
            raise ValueError(f"lower limit above upper limit for servos {bad}")
        if np.any(lower < table_lo - spec.KINEMATICS_EPS) or np.any(
            upper > table_hi + spec.KINEMATICS_EPS
        ):
            raise ValueError("joint limits must lie inside thesis Table 4 (spec.JOINT_LOWER/UPPER)")
        if np.any(~np.isfinite(rate)) or np.any(rate <= 0):
            raise ValueError("max_rate must be positive and finite [rad/s]")
        if not self.temperature_warn <= self.temperature_stop <= spec.AX12_TEMPERATURE_LIMIT:
            raise ValueError(
                "need temperature_warn <= temperature_stop <= the AX-12A limit"
                f" {spec.AX12_TEMPERATURE_LIMIT} C, got {self.temperature_warn},"
                f" {self.temperature_stop}"
            )
        if not 0 < self.voltage_min < self.voltage_max:
            raise ValueError(
                f"need 0 < voltage_min < voltage_max, got {self.voltage_min}, {self.voltage_max}"
            )
        if not 0 < self.hold_after <= self.stop_after:
            raise ValueError(
                f"need 0 < hold_after <= stop_after, got {self.hold_after}, {self.stop_after}"
            )
        if not 0 < self.max_tilt < math.pi:
            raise ValueError(f"max_tilt must be in (0, pi) [rad], got {self.max_tilt}")
        if not 0 < self.imu_hold_after <= self.imu_stop_after:
            raise ValueError(
                "need 0 < imu_hold_after <= imu_stop_after, got"
                f" {self.imu_hold_after}, {self.imu_stop_after}"
            )
        for name, value in (("lower", lower), ("upper", upper), ("max_rate", rate)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def lower_ticks(self) -> np.ndarray:
        """Lowest goal tick inside ``lower`` per servo, (24,) int64."""
        t = np.ceil(self.lower / spec.AX12_RAD_PER_TICK - _TICK_EPS) + spec.AX12_CENTER_TICK
        return np.clip(t, 0, spec.AX12_TICKS - 1).astype(np.int64)

    @property
    def upper_ticks(self) -> np.ndarray:
        """Highest goal tick inside ``upper`` per servo, (24,) int64."""
        t = np.floor(self.upper / spec.AX12_RAD_PER_TICK + _TICK_EPS) + spec.AX12_CENTER_TICK
        return np.clip(t, 0, spec.AX12_TICKS - 1).astype(np.int64)

    def clip(self, q: np.ndarray) -> np.ndarray:
        """``q`` (24,) [rad] with non-finite entries set to the range's middle, clipped."""
        q = np.asarray(q, dtype=float)
        q = np.where(np.isfinite(q), q, 0.5 * (self.lower + self.upper))
        return np.clip(q, self.lower, self.upper)


def gate_goal(xp: Any, goal: Any, last: Any, lower: Any, upper: Any, max_step: Any) -> Any:
    """The safety filter's rule for one cycle's goals, over an array namespace (pure).

    Non-finite entries hold ``last``; the rest are clipped to ``[lower, upper]``, then to
    ``last +- max_step``. :meth:`SafetyFilter.filter` runs it on the robot, and the simulator
    (``envs.locomotion.Locomotion.control``, with jax.numpy) on every control step of a policy,
    so that a policy trains on the goals the robot will send: a residual policy's Femur and
    Tibia goals outrun the default rate limit in about half of its cycles.

    Args:
        xp: numpy or jax.numpy.
        goal: the controller's goals (..., 24) [rad].
        last: the last safe goals (..., 24) [rad], inside the limits.
        lower: lowest goal per servo (24,) [rad].
        upper: highest goal per servo (24,) [rad].
        max_step: largest change per cycle (24,) [rad]: ``max_rate * period``.

    Returns:
        The safe goals (..., 24) [rad].
    """
    safe = xp.where(xp.isfinite(goal), goal, last)
    safe = xp.clip(safe, lower, upper)
    safe = xp.clip(safe, last - max_step, last + max_step)
    # Belt and braces: the clip above cannot leave the limits while last is inside them,
    # but a last set by hand (tests, a changed limit) must not open a hole.
    return xp.clip(safe, lower, upper)


class SafetyFilter:
    """The single gate every goal passes: finite, inside the limits, rate-limited.

    Call :meth:`reset` with the present joint angles before the first :meth:`filter`; until
    then the filter refuses to produce goals.

    Args:
        limits: the limits to enforce.
        period: the control period [s]; each call moves a goal at most ``max_rate * period``.
    """

    def __init__(self, limits: SafetyLimits | None = None, period: float = 0.02) -> None:
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be positive [s], got {period}")
        self.limits = limits or SafetyLimits()
        self.period = period
        self._step = self.limits.max_rate * period
        self._last: np.ndarray | None = None
        self.clipped = 0
        """Goal entries changed by the filter so far (non-finite, out of range, too fast)."""

    @property
    def last(self) -> np.ndarray:
        """The last safe goal (24,) [rad]; raises before :meth:`reset`."""
        if self._last is None:
            raise RuntimeError("SafetyFilter.reset(present_q) must be called before use")
        return self._last.copy()

    def reset(self, present_q: np.ndarray) -> np.ndarray:
        """Start from the present joint angles (24,) [rad], clipped into the limits."""
        q = np.asarray(present_q, dtype=float)
        if q.shape != (spec.NUM_JOINTS,):
            raise ValueError(f"present_q must have shape ({spec.NUM_JOINTS},), got {q.shape}")
        self._last = self.limits.clip(q)
        return self._last.copy()

    def filter(
        self, goal: np.ndarray | Sequence[float], *, rate_limited: bool = True
    ) -> np.ndarray:
        """Safe goal (24,) [rad] nearest to ``goal`` (24,) [rad].

        Non-finite entries hold the last safe goal; the rest are clipped to the joint limits,
        then to ``last +- max_rate * period``. Because the last safe goal lies inside the limits,
        the second clip keeps the result inside them. ``rate_limited=False`` leaves out the rate
        limit (the runtime's choice for the thesis's gaits, see
        :attr:`deploy.controllers.TripodGaitController.rate_limited`); the limits still hold.

        Raises:
            ValueError: ``goal`` does not have 24 entries (a controller bug, not a value to
                repair).
        """
        last = self.last
        try:
            g = np.asarray(goal, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"goal must be 24 numbers [rad], got {goal!r:.80}") from exc
        if g.shape != (spec.NUM_JOINTS,):
            raise ValueError(f"goal must have {spec.NUM_JOINTS} entries [rad], got {g.size}")
        step = self._step if rate_limited else np.inf
        safe = gate_goal(np, g, last, self.limits.lower, self.limits.upper, step)
        with np.errstate(invalid="ignore"):
            self.clipped += int(np.count_nonzero(~(safe == g)))
        self._last = safe
        return safe.copy()

    def goal_ticks(self, q: np.ndarray | None = None) -> np.ndarray:
        """AX-12A goal ticks (24,) int64 of ``q`` (default: the last safe goal), within limits.

        Rounds to the nearest tick, then clips to the ticks that lie inside the limits, so a
        limit that falls between two ticks is never crossed by rounding.
        """
        q = self.last if q is None else self.limits.clip(q)
        ticks = spec.rad_to_ticks(q)
        return np.clip(ticks, self.limits.lower_ticks, self.limits.upper_ticks)


class Action(enum.IntEnum):
    """What the runtime may do this cycle; larger is more severe."""

    RUN = 0
    HOLD = 1
    STOP = 2


@dataclass(frozen=True)
class Assessment:
    """One cycle's verdict.

    Attributes:
        action: run the controller, hold the last safe goal, or stop.
        reasons: why (empty when running normally); each names the servos concerned.
        warnings: conditions worth logging that do not change the action.
    """

    action: Action
    reasons: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()


def _name(servo: int) -> str:
    leg, joint = spec.leg_joint_of(servo)
    return f"{servo} (leg {leg} {spec.JOINT_NAMES[joint]})"


def describe_servos(ids: Sequence[int] | np.ndarray) -> str:
    """``"3 (leg 0 tibia), 7 (leg 1 tibia)"`` for servo IDs."""
    return ", ".join(_name(int(i)) for i in ids)


class SafetyMonitor:
    """Watchdog, temperature, voltage and IMU checks, once per control cycle.

    Args:
        limits: thresholds (temperature, voltage, feedback and IMU age, tilt).
    """

    def __init__(self, limits: SafetyLimits | None = None) -> None:
        self.limits = limits or SafetyLimits()

    def assess(
        self,
        feedback_age: np.ndarray,
        temperature: np.ndarray,
        voltage: np.ndarray,
        *,
        imu_age: float | None = None,
        tilt: float | None = None,
    ) -> Assessment:
        """Verdict for this cycle.

        Args:
            feedback_age: time since each servo's last good reading (24,) [s]; inf if never.
            temperature: last known temperature per servo (24,) [deg C]; NaN if unknown.
            voltage: last known supply voltage per servo (24,) [V]; NaN if unknown.
            imu_age: age of the last IMU sample [s], inf if none yet; None: no IMU, no check.
            tilt: the torso's tilt from upright in that sample [rad]; None: not known.
        """
        lim = self.limits
        age = np.asarray(feedback_age, dtype=float)
        temp = np.asarray(temperature, dtype=float)
        volt = np.asarray(voltage, dtype=float)
        stop: list[str] = []
        hold: list[str] = []
        warn: list[str] = []
        age = np.where(np.isnan(age), np.inf, age)
        stale_stop = np.flatnonzero(age > lim.stop_after)
        stale_hold = np.flatnonzero(age > lim.hold_after)
        if stale_stop.size:
            stop.append(
                f"no feedback for more than {lim.stop_after:.2f} s from servos "
                f"{describe_servos(stale_stop)}: check cables and power"
            )
        elif stale_hold.size:
            hold.append(
                f"feedback older than {lim.hold_after:.2f} s from {describe_servos(stale_hold)}"
            )
        with np.errstate(invalid="ignore"):
            hot = np.flatnonzero(temp >= lim.temperature_stop)
            warm = np.flatnonzero((temp >= lim.temperature_warn) & (temp < lim.temperature_stop))
            low = np.flatnonzero(volt < lim.voltage_min)
            high = np.flatnonzero(volt > lim.voltage_max)
        if hot.size:
            stop.append(
                f"temperature at or above {lim.temperature_stop:.0f} C on {describe_servos(hot)}:"
                " let the servos cool down"
            )
        if warm.size:
            warn.append(
                f"temperature above {lim.temperature_warn:.0f} C on {describe_servos(warm)}"
            )
        if low.size:
            stop.append(
                f"supply below {lim.voltage_min:.1f} V at servos {describe_servos(low)}:"
                " charge the battery"
            )
        if high.size:
            stop.append(
                f"supply above {lim.voltage_max:.1f} V at servos {describe_servos(high)}:"
                " check the power supply"
            )
        self._imu(imu_age, tilt, stop, hold)
        if stop:
            return Assessment(Action.STOP, tuple(stop + hold), tuple(warn))
        if hold:
            return Assessment(Action.HOLD, tuple(hold), tuple(warn))
        return Assessment(Action.RUN, (), tuple(warn))

    def _imu(
        self, imu_age: float | None, tilt: float | None, stop: list[str], hold: list[str]
    ) -> None:
        """Append the IMU's stop and hold reasons (stale data, tilt beyond the limit)."""
        lim = self.limits
        if imu_age is not None:
            age = math.inf if math.isnan(imu_age) else imu_age
            if age > lim.imu_stop_after:
                stop.append(
                    f"no IMU data for more than {lim.imu_stop_after:.2f} s: check the MTi's"
                    " cable, power and baud rate (--imu-baud)"
                )
            elif age > lim.imu_hold_after:
                hold.append(f"IMU data older than {lim.imu_hold_after:.2f} s")
        # NaN compares false: an unreadable tilt stops as an excessive one does.
        if tilt is not None and not tilt <= lim.max_tilt:
            stop.append(
                f"torso tilted {math.degrees(tilt):.1f} deg from upright, beyond the"
                f" {math.degrees(lim.max_tilt):.1f} deg limit: sitting down"
            )
