"""A pseudo-terminal that behaves like HAntR's 24 AX-12A servos (IDs 0..23) on one bus.

Run ``python -m deploy.virtual_bus`` and it prints the pty's device path as the first line of
stdout, then serves until SIGINT or SIGTERM; point :class:`deploy.bus.Bus` (or any Dynamixel
tool) at that path. From Python, ``VirtualBus().start()`` serves from a background thread and
returns the path; ``stop()`` (or the context manager) ends it.

With ``--imu`` it also serves a virtual Xsens MTi-30 on a second pty (its path is the second
line of stdout) at the static attitude of ``--imu-attitude``. From Python, :class:`VirtualMti`
with a :class:`StaticAttitude` or a :class:`ScriptedAttitude` (waypoints) does the same; they
live in :mod:`deploy.virtual_imu` and are re-exported here.

What it models:

* a full control table per servo (EEPROM + RAM, the manual's defaults) with the instructions
  PING, READ, WRITE, REG_WRITE, ACTION, RESET, SYNC_WRITE and, unless disabled, BULK_READ
  (replies chained in list order; a silent servo silences the ones after it);
* status error bits: ANGLE_LIMIT (goal outside CW/CCW limits, goal not taken), RANGE (value out
  of range, read-only or locked register, span outside the table), CHECKSUM (corrupted
  instruction), INSTRUCTION (unknown instruction, bad parameter count, ACTION without
  REG_WRITE), OVERHEATING (temperature above its limit), OVERLOAD, INPUT_VOLTAGE; conditions in
  the Shutdown mask switch torque off;
* Status Return Level (0: PING only, 1: also READ, 2: all) and reply timing: each reply leaves
  after the instruction's wire time, the servo's return delay (register x 2 us), the reply's wire
  time at the bus baud, plus a USB adapter latency (default 1 ms), the model of
  :class:`deploy.protocol.WireTiming`; a servo whose Baud Rate register does not match the bus
  hears nothing; servos sharing an ID answer together and garble each other (bitwise AND);
  the line is half duplex, so a packet that arrives while earlier bytes still occupy the wire
  (a SYNC_WRITE's, a BULK_READ's replies) starts after them;
* fault injection (:class:`FaultConfig`, from Python or the CLI): per-reply probabilities of a
  corrupted checksum, a dropped reply and a late reply; missing IDs; forced overheating or
  overload on chosen IDs.

Servo physics are pluggable through :class:`ServoBackend`: ``step(dt)``, goals, presents and
torque enable, in SI units (rad, rad/s), one index per physical servo (0..23, the servo's ID at
power-on, joint ``leg_joint_of(index)``). The built-in :class:`KinematicBackend` moves each
position toward its goal at the moving speed (the no-load speed when 0) in real time and lets
the temperature drift slowly. A MuJoCo backend for the HAntR model is not part of this module:
implement :class:`ServoBackend` over the simulator and pass it as ``VirtualBus(backend=...)``.
``step`` is called lazily, before each instruction is served, with the wall time elapsed since
the last call, which may be long; subdivide it as the integrator needs.

Not modelled: wheel mode motion (CW = CCW = 0 turns the angle check off, the position holds),
compliance and punch (stored, no effect), the alarm LED blinking, and EEPROM wear. Standard
library, numpy, :mod:`hantr_rl.spec` and :mod:`hantr_rl.atomic` only. With ``record_timing``
it records when each servo sampled and took its goals (:class:`TimingRecord`).
"""

from __future__ import annotations

import abc
import argparse
import dataclasses
import heapq
import math
import os
import random
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from hantr_rl import spec
from hantr_rl.atomic import atomic_path

from . import protocol as p
from .pty_device import PtyDevice
from .virtual_imu import ScriptedAttitude as ScriptedAttitude
from .virtual_imu import StaticAttitude, VirtualMti

FIRMWARE_VERSION = 24
"""Value of the Firmware Version register; the manual gives none, so this one is arbitrary."""
BAUD_TOLERANCE = 0.03
"""Relative baud mismatch a UART still decodes; beyond it a servo hears noise [-]."""
AngleLimits = Literal["factory", "table4", "cable_safe"]


# --------------------------------------------------------------------------------------------
# Servo physics
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PresentState:
    """What a servo senses, in SI units.

    Attributes:
        position: joint angle [rad], 0 at tick 512.
        velocity: angular velocity [rad/s], positive toward higher ticks (CCW).
        load: torque as a signed fraction of the maximum torque [-1..1], positive CCW.
        temperature: internal temperature [deg C].
        voltage: supply voltage [V].
    """

    position: float
    velocity: float
    load: float
    temperature: float
    voltage: float


