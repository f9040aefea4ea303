"""When, within one control cycle, each servo's goal is written and its position read.

The foot-strike signal is the regulating error ``goal - present``, and its size depends on how
long after the goal was written the position is read: the servo's P controller eats the error
away within tens of milliseconds (thesis 4.2.1: the controller "relies on reading real joint
coordinates immediately after writing them down ... before it gets (at least partially)
eliminated"). So the simulator, the calibration of the thresholds and the robot's runtime must
agree on the bus's timing, and a threshold or detector must say which timing it was made for.
This module owns that timing.

A :class:`BusSchedule` gives, for each of the 24 servos, two instants measured from the
*decision*, the moment the controller has its reading and computes the next goals:

- ``write[i]``: when servo ``i``'s new goal takes effect (the end of the instruction packet that
  carries it);
- ``read[i]``: when servo ``i`` samples the Present Position it reports (the end of the READ
  instruction, plus its return delay, or its turn in a BULK_READ).

Both lie in ``[0, period)``; the reading taken at ``read[i]`` is what the controller sees at the
next decision. Times come from the wire model :class:`deploy.protocol.WireTiming` (the same one
``benchmarks/bench_bus.py`` prints and the virtual bus replies by).

Two schedules:

- :func:`thesis_schedule`, the thesis's loop (3.2.3, 4.2.1): the goals are computed first, then
  servo by servo a WRITE of the goal and a READ right after, Femurs first, in slots of about
  2 ms (48 ms for all 24 in a 50 ms loop). The reading shows this cycle's goal about a
  millisecond after it was written.
- :func:`runtime_schedule`, ``hantr-deploy``'s loop: at the cycle start one BULK_READ (or single
  READs) of every servo, the decision, then one SYNC_WRITE of all 24 goals. The reading shows the
  previous cycle's goal most of a period after it was written.

On the simulator's side, :func:`sim_timing` turns a schedule into physics-step indices, and
:func:`goals_in_substep` and :func:`read_weights` are the two stages a control step needs (over
an array namespace ``xp``, numpy or jax.numpy, pure): which goal each servo follows in a physics
step, and the weights that interpolate each servo's position at its read instant.

numpy and :mod:`deploy.protocol` only: the robot imports it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from hantr_rl import spec

from . import protocol as p

FEEDBACK_SPAN: Final = (p.PRESENT_POSITION.address, p.PRESENT_TEMPERATURE.end)
"""Control-table bytes the runtime reads from each servo each cycle: position, speed, load,
voltage, temperature (addresses 36..43), so the watchdog and the thermal check see every
reading."""
FEEDBACK_LENGTH: Final = FEEDBACK_SPAN[1] - FEEDBACK_SPAN[0]
"""Bytes of :data:`FEEDBACK_SPAN` [bytes]."""
GOAL_LENGTH: Final = p.GOAL_POSITION.size
"""Bytes of a goal position [bytes]."""

THESIS_SERVO_SLOT: Final = 0.002
"""Bus time per servo in the thesis's loop [s]: "about 2 ms" each, 48 ms for all 24 (3.2.3)."""
RUNTIME_COMPUTE_TIME: Final = 1e-3
"""The runtime's compute between its reading and its SYNC_WRITE [s]: the gait, the network
and the safety filter take 0.1 to 1.8 ms on the robot's side (``benchmarks/bench_runtime.py``)."""
RUNTIME_TIMING: Final = p.WireTiming(
    baud=p.DEFAULT_BAUD, return_delay=0.0, usb_latency=p.DEFAULT_USB_LATENCY
)
"""The bus as ``hantr-deploy`` programs it: 1 Mbps, Return Delay Time 0, a 1 ms USB latency."""

SCHEDULES: Final = ("runtime", "thesis")
"""Names of the schedules :func:`named` builds."""


def femur_first_order(legs: Sequence[int] = tuple(range(spec.NUM_LEGS))) -> tuple[int, ...]:
    """Servo IDs in the thesis's strike order: every leg's Femur, then Tibia, Trochanter, Coxa."""
    return tuple(spec.servo_id(leg, j) for j in spec.STRIKE_READ_ORDER for leg in legs)