class ServoBackend(abc.ABC):
    """Physics behind the virtual servos: one index per physical servo, SI units."""

    lag: float = 0.0
    """Wall time the physics did not simulate (a starved CPU) [s]: the physics' clock is the
    wall clock less this; a backend that always keeps up leaves it 0."""

    @property
    @abc.abstractmethod
    def num_servos(self) -> int:
        """How many servos the backend simulates."""

    @abc.abstractmethod
    def step(self, dt: float) -> None:
        """Advance the physics by ``dt`` seconds of wall time (may be long: subdivide)."""

    @abc.abstractmethod
    def set_goal(self, index: int, position: float, speed: float) -> None:
        """Command servo ``index`` to ``position`` [rad] at up to ``speed`` [rad/s]."""

    @abc.abstractmethod
    def goal(self, index: int) -> float:
        """The commanded position of servo ``index`` [rad]."""

    @abc.abstractmethod
    def set_torque_enable(self, index: int, enabled: bool) -> None:
        """Switch servo ``index``'s motor on (holds and tracks the goal) or off (free)."""

    @abc.abstractmethod
    def torque_enabled(self, index: int) -> bool:
        """Whether servo ``index``'s motor is on."""

    @abc.abstractmethod
    def present(self, index: int) -> PresentState:
        """What servo ``index`` senses now."""

    @abc.abstractmethod
    def set_present_position(self, index: int, position: float) -> None:
        """Move servo ``index`` to ``position`` [rad] instantly (initial pose, tests)."""


class KinematicBackend(ServoBackend):
    """Servos without inertia or load: each position slews toward its goal at its speed.

    Args:
        num_servos: how many servos.
        initial_position: starting angle of every servo [rad].
        ambient: temperature of a cold servo [deg C].
        heating: temperature rise a servo settles at with torque on [deg C]; 30 puts it near the
            thesis's 55 C after an hour of treading.
        thermal_time_constant: first-order time constant of the temperature [s].
        voltage: supply voltage [V].
    """

    def __init__(
        self,
        num_servos: int = spec.NUM_JOINTS,
        *,
        initial_position: float = 0.0,
        ambient: float = 25.0,
        heating: float = 30.0,
        thermal_time_constant: float = 600.0,
        voltage: float = spec.AX12_VOLTAGE_MAX,
    ) -> None:
        self._n = num_servos
        self._pos = np.full(num_servos, float(initial_position))
        self._vel = np.zeros(num_servos)
        self._goal = self._pos.copy()
        self._speed = np.full(num_servos, spec.AX12_NO_LOAD_SPEED)
        self._torque = np.zeros(num_servos, dtype=bool)
        self._temp = np.full(num_servos, float(ambient))
        self.ambient = ambient
        self.heating = heating
        self.thermal_time_constant = thermal_time_constant
        self.voltage = voltage

    @property
    def num_servos(self) -> int:
        """How many servos the backend simulates."""
        return self._n

    def step(self, dt: float) -> None:
        """Slew every powered servo toward its goal and relax temperatures, over ``dt`` [s]."""
        if dt <= 0:
            return
        reach = self._speed * dt
        delta = np.where(self._torque, np.clip(self._goal - self._pos, -reach, reach), 0.0)
        self._pos += delta
        self._vel = delta / dt
        target = self.ambient + self.heating * self._torque
        self._temp += (target - self._temp) * (1.0 - math.exp(-dt / self.thermal_time_constant))

    def set_goal(self, index: int, position: float, speed: float) -> None:
        """Command ``position`` [rad] at up to ``speed`` [rad/s]."""
        self._goal[index] = position
        self._speed[index] = speed

    def goal(self, index: int) -> float:
        """Commanded position [rad]."""
        return float(self._goal[index])

    def set_torque_enable(self, index: int, enabled: bool) -> None:
        """Motor on or off; off, the servo stays where it is (no gravity here)."""
        self._torque[index] = enabled
        if not enabled:
            self._vel[index] = 0.0

    def torque_enabled(self, index: int) -> bool:
        """Whether the motor is on."""
        return bool(self._torque[index])

    def present(self, index: int) -> PresentState:
        """Position, velocity, zero load, temperature and supply voltage of servo ``index``."""
        return PresentState(
            position=float(self._pos[index]),
            velocity=float(self._vel[index]),
            load=0.0,
            temperature=float(self._temp[index]),
            voltage=self.voltage,
        )

    def set_present_position(self, index: int, position: float) -> None:
        """Teleport servo ``index`` to ``position`` [rad]."""
        self._pos[index] = position
        self._vel[index] = 0.0


# --------------------------------------------------------------------------------------------
# Faults
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FaultConfig:
    """Faults to inject; probabilities apply to each status packet independently.

    Attributes:
        corrupt_checksum: probability that a reply's checksum byte is wrong.
        drop_reply: probability that a reply is never sent.
        late_reply: probability that a reply is sent ``late_by`` seconds late.
        late_by: extra delay of a late reply [s]; longer than the host's timeout by default.
        missing_ids: IDs of servos that are absent (hear nothing, say nothing).
        overheating_ids: IDs whose temperature reads above the limit.
        overload_ids: IDs that report an overload.
        seed: reseed the fault-injection random numbers when these faults are set, so a test
            gets the same sequence of faulty replies every run.
        max_faults: inject at most this many reply faults (drops, corruptions, delays) after
            these faults are set, then answer cleanly: a transient glitch, e.g. exactly one
            late reply. ``None``: no limit.
    """

    corrupt_checksum: float = 0.0
    drop_reply: float = 0.0
    late_reply: float = 0.0
    late_by: float = 0.050
    missing_ids: frozenset[int] = frozenset()
    overheating_ids: frozenset[int] = frozenset()
    overload_ids: frozenset[int] = frozenset()
    seed: int | None = None
    max_faults: int | None = None

    def __post_init__(self) -> None:
        for name in ("corrupt_checksum", "drop_reply", "late_reply"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} is a probability in 0..1, got {value}")
        if self.late_by < 0:
            raise ValueError(f"late_by must be >= 0 seconds, got {self.late_by}")
        if self.max_faults is not None and self.max_faults < 0:
            raise ValueError(f"max_faults must be >= 0 or None, got {self.max_faults}")
        for name in ("missing_ids", "overheating_ids", "overload_ids"):
            object.__setattr__(self, name, frozenset(getattr(self, name)))


# --------------------------------------------------------------------------------------------
# One servo's firmware
# --------------------------------------------------------------------------------------------
_PRESENT_SPAN = (p.PRESENT_POSITION.address, p.MOVING.end)


class VirtualServo:
    """Control table and instruction handling of one AX-12A.

    Args:
        index: the servo's index in the backend (its ID at power-on).
        backend: the physics.
        angle_limits: (CW, CCW) limits [ticks] programmed at power-on, None for the factory's.
    """

    def __init__(
        self, index: int, backend: ServoBackend, angle_limits: tuple[int, int] | None = None
    ) -> None:
        self.index = index
        self.backend = backend
        self.table = bytearray(p.CONTROL_TABLE_SIZE)
        self.pending_write: tuple[int, bytes] | None = None
        self.forced = p.NO_ERROR
        self._factory_table()
        self._set(p.ID, index)
        if angle_limits is not None:
            self._set(p.CW_ANGLE_LIMIT, angle_limits[0])
            self._set(p.CCW_ANGLE_LIMIT, angle_limits[1])
        self._power_on()

    # -- table access --------------------------------------------------------------------------
    def get(self, reg: p.Register) -> int:
        """Register value as stored."""
        return reg.decode(bytes(self.table[reg.address : reg.end]))

    def _set(self, reg: p.Register, value: int) -> None:
        self.table[reg.address : reg.end] = value.to_bytes(reg.size, "little")

    def poke(self, reg: p.Register, value: int) -> None:
        """Store ``value`` without any check or side effect except on the backend's goals."""
        self._set(reg, value)
        self._sync_backend()

    @property
    def servo_id(self) -> int:
        """Current ID register."""
        return self.table[p.ID.address]

    @property
    def status_return_level(self) -> int:
        """Current Status Return Level."""
        return self.table[p.STATUS_RETURN_LEVEL.address]

    @property
    def return_delay(self) -> float:
        """Current return delay [s]."""
        return p.return_delay_from_register(self.table[p.RETURN_DELAY_TIME.address])

    def hears(self, bus_baud: float) -> bool:
        """Whether a UART at this servo's baud decodes a bus running at ``bus_baud``."""
        own = p.baud_from_register(self.table[p.BAUD_RATE.address])
        return abs(own - bus_baud) <= BAUD_TOLERANCE * bus_baud

    def _factory_table(self) -> None:
        self.table[:] = bytes(p.CONTROL_TABLE_SIZE)
        for reg in p.REGISTERS:
            if reg.default is not None:
                self._set(reg, reg.default)
        self._set(p.FIRMWARE_VERSION, FIRMWARE_VERSION)

    def _power_on(self) -> None:
        # RAM after power-on: the goal is where the servo already is (so enabling torque does not
        # jump), no speed control, the torque limit copied from Max Torque, torque off.
        self.backend.set_torque_enable(self.index, False)
        self._refresh()
        self._set(p.GOAL_POSITION, self.get(p.PRESENT_POSITION))
        self._set(p.MOVING_SPEED, 0)
        self._set(p.TORQUE_LIMIT, self.get(p.MAX_TORQUE))
        self._sync_backend()

    def factory_reset(self) -> None:
        """RESET: the factory control table, ID 1 included; torque off."""
        self._factory_table()
        self.pending_write = None
        self._power_on()

    # -- state -----------------------------------------------------------------------------------
    def _sync_backend(self) -> None:
        goal = float(spec.ticks_to_rad(self.get(p.GOAL_POSITION)))
        units = self.get(p.MOVING_SPEED)
        speed = spec.AX12_NO_LOAD_SPEED
        if units:
            speed = min(units * spec.AX12_SPEED_UNIT, spec.AX12_NO_LOAD_SPEED)
        self.backend.set_goal(self.index, goal, speed)
        self.backend.set_torque_enable(self.index, bool(self.table[p.TORQUE_ENABLE.address]))

    def _refresh(self) -> None:
        state = self.backend.present(self.index)
        temperature = state.temperature
        if p.StatusError.OVERHEATING in self.forced:
            temperature = max(temperature, self.get(p.TEMPERATURE_LIMIT) + 5)
        position = int(spec.rad_to_ticks(state.position))
        self._set(p.PRESENT_POSITION, position)
        self._set(p.PRESENT_SPEED, p.register_from_speed(state.velocity))
        self._set(p.PRESENT_LOAD, p.register_from_load(state.load))
        self._set(p.PRESENT_VOLTAGE, p.register_from_voltage(state.voltage))
        self._set(p.PRESENT_TEMPERATURE, min(max(round(temperature), 0), 0xFF))
        torque = self.backend.torque_enabled(self.index)
        self._set(p.MOVING, int(torque and position != self.get(p.GOAL_POSITION)))

    def conditions(self) -> p.StatusError:
        """Refresh the present registers and return the standing error conditions.

        Conditions listed in the Shutdown register switch the torque off, as the firmware does.
        """
        self._refresh()
        flags = p.NO_ERROR
        voltage = self.get(p.PRESENT_VOLTAGE)
        if not self.get(p.MIN_VOLTAGE_LIMIT) <= voltage <= self.get(p.MAX_VOLTAGE_LIMIT):
            flags |= p.StatusError.INPUT_VOLTAGE
        if self.get(p.PRESENT_TEMPERATURE) > self.get(p.TEMPERATURE_LIMIT):
            flags |= p.StatusError.OVERHEATING
        load = self.get(p.PRESENT_LOAD) & p.SIGNED_MAGNITUDE
        torque_on = self.backend.torque_enabled(self.index)
        if p.StatusError.OVERLOAD in self.forced or (torque_on and load > self.get(p.TORQUE_LIMIT)):
            flags |= p.StatusError.OVERLOAD
        if flags & self.get(p.SHUTDOWN) and self.table[p.TORQUE_ENABLE.address]:
            self._set(p.TORQUE_ENABLE, 0)
            self.backend.set_torque_enable(self.index, False)
        return flags

    # -- instructions ----------------------------------------------------------------------------
    def check_write(self, address: int, data: bytes) -> p.StatusError:
        """Error a WRITE of ``data`` at ``address`` would raise, or NO_ERROR."""
        try:
            p.check_span(address, len(data))
        except ValueError:
            return p.StatusError.RANGE
        staged = bytearray(self.table)
        staged[address : address + len(data)] = data
        locked = bool(self.table[p.LOCK.address])
        for reg in p.registers_in(address, len(data)):
            value = reg.decode(bytes(staged[reg.address : reg.end]))
            if not reg.writable or (locked and (reg.area is p.Area.EEPROM or reg is p.LOCK)):
                return p.StatusError.RANGE
            if not reg.minimum <= value <= reg.maximum:
                return p.StatusError.RANGE
        if p.GOAL_POSITION in p.registers_in(address, len(data)):
            goal, cw, ccw = (
                r.decode(bytes(staged[r.address : r.end]))
                for r in (p.GOAL_POSITION, p.CW_ANGLE_LIMIT, p.CCW_ANGLE_LIMIT)
            )
            # CW = CCW = 0 is wheel mode: no angle limits apply.
            if (cw or ccw) and not cw <= goal <= ccw:
                return p.StatusError.ANGLE_LIMIT
        return p.NO_ERROR

    def apply_write(self, address: int, data: bytes) -> None:
        """Store a checked WRITE and pass goals and torque enable to the backend."""
        self.table[address : address + len(data)] = data
        self._sync_backend()

    def write(self, address: int, data: bytes) -> p.StatusError:
        """WRITE: store ``data`` if valid (all or nothing); return the instruction's error."""
        error = self.check_write(address, data)
        if not error:
            self.apply_write(address, data)
        return error

    def read(self, address: int, length: int) -> tuple[p.StatusError, bytes]:
        """READ: ``length`` bytes from ``address``, or RANGE and no data."""
        try:
            p.check_span(address, length)
        except ValueError:
            return p.StatusError.RANGE, b""
        return p.NO_ERROR, bytes(self.table[address : address + length])

    def execute(self, instruction: int, params: bytes) -> tuple[p.StatusError, bytes]:
        """Run a unicast or broadcast instruction addressed to this servo (not SYNC/BULK).

        Returns:
            The instruction's own error bits and the reply's parameters.
        """
        inst = instruction
        if inst == p.Instruction.PING:
            return p.NO_ERROR, b""
        if inst == p.Instruction.READ:
            if len(params) != 2:
                return p.StatusError.INSTRUCTION, b""
            return self.read(params[0], params[1])
        if inst in (p.Instruction.WRITE, p.Instruction.REG_WRITE):
            if len(params) < 2:
                return p.StatusError.INSTRUCTION, b""
            address, data = params[0], bytes(params[1:])
            if inst == p.Instruction.WRITE:
                return self.write(address, data), b""
            error = self.check_write(address, data)
            if not error:
                self.pending_write = (address, data)
                self._set(p.REGISTERED, 1)
            return error, b""
        if inst == p.Instruction.ACTION:
            if self.pending_write is None:
                return p.StatusError.INSTRUCTION, b""
            self.apply_write(*self.pending_write)
            self.pending_write = None
            self._set(p.REGISTERED, 0)
            return p.NO_ERROR, b""
        if inst == p.Instruction.RESET:
            self.factory_reset()
            return p.NO_ERROR, b""
        return p.StatusError.INSTRUCTION, b""

    def answers(self, instruction: int, level: int | None = None) -> bool:
        """Whether Status Return Level (now, or ``level``) lets the servo answer ``instruction``."""
        level = self.status_return_level if level is None else level
        if instruction == p.Instruction.PING:
            return True
        if instruction in (p.Instruction.READ, p.Instruction.BULK_READ):
            return level >= 1
        return level >= 2