@dataclass(frozen=True)
class BusSchedule:
    """One control cycle's bus timing (see the module docstring).

    Attributes:
        name: ``"thesis"`` or ``"runtime"`` (or a caller's own).
        period: the control period [s].
        order: servo IDs in the order the bus serves them.
        write: when each servo's new goal takes effect, after the decision [s], (24,), servo ID
            order.
        read: when each servo samples the position it reports, after the decision [s], (24,).
    """

    name: str
    period: float
    order: tuple[int, ...]
    write: np.ndarray
    read: np.ndarray

    def __post_init__(self) -> None:
        """Validate on the host, with messages that say what to fix."""
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period must be a positive number of seconds, got {self.period!r}")
        if sorted(self.order) != list(spec.SERVO_IDS):
            raise ValueError(f"order must be a permutation of servo IDs 0..23, got {self.order}")
        for field in ("write", "read"):
            t = np.asarray(getattr(self, field), dtype=float)
            if t.shape != (spec.NUM_JOINTS,):
                raise ValueError(f"{field} must have shape ({spec.NUM_JOINTS},), got {t.shape}")
            if not np.all((t >= 0.0) & (t < self.period)):
                raise ValueError(
                    f"{self.name} schedule: every {field} time must lie in [0, period ="
                    f" {self.period}) s, got {t.min():.4f}..{t.max():.4f} s: the bus needs more"
                    " than one period; lengthen the period or speed up the bus"
                )
            t.setflags(write=False)
            object.__setattr__(self, field, t)

    @property
    def error_age(self) -> np.ndarray:
        """Time from a goal's write to the read whose error reports it [s], (24,)."""
        age = self.read - self.write
        return np.where(age > 0, age, age + self.period)

    @property
    def busy(self) -> float:
        """The latest bus event of the cycle, after the decision [s]."""
        return float(max(self.write.max(), self.read.max()))

    def to_json(self) -> dict[str, Any]:
        """Plain JSON: the bundle's contract names the schedule its thresholds were made for."""
        return {
            "name": self.name,
            "period": self.period,
            "order": list(self.order),
            "write": [float(v) for v in self.write],
            "read": [float(v) for v in self.read],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> BusSchedule:
        """Inverse of :meth:`to_json`; raises ``ValueError`` on a malformed entry."""
        try:
            return cls(
                name=str(data["name"]),
                period=float(data["period"]),
                order=tuple(int(i) for i in data["order"]),
                write=np.asarray(data["write"], dtype=float),
                read=np.asarray(data["read"], dtype=float),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed bus schedule {data!r}: {exc}") from exc

    def delayed(self, extra: float) -> BusSchedule:
        """The same schedule with every position sample ``extra`` seconds later.

        Clipped to the period: adapter or operating-system latency beyond the wire model.
        """
        read = np.clip(self.read + extra, 0.0, np.nextafter(self.period, 0.0))
        return BusSchedule(self.name, self.period, self.order, self.write, read)


def thesis_schedule(
    period: float = spec.CONTROL_PERIOD,
    *,
    slot: float = THESIS_SERVO_SLOT,
    return_delay: float = p.FACTORY_RETURN_DELAY,
    baud: float = p.DEFAULT_BAUD,
    order: Sequence[int] | None = None,
) -> BusSchedule:
    """The thesis's loop: per servo a WRITE of its goal, then a READ, Femurs first (3.2.3, 4.2.1).

    Servo ``k`` of ``order`` owns the slot ``[k slot, (k + 1) slot)``: an answered WRITE of its
    goal (Status Return Level 2, the factory value), then a READ of its position. The goal takes
    effect at the end of the WRITE packet; the servo samples its position as its READ reply
    starts, after its return delay (as in a BULK_READ, below).

    The thesis gives the slot (about 2 ms a servo, 48 ms for all 24) but not its adapter's
    settings. With the servos' factory Return Delay Time (500 us), the slot leaves
    ``(slot - bytes - 2 return delays) / 2`` for each of the two USB turnarounds (0.35 ms at
    1 Mbps), and the position is sampled 1.5 ms after the goal took effect.

    Args:
        period: the control period [s] (the thesis's 50 ms).
        slot: bus time per servo [s].
        return_delay: the servos' Return Delay Time [s].
        baud: bus speed [bit/s].
        order: servo IDs in bus order (default :func:`femur_first_order`).

    Raises:
        ValueError: the slot is shorter than the WRITE and READ bytes and return delays, or 24
            slots do not fit in the period.
    """
    order = femur_first_order() if order is None else tuple(order)
    bare = p.WireTiming(baud=baud, return_delay=return_delay, usb_latency=0.0)
    # Everything but the two USB turnarounds: an answered WRITE, then a READ of the position.
    fixed = bare.write_time(GOAL_LENGTH, reply=True) + bare.read_time(p.PRESENT_POSITION.size)
    if slot <= fixed:
        raise ValueError(
            f"a slot of {slot * 1e3:.2f} ms is not longer than the WRITE and READ bytes and"
            f" return delays ({fixed * 1e3:.2f} ms): use slot > {fixed:.4f} s"
        )
    timing = p.WireTiming(baud=baud, return_delay=return_delay, usb_latency=0.5 * (slot - fixed))
    write_wire = timing.wire_time(p.packet_size(2 + GOAL_LENGTH))  # WRITE: address + data
    # From the goal's effect to the position sample: the WRITE's status reply and turnaround,
    # the READ instruction, the servo's return delay.
    to_read = (
        timing.write_time(GOAL_LENGTH, reply=True)
        - write_wire
        + timing.wire_time(p.packet_size(2))
        + timing.return_delay
    )
    write = np.zeros(spec.NUM_JOINTS)
    read = np.zeros(spec.NUM_JOINTS)
    for k, sid in enumerate(order):
        write[sid] = k * slot + write_wire
        read[sid] = write[sid] + to_read
    return BusSchedule("thesis", float(period), order, write, read)


def runtime_schedule(
    period: float = 1.0 / 50.0,
    *,
    timing: p.WireTiming = RUNTIME_TIMING,
    bulk: bool = True,
    compute: float = RUNTIME_COMPUTE_TIME,
    length: int = FEEDBACK_LENGTH,
) -> BusSchedule:
    """``hantr-deploy``'s loop: read every servo, decide, SYNC_WRITE all goals.

    The reads run at the end of the cycle before a decision (the cycle's start, which is the end
    of the previous one): one BULK_READ whose servos answer in ID order, or 24 single READs in
    :func:`femur_first_order`. The SYNC_WRITE's goals take effect together at its last byte.

    Args:
        period: the control period [s] (50 Hz).
        timing: the wire model.
        bulk: one BULK_READ (the probe's usual answer) or single READs.
        compute: the controller's time between the reading and the write [s].
        length: bytes read from each servo (the runtime reads :data:`FEEDBACK_SPAN`).
    """
    n = spec.NUM_JOINTS
    if bulk:
        order = tuple(spec.SERVO_IDS)
        cmd = timing.wire_time(p.packet_size(1 + 3 * n))
        reply = timing.wire_time(p.packet_size(length))
        # Servo k answers after the k before it; it samples as its own reply starts.
        offsets = np.array(
            [cmd + (k + 1) * timing.return_delay + k * reply for k in range(n)], dtype=float
        )
        total = timing.bulk_read_time([length] * n)
    else:
        order = femur_first_order()
        one = timing.read_time(length)
        cmd = timing.wire_time(p.packet_size(2))
        offsets = np.array([k * one + cmd + timing.return_delay for k in range(n)], dtype=float)
        total = n * one
    sync = timing.sync_write_time(n, GOAL_LENGTH)
    write = np.full(n, compute + sync)
    read = np.zeros(n)
    for k, sid in enumerate(order):
        read[sid] = period - total + offsets[k]
    if compute + sync + total > period:
        raise ValueError(
            f"runtime schedule: reads {total * 1e3:.2f} ms + compute {compute * 1e3:.2f} ms +"
            f" SYNC_WRITE {sync * 1e3:.2f} ms exceed the period {period * 1e3:.2f} ms"
        )
    return BusSchedule("runtime", float(period), order, write, read)


def named(name: str, period: float) -> BusSchedule:
    """The schedule called ``name`` (one of :data:`SCHEDULES`) at ``period`` [s]."""
    if name == "thesis":
        return thesis_schedule(period)
    if name == "runtime":
        return runtime_schedule(period)
    raise ValueError(f"bus schedule must be one of {SCHEDULES}, got {name!r}")


# --------------------------------------------------------------------------------------------
# The simulator's side: physics steps of one control step
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SimTiming:
    """A schedule on the simulator's clock of ``n_substeps`` physics steps of ``sim_dt``.

    Attributes:
        write_substep: (24,) int, the first physics step (0-based) run with the new goal; the
            write time rounded to the nearest step boundary.
        read_position: (24,) float, the read time in physics steps: the reading is the state
            after ``floor`` steps interpolated linearly towards the next one.
    """

    write_substep: np.ndarray
    read_position: np.ndarray


def sim_timing(schedule: BusSchedule, sim_dt: float) -> SimTiming:
    """Physics-step indices of ``schedule`` for steps of ``sim_dt`` [s].

    ``period`` must be a whole number of steps.
    """
    n = schedule.period / sim_dt
    if not (sim_dt > 0 and abs(n - round(n)) < 1e-6):
        raise ValueError(f"the period {schedule.period} s must be a whole multiple of {sim_dt} s")
    write = np.rint(schedule.write / sim_dt).astype(np.int32)
    return SimTiming(
        write_substep=np.minimum(write, round(n) - 1), read_position=schedule.read / sim_dt
    )


def goals_in_substep(xp: Any, write_substep: Any, k: Any, goal: Any, previous: Any) -> Any:
    """The goal each servo follows in physics step ``k``.

    ``goal`` once written, else ``previous``. Shapes broadcast: (..., 24).
    """
    return xp.where(k >= write_substep, goal, previous)


def read_weights(xp: Any, read_position: Any, n_substeps: int) -> Any:
    """Weights of the physics states that give each servo's reading.

    ``w[s]`` weighs the state after ``s = 0..n_substeps`` physics steps; the reading is
    ``sum_s w[s] q_s``, the linear interpolation at ``read_position``. Shape
    (n_substeps + 1, ..., 24), each servo's column summing to 1.
    """
    pos = xp.clip(xp.asarray(read_position), 0.0, float(n_substeps))
    s = xp.arange(n_substeps + 1, dtype=pos.dtype).reshape((-1,) + (1,) * pos.ndim)
    return xp.maximum(1.0 - xp.abs(pos - s), 0.0)