# --------------------------------------------------------------------------------------------
# The bus
# --------------------------------------------------------------------------------------------
@dataclass
class VirtualBusStats:
    """What the virtual bus did.

    Attributes:
        instructions: valid instruction packets received.
        bad_instructions: instruction packets with a wrong checksum.
        replies: status packets sent.
        dropped: replies suppressed by fault injection.
        corrupted: replies sent with a wrong checksum by fault injection.
        late: replies delayed by fault injection.
        collisions: unicast instructions answered by more than one servo.
        overflowed: reply bytes lost because nobody read the pty.
        by_instruction: valid instruction packets by instruction name.
        worst_lateness: longest a reply left after its modelled time [s]: the host's scheduling
            jitter, which the model does not include.
    """

    instructions: int = 0
    bad_instructions: int = 0
    replies: int = 0
    dropped: int = 0
    corrupted: int = 0
    late: int = 0
    collisions: int = 0
    overflowed: int = 0
    by_instruction: Counter[str] = field(default_factory=Counter)
    worst_lateness: float = 0.0


class TimingRecord:
    """When the virtual servos really sampled their positions and took their goals.

    The truth a servo identification's read delay is measured against (``python -m
    envs.virtual_robot --timing-log``, :func:`envs.replay.measured_read_delay`): the wire model,
    the added ``read_latency`` and the operating system's delivery of the pty's bytes, as they
    happened. Instants are on the physics' clock: ``time.monotonic()`` (the runtime's clock,
    when both run on one machine) less the backend's :attr:`ServoBackend.lag`.

    Attributes:
        reads: one row per BULK_READ of Present Position: the instant servo ``i`` (its index,
            0..23) sampled, NaN for a servo that did not (R, 24) [s].
        writes: instants SYNC_WRITEs of Goal Position took effect (W,) [s].
    """

    def __init__(self, num_servos: int = spec.NUM_JOINTS) -> None:
        self.num_servos = num_servos
        self.reads: list[np.ndarray] = []
        self.writes: list[float] = []

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write ``reads`` and ``writes`` as an ``.npz`` archive, atomically."""
        reads = np.array(self.reads).reshape(-1, self.num_servos)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, reads=reads, writes=np.array(self.writes, dtype=float))


def load_timing_record(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(reads (R, N), writes (W,))`` [s] of a :meth:`TimingRecord.save` archive."""
    with np.load(path) as z:
        return z["reads"], z["writes"]


def angle_limit_ticks(kind: AngleLimits, index: int) -> tuple[int, int] | None:
    """CW/CCW limits [ticks] of servo ``index`` for a limit preset, None for the factory's.

    ``table4`` programs the joint limits of thesis Table 4, ``cable_safe`` those with the Coxa
    cable limit; both assume the servo's angle equals the joint angle.
    """
    if kind == "factory":
        return None
    _, joint = spec.leg_joint_of(index)
    if kind == "table4":
        lower, upper = spec.JOINT_LOWER[joint], spec.JOINT_UPPER[joint]
    elif kind == "cable_safe":
        lower, upper = spec.JOINT_LOWER_CABLE_SAFE[joint], spec.JOINT_UPPER_CABLE_SAFE[joint]
    else:
        raise ValueError(f"angle limits must be factory, table4 or cable_safe, got {kind!r}")
    return int(spec.rad_to_ticks(lower)), int(spec.rad_to_ticks(upper))


class VirtualBus(PtyDevice):
    """24 virtual AX-12A servos behind a pseudo-terminal.

    Args:
        backend: servo physics; a :class:`KinematicBackend` by default.
        bulk_read: answer BULK_READ (False: stay silent, as AX firmware may).
        baud: the bus speed the host uses [bit/s]; servos with another Baud Rate hear nothing.
        usb_latency: modelled adapter turnaround added to every reply [s].
        faults: faults to inject.
        angle_limits: CW/CCW limits at power-on: ``factory`` (0..1023), ``table4`` or
            ``cable_safe`` (the joint limits, see :func:`angle_limit_ticks`).
        seed: seed of the fault-injection random numbers.
        read_latency: how long after a READ or BULK_READ arrives the servos sample their
            present values [s] (their replies come that much later): a servo or adapter slower
            than the wire model, as the servo identification's hidden truth (``python -m
            envs.virtual_robot --read-latency-ms``). The simulation runs ahead to the sample;
            the host cannot write before the replies, so no write lands in the past.
        record_timing: keep a :class:`TimingRecord` in :attr:`timing` (it grows by a row a
            read: for measurements of minutes, not for serving for days).
    """

    def __init__(
        self,
        *,
        backend: ServoBackend | None = None,
        bulk_read: bool = True,
        baud: float = p.DEFAULT_BAUD,
        usb_latency: float = p.DEFAULT_USB_LATENCY,
        faults: FaultConfig | None = None,
        angle_limits: AngleLimits = "factory",
        seed: int | None = None,
        read_latency: float = 0.0,
        record_timing: bool = False,
    ) -> None:
        super().__init__("virtual-bus")
        if not (math.isfinite(read_latency) and read_latency >= 0):
            raise ValueError(f"read_latency must be >= 0 seconds, got {read_latency!r}")
        self.read_latency = read_latency
        self.bulk_read = bulk_read
        self.baud = baud
        self.usb_latency = usb_latency
        self.stats = VirtualBusStats()
        self.timing: TimingRecord | None = TimingRecord() if record_timing else None
        self.lock = threading.RLock()
        self._rng = random.Random(seed)
        self._faults = faults or FaultConfig()
        self._faults_left = self._faults.max_faults
        if self._faults.seed is not None:
            self._rng.seed(self._faults.seed)
        self._angle_limits: AngleLimits = angle_limits
        self._backend = backend or KinematicBackend()
        self.servos: list[VirtualServo] = []
        self._build_servos()
        self._parser = p.PacketParser(
            status=False, max_params=p.MAX_INSTRUCTION_PACKET_SIZE - p.PACKET_OVERHEAD
        )
        self._outbox: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self._last_step = time.monotonic()
        self._line_free = 0.0

    # -- configuration -------------------------------------------------------------------------
    @property
    def backend(self) -> ServoBackend:
        """The servo physics."""
        return self._backend

    @property
    def faults(self) -> FaultConfig:
        """Faults being injected."""
        return self._faults

    @faults.setter
    def faults(self, faults: FaultConfig) -> None:
        with self.lock:
            self._faults = faults
            self._faults_left = faults.max_faults
            if faults.seed is not None:
                self._rng.seed(faults.seed)
            self._apply_forced()

    def set_faults(self, **changes: Any) -> FaultConfig:
        """Change some fields of :attr:`faults` (e.g. ``missing_ids={3}``); return the result."""
        self.faults = dataclasses.replace(self._faults, **changes)
        return self._faults

    def reinitialize(
        self, *, backend: ServoBackend | None = None, angle_limits: AngleLimits | None = None
    ) -> None:
        """Power-cycle into a fresh robot: factory tables with IDs 0..23, no faults.

        Args:
            backend: new physics; by default a fresh :class:`KinematicBackend` if the current
                backend is one, else the current backend (its state is kept).
            angle_limits: new limit preset, or keep the current one.
        """
        with self.lock:
            if backend is not None:
                self._backend = backend
            elif type(self._backend) is KinematicBackend:
                self._backend = KinematicBackend()
            if angle_limits is not None:
                self._angle_limits = angle_limits
            self._faults = FaultConfig()
            self._faults_left = None
            self._outbox.clear()
            self._parser.clear()
            self._build_servos()
            self.stats = VirtualBusStats()

    def _build_servos(self) -> None:
        n = self._backend.num_servos
        if n > spec.NUM_JOINTS and self._angle_limits != "factory":
            raise ValueError(f"joint angle limits exist for {spec.NUM_JOINTS} servos, not {n}")
        self.servos = [
            VirtualServo(i, self._backend, angle_limit_ticks(self._angle_limits, i))
            for i in range(n)
        ]
        self._last_step = time.monotonic()
        self._apply_forced()

    def _apply_forced(self) -> None:
        for servo in self.servos:
            forced = p.NO_ERROR
            if servo.servo_id in self._faults.overheating_ids:
                forced |= p.StatusError.OVERHEATING
            if servo.servo_id in self._faults.overload_ids:
                forced |= p.StatusError.OVERLOAD
            servo.forced = forced

    def servo(self, servo_id: int) -> VirtualServo:
        """The (first) servo whose ID register is ``servo_id``."""
        for servo in self.servos:
            if servo.servo_id == servo_id:
                return servo
        raise KeyError(f"no virtual servo has ID {servo_id}")

    def peek(self, servo_id: int, reg: p.Register) -> int:
        """A register of a servo as the servo sees it now (present values refreshed)."""
        with self.lock:
            self._advance(time.monotonic())
            servo = self.servo(servo_id)
            servo.conditions()
            return servo.get(reg)

    def poke(self, servo_id: int, reg: p.Register, value: int) -> None:
        """Set a register of a servo behind the host's back (no checks)."""
        with self.lock:
            self.servo(servo_id).poke(reg, value)

    # -- the device on its pty (deploy.pty_device) -------------------------------------------
    def _serve_wait(self) -> float:
        with self.lock:
            due = self._outbox[0][0] if self._outbox else None
        return 0.25 if due is None else max(0.0, due - time.monotonic())

    def _serve_bytes(self, data: bytes) -> None:
        self.receive(data, time.monotonic())

    def _serve_due(self, master: int) -> None:
        self._flush_due(master)

    def __enter__(self) -> VirtualBus:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the wire ----------------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> None:
        """Handle bytes from the host that arrived at monotonic time ``now`` [s]."""
        with self.lock:
            self._advance(now)
            for frame in self._parser.feed(data):
                # Half duplex: a packet sent while the line still carries an earlier one (or its
                # replies) goes out after it, as the adapter's buffer drains.
                start = max(now, self._line_free)
                if isinstance(frame, p.BadChecksum):
                    self.stats.bad_instructions += 1
                    self._line_free = self._on_bad_checksum(frame, start)
                else:
                    self.stats.instructions += 1
                    name = _instruction_name(frame.code)
                    self.stats.by_instruction[name] += 1
                    self._line_free = self._on_packet(frame, start)

    def _advance(self, now: float) -> None:
        dt = now - self._last_step
        if dt > 0:
            self._backend.step(dt)
            self._last_step = now

    def _listening(self, servo_id: int | None = None) -> list[VirtualServo]:
        out = []
        for servo in self.servos:
            if servo.servo_id in self._faults.missing_ids or not servo.hears(self.baud):
                continue
            if servo_id in (None, p.BROADCAST_ID) or servo.servo_id == servo_id:
                out.append(servo)
        return out

    def _on_bad_checksum(self, frame: p.BadChecksum, start: float) -> float:
        replies = []
        for servo in self._listening(frame.servo_id):
            if frame.servo_id != p.BROADCAST_ID and servo.status_return_level >= 1:
                flags = servo.conditions() | p.StatusError.CHECKSUM
                replies.append((servo, p.status_packet(servo.servo_id, flags)))
        return self._schedule_parallel(replies, len(frame.raw), start)

    def _on_packet(self, packet: p.Packet, start: float) -> float:
        """Serve one instruction sent at ``start``; return when the line is free again [s]."""
        inst, params, target = packet.code, packet.params, packet.servo_id
        tx_bytes = len(packet.encode())
        if inst == p.Instruction.SYNC_WRITE:
            end = start + self._timing(0.0).wire_time(tx_bytes)
            if target == p.BROADCAST_ID:
                # The goals take effect at the packet's last byte, as deploy.schedule models.
                self._advance(end)
                self._sync_write(params)
                if self.timing is not None and params[:1] == bytes((p.GOAL_POSITION.address,)):
                    self.timing.writes.append(end - self._backend.lag)
            return end
        if inst == p.Instruction.BULK_READ:
            if target == p.BROADCAST_ID and self.bulk_read:
                start = self._sample_late(start)
                return self._bulk_read(params, tx_bytes, start)
            return start + self._timing(0.0).wire_time(tx_bytes)
        if inst == p.Instruction.READ:
            start = self._sample_late(start)
        replies = []
        for servo in self._listening(target):
            reply_id, level = servo.servo_id, servo.status_return_level  # before a RESET
            # Refresh first: a READ returns the present values as of its arrival, and standing
            # conditions are reported whatever the instruction.
            standing = servo.conditions()
            error, data = servo.execute(inst, params)
            if target != p.BROADCAST_ID and servo.answers(inst, level):
                replies.append((servo, p.status_packet(reply_id, standing | error, data)))
        return self._schedule_parallel(replies, tx_bytes, start)

    def _sample_late(self, start: float) -> float:
        """Run the simulation ``read_latency`` past ``start``; the read is served from there."""
        if self.read_latency > 0:
            start += self.read_latency
            self._advance(start)
        return start

    def _sync_write(self, params: bytes) -> None:
        if len(params) < 3:
            return
        address, length = params[0], params[1]
        body = params[2:]
        if length == 0 or len(body) % (length + 1):
            return  # Malformed: a broadcast cannot be answered, so it is just ignored.
        listening = {s.servo_id: s for s in self._listening()}
        for k in range(0, len(body), length + 1):
            servo = listening.get(body[k])
            if servo is not None:
                servo.conditions()
                servo.write(address, bytes(body[k + 1 : k + 1 + length]))

    def _bulk_read(self, params: bytes, tx_bytes: int, start: float) -> float:
        t = start + self._timing(0.0).wire_time(tx_bytes)
        if len(params) < 4 or params[0] != 0 or (len(params) - 1) % 3:
            return t
        listening = self._listening()  # once: reading changes no ID and no baud
        first = {}
        for servo in listening:
            first.setdefault(servo.servo_id, servo)
        sampled = None
        if self.timing is not None and p.PRESENT_POSITION.address in params[3::3]:
            sampled = np.full(self.timing.num_servos, np.nan)
            self.timing.reads.append(sampled)  # filled in as the servos sample
        for k in range(1, len(params), 3):
            length, servo_id, address = params[k], params[k + 1], params[k + 2]
            servo = first.get(servo_id)
            if servo_id == p.BROADCAST_ID and listening:
                servo = listening[0]
            if servo is None or not servo.answers(p.Instruction.BULK_READ):
                return t  # The next servo waits for this one's reply forever.
            # Each servo samples as its own reply starts (deploy.schedule.runtime_schedule),
            # not when the instruction arrives: the last one 3 ms later at 1 Mbps.
            self._advance(t + servo.return_delay)
            if sampled is not None and servo.index < sampled.size:
                sampled[servo.index] = t + servo.return_delay - self._backend.lag
            flags = servo.conditions()
            error, data = servo.read(address, length)
            packet = p.status_packet(servo.servo_id, flags | error, data)
            t += servo.return_delay + self._timing(0.0).wire_time(len(packet))
            sent_at = self._emit(packet, t + self.usb_latency)
            if sent_at is None:
                return t
            t = sent_at - self.usb_latency
        return t

    def _timing(self, return_delay: float) -> p.WireTiming:
        return p.WireTiming(self.baud, return_delay, self.usb_latency)

    def _schedule_parallel(
        self, replies: Sequence[tuple[VirtualServo, bytes]], tx_bytes: int, start: float
    ) -> float:
        if not replies:
            return start + self._timing(0.0).wire_time(tx_bytes)
        if len(replies) > 1:
            # Two servos with one ID talk at once; on the shared line the bytes garble.
            self.stats.collisions += 1
            size = max(len(r) for _, r in replies)
            merged = bytearray(b"\xff" * size)
            for _, r in replies:
                for i, b in enumerate(r):
                    merged[i] &= b
            servo, packet = replies[0][0], bytes(merged)
        else:
            servo, packet = replies[0]
        timing = self._timing(servo.return_delay)
        (due,) = timing.reply_times(tx_bytes, [len(packet)])
        self._emit(packet, start + due)
        return start + due - self.usb_latency

    def _emit(self, packet: bytes, due: float) -> float | None:
        """Queue a reply at ``due`` with faults applied; return when it goes, None if dropped."""
        faults, rng = self._faults, self._rng
        if self._fault(faults.drop_reply, rng):
            self.stats.dropped += 1
            return None
        if self._fault(faults.corrupt_checksum, rng):
            self.stats.corrupted += 1
            packet = packet[:-1] + bytes((packet[-1] ^ 0xFF,))
        if self._fault(faults.late_reply, rng):
            self.stats.late += 1
            due += faults.late_by
        self._seq += 1
        heapq.heappush(self._outbox, (due, self._seq, packet))
        self.stats.replies += 1
        return due

    def _fault(self, probability: float, rng: random.Random) -> bool:
        """Whether to inject one fault of ``probability``, within ``max_faults``."""
        if not probability or self._faults_left == 0 or rng.random() >= probability:
            return False
        if self._faults_left is not None:
            self._faults_left -= 1
        return True

    def _flush_due(self, master: int) -> None:
        with self.lock:
            now = time.monotonic()
            while self._outbox and self._outbox[0][0] <= now:
                due, _, packet = heapq.heappop(self._outbox)
                self.stats.worst_lateness = max(self.stats.worst_lateness, now - due)
                try:
                    written = os.write(master, packet)
                except BlockingIOError:
                    written = 0
                except OSError:
                    return
                self.stats.overflowed += len(packet) - written


def _instruction_name(code: int) -> str:
    try:
        return p.Instruction(code).name
    except ValueError:
        return f"0x{code:02X}"


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
def _id_list(text: str) -> frozenset[int]:
    try:
        return frozenset(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated IDs like 3,7, got {text!r}"
        ) from None


def build_parser() -> argparse.ArgumentParser:
    """The CLI's argument parser."""
    ap = argparse.ArgumentParser(
        prog="python -m deploy.virtual_bus",
        description="Serve 24 virtual AX-12A servos (IDs 0..23) on a pseudo-terminal; the first"
        " line of stdout is its device path.",
    )
    ap.add_argument("--baud", type=int, default=p.DEFAULT_BAUD, help="bus speed [bit/s]")
    ap.add_argument(
        "--usb-latency-ms",
        type=float,
        default=p.DEFAULT_USB_LATENCY * 1e3,
        help="modelled adapter turnaround [ms]",
    )
    ap.add_argument("--no-bulk-read", action="store_true", help="ignore BULK_READ, as AX may")
    ap.add_argument(
        "--angle-limits",
        choices=("factory", "table4", "cable_safe"),
        default="factory",
        help="CW/CCW limits at power-on",
    )
    ap.add_argument("--missing", type=_id_list, default=frozenset(), help="absent IDs, e.g. 3,7")
    ap.add_argument("--overheat", type=_id_list, default=frozenset(), help="overheating IDs")
    ap.add_argument("--overload", type=_id_list, default=frozenset(), help="overloaded IDs")
    ap.add_argument("--corrupt-p", type=float, default=0.0, help="P(corrupt reply checksum)")
    ap.add_argument("--drop-p", type=float, default=0.0, help="P(reply dropped)")
    ap.add_argument("--late-p", type=float, default=0.0, help="P(reply late)")
    ap.add_argument("--late-ms", type=float, default=50.0, help="delay of a late reply [ms]")
    ap.add_argument("--seed", type=int, default=None, help="fault-injection seed")
    ap.add_argument(
        "--imu",
        action="store_true",
        help="also serve a virtual Xsens MTi-30; its pty is the second line of stdout",
    )
    ap.add_argument(
        "--imu-attitude",
        type=_angles,
        default=None,
        help="the virtual MTi's static roll,pitch,yaw [deg] (default level)",
    )
    return ap


def _angles(text: str) -> tuple[float, float, float]:
    """``"roll,pitch,yaw"`` in degrees -> radians (an argparse ``type``)."""
    try:
        values = tuple(math.radians(float(v)) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected roll,pitch,yaw in degrees, got {text!r}")
    return values  # type: ignore[return-value]


def faults_from_args(ap: argparse.ArgumentParser, args: argparse.Namespace) -> FaultConfig:
    """The :class:`FaultConfig` of :func:`build_parser`'s fault options; a bad value exits."""
    try:
        return FaultConfig(
            corrupt_checksum=args.corrupt_p,
            drop_reply=args.drop_p,
            late_reply=args.late_p,
            late_by=args.late_ms * 1e-3,
            missing_ids=args.missing,
            overheating_ids=args.overheat,
            overload_ids=args.overload,
        )
    except ValueError as exc:
        ap.error(str(exc))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the virtual bus until SIGINT or SIGTERM; print the device path first."""
    ap = build_parser()
    args = ap.parse_args(argv)
    faults = faults_from_args(ap, args)
    vbus = VirtualBus(
        bulk_read=not args.no_bulk_read,
        baud=args.baud,
        usb_latency=args.usb_latency_ms * 1e-3,
        faults=faults,
        angle_limits=args.angle_limits,
        seed=args.seed,
    )
    path = vbus.open()
    mti = VirtualMti(StaticAttitude(*(args.imu_attitude or ()))) if args.imu else None

    def on_signal(signum: int, _frame: object) -> None:
        vbus.request_stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(path, flush=True)
    if mti is not None:
        print(mti.start(), flush=True)
    try:
        vbus.serve()
    finally:
        stats = vbus.stats
        vbus.stop()
        if mti is not None:
            mti.stop()
        print(
            f"virtual bus stopped: {stats.instructions} instructions, {stats.replies} replies,"
            f" {stats.dropped} dropped, {stats.corrupted} corrupted, {stats.late} late",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
