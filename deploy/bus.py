"""Dynamixel Protocol 1.0 bus driver for HAntR's 24 AX-12A servos on one half-duplex bus.

:class:`Bus` runs transactions over anything with pyserial's ``read(size)``, ``write(data)`` and
``timeout`` interface: a ``serial.Serial`` on the USB adapter, a pseudo-terminal served by
:mod:`deploy.virtual_bus`, or a fake in a test. Each transaction

1. flushes stale input (late replies of an earlier transaction would otherwise be taken for
   this one's),
2. writes one instruction packet; a USB2AX/U2D2-style adapter does not echo it back, and
   ``local_echo=True`` covers a plain half-duplex circuit that does,
3. waits, on ``time.monotonic()``, until the modelled transaction time
   (:class:`deploy.protocol.WireTiming`) plus a margin, parsing replies incrementally,
4. retries a bounded number of times (default 2) on timeouts, corrupted or malformed replies
   and replies flagging a checksum error, then raises the last typed error.

A failed read always raises (:class:`BusError` and its subclasses); it never returns 0. Status
flags reported by a servo raise :class:`ServoError` unless listed in ``ignored_errors``.
Broadcast packets (ID 254) are never answered, so the driver does not wait for them.

:func:`read_schedule` plans which positions fit in a control cycle's bus budget, Femur first.

Standard library, numpy (through :mod:`hantr_rl.spec`) and pyserial only: this runs on the
robot.
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from hantr_rl import spec

from . import protocol as p

log = logging.getLogger(__name__)

DEFAULT_RETRIES = 2
"""Attempts after the first, per transaction."""
DEFAULT_TIMEOUT_MARGIN = 0.020
"""Slack added to the modelled transaction time before a reply counts as missing [s]; it covers
OS scheduling and Python overhead, which the wire model does not."""


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------
class BusError(Exception):
    """Base of every failure on the bus.

    Attributes:
        servo_id: the servo the failed transaction addressed, or None (broadcast, several).
    """

    def __init__(self, message: str, servo_id: int | None = None) -> None:
        super().__init__(message)
        self.servo_id = servo_id


class BusTimeout(BusError, TimeoutError):
    """The reply did not complete before the deadline (part of it may have arrived)."""


class NoReply(BusTimeout):
    """Not one byte of the expected reply arrived: servo absent, unpowered, wrong ID or baud."""


class ChecksumError(BusError):
    """A reply arrived framed correctly but with a wrong checksum: noise or a bus collision."""


class MalformedPacket(BusError):
    """A reply with a valid checksum that does not fit the request (wrong length, bad echo)."""


class ServoError(BusError):
    """The servo answered, and its status packet flags an error.

    Attributes:
        flags: the decoded error bits.
        packet: the status packet, whose parameters (the data read) are still valid.
    """

    def __init__(self, servo_id: int, flags: p.StatusError, packet: p.Packet) -> None:
        super().__init__(f"servo {servo_id} reports {p.describe_errors(flags)}", servo_id)
        self.flags = flags
        self.packet = packet

    @property
    def retryable(self) -> bool:
        """True when the flag says the instruction was garbled on its way, so resending helps."""
        return p.StatusError.CHECKSUM in self.flags


# --------------------------------------------------------------------------------------------
# Port interface and statistics
# --------------------------------------------------------------------------------------------
class SerialLike(Protocol):
    """What the driver needs of a port: pyserial's blocking read with a timeout, and write.

    ``reset_input_buffer()`` and ``in_waiting`` are used when present.
    """

    timeout: float | None

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes, returning early only when ``timeout`` seconds pass."""
        ...

    def write(self, data: bytes) -> int | None:
        """Queue ``data`` for sending; return the number of bytes taken."""
        ...


@dataclass
class BusStats:
    """Counters since the bus was opened or :meth:`reset` was called.

    Attributes:
        transactions: packets the host asked to send (one per call, retries excluded).
        packets_sent: instruction packets written, retries included.
        packets_received: status packets accepted.
        bytes_sent: bytes written.
        bytes_received: bytes read (echo included).
        retries: attempts after the first.
        errors: failed attempts by error class name (``"NoReply"``, ``"ChecksumError"``...).
        stale_bytes: bytes found waiting and flushed before a transaction.
        garbage_bytes: received bytes that were not part of any packet.
        unexpected_packets: valid status packets from a servo the transaction did not address.
        last_error: the most recent failed attempt's error, for the log.
    """

    transactions: int = 0
    packets_sent: int = 0
    packets_received: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    retries: int = 0
    errors: collections.Counter[str] = field(default_factory=collections.Counter)
    stale_bytes: int = 0
    garbage_bytes: int = 0
    unexpected_packets: int = 0
    last_error: BusError | None = None

    def reset(self) -> None:
        """Zero every counter."""
        fresh = BusStats()
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(fresh, name))


# --------------------------------------------------------------------------------------------
# The driver
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Expect:
    servo_id: int
    n_params: int


class Bus:
    """Transactions with AX-12A servos over one serial port.

    Args:
        port: an open ``serial.Serial`` or anything :class:`SerialLike`; see :meth:`open`.
        baud: bus speed [bit/s]; used for the timing model (``open`` also sets the port).
        retries: attempts after the first failed one, per transaction.
        return_delay: the servos' Return Delay Time [s] (factory 500 us); sets the deadlines.
        status_return_level: the servos' Status Return Level: 0 answers PING only, 1 also READ,
            2 everything (factory). Decides whether to wait for a reply.
        usb_latency: the adapter's turnaround [s], 1 ms with the latency timer set low.
        timeout_margin: slack on top of the modelled transaction time [s].
        local_echo: the adapter echoes what it sends; read the echo back and check it.
        ignored_errors: status flags that do not raise :class:`ServoError` (e.g. OVERHEATING
            while the robot limps home); they are still counted.
    """

    def __init__(
        self,
        port: SerialLike,
        *,
        baud: float = p.DEFAULT_BAUD,
        retries: int = DEFAULT_RETRIES,
        return_delay: float = p.FACTORY_RETURN_DELAY,
        status_return_level: int = 2,
        usb_latency: float = p.DEFAULT_USB_LATENCY,
        timeout_margin: float = DEFAULT_TIMEOUT_MARGIN,
        local_echo: bool = False,
        ignored_errors: p.StatusError = p.NO_ERROR,
    ) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        if timeout_margin < 0:
            raise ValueError(f"timeout_margin must be >= 0 seconds, got {timeout_margin}")
        self.port = port
        self.retries = retries
        self.timing = p.WireTiming(baud, return_delay, usb_latency)
        self.status_return_level = p.STATUS_RETURN_LEVEL.check(status_return_level)
        self.timeout_margin = timeout_margin
        self.local_echo = local_echo
        self.ignored_errors = ignored_errors
        self.stats = BusStats()
        self._bulk_read_supported: bool | None = None
        self._line_free = 0.0  # monotonic time the modelled wire is done with what was sent

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def open(cls, device: str, baud: float = p.DEFAULT_BAUD, **kwargs: Any) -> Bus:
        """Open ``device`` (e.g. ``/dev/ttyUSB0`` or a virtual bus's pty) with pyserial.

        Asks the kernel for low-latency mode where the driver supports it (FTDI on Linux); the
        adapter's latency timer is otherwise 16 ms and dominates every transaction.
        """
        import serial  # Imported here so the module loads where pyserial is absent (docs, tests).

        port = serial.Serial(device, baudrate=int(baud), timeout=0.0, write_timeout=1.0)
        try:
            port.set_low_latency_mode(True)
        except (AttributeError, OSError, ValueError, NotImplementedError) as exc:
            log.info(
                "low-latency mode unavailable on %s (%s); keep usb_latency realistic", device, exc
            )
        return cls(port, baud=baud, **kwargs)

    def close(self) -> None:
        """Close the port if it can be closed."""
        close = getattr(self.port, "close", None)
        if close is not None:
            close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- configuration -------------------------------------------------------------------------
    def set_return_delay(self, seconds: float, servo_id: int = p.BROADCAST_ID) -> None:
        """Write Return Delay Time (unit 2 us) and use it for later deadlines.

        Writes every servo by default (broadcast, unanswered); 0 is the fastest setting.
        """
        value = p.register_from_return_delay(seconds)
        self.write(servo_id, p.RETURN_DELAY_TIME.address, bytes((value,)))
        self.timing = p.WireTiming(
            self.timing.baud, p.return_delay_from_register(value), self.timing.usb_latency
        )

    def set_status_return_level(self, level: int, servo_id: int = p.BROADCAST_ID) -> None:
        """Write Status Return Level (0, 1 or 2) and expect replies accordingly from now on."""
        p.STATUS_RETURN_LEVEL.check(level)
        self.write(servo_id, p.STATUS_RETURN_LEVEL.address, bytes((level,)))
        self.status_return_level = level

    # -- instructions ----------------------------------------------------------------------------
    def ping(self, servo_id: int, *, retries: int | None = None) -> p.StatusError:
        """PING ``servo_id``; return the error flags it reports (usually none).

        A ping is a presence check, so flags are returned, not raised. Raises NoReply when the
        servo does not answer (Protocol 1.0 has no broadcast ping). ``retries`` overrides the
        bus's setting for this call.
        """
        packet = p.ping_packet(servo_id)
        (reply,) = self._transaction(
            packet, [_Expect(servo_id, 0)], raise_flags=False, retries=retries
        )
        return reply.error

    def scan(self, ids: Iterable[int] = spec.SERVO_IDS) -> dict[int, p.StatusError]:
        """Ping each ID once, without retries; return the flags of those that answered."""
        found = {}
        for servo_id in ids:
            try:
                found[servo_id] = self.ping(servo_id, retries=0)
            except BusError:
                continue
        return found

    def read(self, servo_id: int, address: int, length: int) -> bytes:
        """READ ``length`` bytes from ``address`` of ``servo_id``; raises, never returns 0s."""
        if self.status_return_level == 0:
            raise BusError(
                "status return level is 0, so servos do not answer READ;"
                " call set_status_return_level(1 or 2)",
                servo_id,
            )
        packet = p.read_packet(servo_id, address, length)
        (reply,) = self._transaction(packet, [_Expect(servo_id, length)])
        return reply.params

    def read_u8(self, servo_id: int, address: int) -> int:
        """One-byte register value."""
        return self.read(servo_id, address, 1)[0]

    def read_u16(self, servo_id: int, address: int) -> int:
        """Two-byte little-endian register value."""
        return int.from_bytes(self.read(servo_id, address, 2), "little")

    def read_register(self, servo_id: int, reg: p.Register | str) -> int:
        """Value of a named control-table register, e.g. ``p.PRESENT_TEMPERATURE`` [its unit]."""
        reg = p.register(reg) if isinstance(reg, str) else reg
        return reg.decode(self.read(servo_id, reg.address, reg.size))

    def write(self, servo_id: int, address: int, data: bytes | Sequence[int]) -> None:
        """WRITE ``data`` at ``address``; waits for the status packet unless broadcast/level < 2."""
        packet = p.write_packet(servo_id, address, data)
        self._transaction(packet, self._ack(servo_id))

    def write_u8(self, servo_id: int, address: int, value: int) -> None:
        """Write a one-byte value."""
        self.write(servo_id, address, _u8(value))

    def write_u16(self, servo_id: int, address: int, value: int) -> None:
        """Write a two-byte value, little-endian."""
        self.write(servo_id, address, _u16(value))

    def write_register(self, servo_id: int, reg: p.Register | str, value: int) -> None:
        """Write a named register after checking it is writable and ``value`` is in range."""
        reg = p.register(reg) if isinstance(reg, str) else reg
        if not reg.writable:
            raise ValueError(f"{reg.name} (address {reg.address}) is read-only")
        self.write(servo_id, reg.address, reg.encode(value))

    def reg_write(self, servo_id: int, address: int, data: bytes | Sequence[int]) -> None:
        """REG_WRITE: stage ``data``; it takes effect at the next :meth:`action`."""
        packet = p.reg_write_packet(servo_id, address, data)
        self._transaction(packet, self._ack(servo_id))

    def action(self, servo_id: int = p.BROADCAST_ID) -> None:
        """ACTION: apply staged REG_WRITEs, on every servo at once by default."""
        self._transaction(p.action_packet(servo_id), self._ack(servo_id))

    def reset(self, servo_id: int) -> None:
        """RESET ``servo_id`` to its factory control table; its ID becomes 1 and baud 1 Mbps."""
        if servo_id == p.BROADCAST_ID:
            raise ValueError(
                "refusing to factory-reset every servo at once: all would take ID 1;"
                " reset one servo at a time"
            )
        self._transaction(p.reset_packet(servo_id), self._ack(servo_id))

    def sync_write(self, address: int, data: Mapping[int, bytes | Sequence[int]]) -> None:
        """SYNC_WRITE the same span to several servos in one unanswered broadcast packet."""
        self._transaction(p.sync_write_packet(address, data), [])

    def bulk_read(
        self, requests: Sequence[p.ReadRequest | tuple[int, int, int]]
    ) -> dict[int, bytes]:
        """BULK_READ: one packet out, one reply per servo in list order.

        Args:
            requests: ``(servo_id, address, length)`` per servo.

        Returns:
            servo ID -> bytes read.

        Raises:
            NoReply: the first servo that did not answer (the later ones wait for it and stay
                silent too); also what servos that do not implement BULK_READ cause.
        """
        reqs = [r if isinstance(r, p.ReadRequest) else p.ReadRequest(*r) for r in requests]
        packet = p.bulk_read_packet(reqs)
        replies = self._transaction(packet, [_Expect(r.servo_id, r.length) for r in reqs])
        return {r.servo_id: r.params for r in replies}

    def supports_bulk_read(
        self, probe_id: int = spec.SERVO_IDS[0], *, refresh: bool = False
    ) -> bool:
        """Whether the servos answer BULK_READ; probed once with ``probe_id`` and cached.

        AX-12A firmware may ignore the instruction. The probe reads ``probe_id``'s model number
        by bulk read: an answer means yes, silence means no. Other errors propagate: they say
        the bus itself is in trouble, not that the feature is missing.

        Raises:
            NoReply: ``probe_id`` does not answer a PING either, so the probe says nothing.
        """
        if self._bulk_read_supported is None or refresh:
            self.ping(probe_id)  # An absent probe servo must not pass for "no bulk read".
            try:
                self.bulk_read([(probe_id, p.MODEL_NUMBER.address, p.MODEL_NUMBER.size)])
                self._bulk_read_supported = True
            except NoReply:
                self._bulk_read_supported = False
        return self._bulk_read_supported

    # -- robot-level helpers ------------------------------------------------------------------
    def read_present_positions(self, ids: Iterable[int] = spec.SERVO_IDS) -> dict[int, int]:
        """Present Position [ticks] of each servo: one BULK_READ when supported, else READs."""
        ids = list(ids)
        reg = p.PRESENT_POSITION
        if not ids:
            return {}
        if self._bulk_read_supported is None:
            self.supports_bulk_read(ids[0])
        if self._bulk_read_supported:
            data = self.bulk_read([(i, reg.address, reg.size) for i in ids])
            return {i: reg.decode(data[i]) for i in ids}
        return {i: self.read_u16(i, reg.address) for i in ids}

    def write_goal_positions(self, goals: Mapping[int, int]) -> None:
        """Goal Position [ticks, 0..1023] of several servos in one SYNC_WRITE."""
        reg = p.GOAL_POSITION
        self.sync_write(reg.address, {i: reg.encode(int(t)) for i, t in goals.items()})

    # -- transactions ----------------------------------------------------------------------------
    def _ack(self, servo_id: int) -> list[_Expect]:
        # Status Return Level 2 answers everything unicast; 0 and 1 stay silent on writes.
        if servo_id == p.BROADCAST_ID or self.status_return_level < 2:
            return []
        return [_Expect(servo_id, 0)]

    def _transaction(
        self,
        packet: bytes,
        expect: list[_Expect],
        *,
        raise_flags: bool = True,
        retries: int | None = None,
    ) -> list[p.Packet]:
        self.stats.transactions += 1
        last: BusError | None = None
        for attempt in range(1 + (self.retries if retries is None else retries)):
            if attempt:
                self.stats.retries += 1
            try:
                replies = self._attempt(packet, expect)
                if raise_flags:
                    for reply in replies:
                        if reply.error & ~self.ignored_errors:
                            raise ServoError(reply.servo_id, reply.error, reply)
                return replies
            except ServoError as exc:
                self.stats.errors[type(exc).__name__] += 1
                self.stats.last_error = exc
                if not exc.retryable:
                    raise
                last = exc
            except BusError as exc:
                self.stats.errors[type(exc).__name__] += 1
                self.stats.last_error = exc
                last = exc
        assert last is not None  # The loop runs at least once and only falls through on error.
        raise last

    def _attempt(self, packet: bytes, expect: list[_Expect]) -> list[p.Packet]:
        # write() returns once bytes are queued, so unanswered packets (SYNC_WRITE, broadcasts)
        # can run ahead of the wire; this packet leaves only after they have, and its deadline
        # must count from then, or a burst of writes turns the next read into a false NoReply.
        start = max(time.monotonic(), self._line_free)
        self._flush_input()
        written = self.port.write(packet)
        if written is not None and written != len(packet):
            raise BusError(f"port took {written} of {len(packet)} bytes; is the adapter unplugged?")
        self.stats.packets_sent += 1
        self.stats.bytes_sent += len(packet)
        reply_sizes = [p.packet_size(e.n_params) for e in expect]
        duration = self.timing.transaction_time(len(packet), reply_sizes)
        self._line_free = start + (duration - self.timing.usb_latency if expect else duration)
        deadline = start + duration + self.timeout_margin
        if self.local_echo:
            self._check_echo(packet, deadline)
        if not expect:
            return []
        return self._receive(expect, deadline)

    def _check_echo(self, packet: bytes, deadline: float) -> None:
        echo = bytearray()
        while len(echo) < len(packet):
            chunk = self._read(len(packet) - len(echo), deadline)
            if not chunk:
                break
            echo += chunk
        if bytes(echo) != packet:
            raise MalformedPacket(
                f"echo {echo.hex(' ')} differs from sent {packet.hex(' ')}; if the adapter does"
                " not echo (USB2AX, U2D2), use local_echo=False",
                packet[2],
            )

    def _receive(self, expect: list[_Expect], deadline: float) -> list[p.Packet]:
        parser = p.PacketParser(status=True)
        pending = {e.servo_id: e for e in expect}
        got: dict[int, p.Packet] = {}
        try:
            while pending:
                chunk = self._read(parser.bytes_needed(), deadline)
                if not chunk:
                    first = next(iter(pending))
                    if parser.pending:
                        raise BusTimeout(
                            f"servo {first}: reply cut short, {parser.pending} byte(s) of a packet"
                            " by the deadline; check wiring or raise timeout_margin",
                            first,
                        )
                    raise NoReply(
                        f"no reply from servo {first}; check it is powered, its ID and its baud"
                        " rate",
                        first,
                    )
                for frame in parser.feed(chunk):
                    if isinstance(frame, p.BadChecksum):
                        raise ChecksumError(
                            f"reply claiming ID {frame.servo_id} has checksum"
                            f" {frame.received:#04x}, expected {frame.expected:#04x}"
                            f" ({frame.raw.hex(' ')}); noise, a loose cable or two servos"
                            " sharing an ID",
                            frame.servo_id,
                        )
                    want = pending.get(frame.servo_id)
                    if want is None:
                        self.stats.unexpected_packets += 1
                        continue
                    if len(frame.params) != want.n_params:
                        if frame.error & ~self.ignored_errors:
                            # A servo that rejects a READ (RANGE...) sends no data: the flags
                            # are the news, not the length.
                            raise ServoError(frame.servo_id, frame.error, frame)
                        raise MalformedPacket(
                            f"servo {frame.servo_id} returned {len(frame.params)} parameter"
                            f" byte(s), expected {want.n_params}",
                            frame.servo_id,
                        )
                    self.stats.packets_received += 1
                    got[frame.servo_id] = frame
                    del pending[frame.servo_id]
        finally:
            self.stats.garbage_bytes += parser.discarded
        return [got[e.servo_id] for e in expect]

    def _read(self, size: int, deadline: float) -> bytes:
        """Up to ``size`` bytes; empty only once ``deadline`` (monotonic) has passed."""
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                # Bytes already waiting arrived in time; the host was late to look. Take them
                # without blocking, for at most one more margin (a babbling bus must not hang
                # the caller).
                if remaining < -self.timeout_margin:
                    return b""
                if self.port.timeout != 0:
                    self.port.timeout = 0
                chunk = self.port.read(size)
            else:
                # Setting a pyserial timeout reconfigures the tty (a syscall per change), so
                # keep the last transaction's unless it would overshoot the deadline by more
                # than half a millisecond or return far too early.
                current = self.port.timeout
                if current is None or current > remaining + 5e-4 or current < 0.5 * remaining:
                    self.port.timeout = remaining
                chunk = self.port.read(size)
            if chunk:
                self.stats.bytes_received += len(chunk)
                return chunk
            if remaining <= 0:
                return b""

    def _flush_input(self) -> None:
        waiting = getattr(self.port, "in_waiting", None)
        if isinstance(waiting, int) and waiting:
            self.stats.stale_bytes += waiting
        reset = getattr(self.port, "reset_input_buffer", None)
        if reset is not None:
            reset()
            return
        # A port without reset_input_buffer: drain what is already there without waiting.
        saved, self.port.timeout = self.port.timeout, 0.0
        try:
            while stale := self.port.read(4096):
                if not isinstance(waiting, int):
                    self.stats.stale_bytes += len(stale)
        finally:
            self.port.timeout = saved


def _u8(value: int) -> bytes:
    if not 0 <= value <= 0xFF:
        raise ValueError(f"a one-byte register takes 0..255, got {value}")
    return bytes((value,))


def _u16(value: int) -> bytes:
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"a two-byte register takes 0..65535, got {value}")
    return value.to_bytes(2, "little")


# --------------------------------------------------------------------------------------------
# Planning a control cycle's reads
# --------------------------------------------------------------------------------------------
def read_schedule(
    budget: float,
    timing: p.WireTiming,
    *,
    joint_order: Sequence[int] = spec.STRIKE_READ_ORDER,
    legs: Sequence[int] = tuple(range(spec.NUM_LEGS)),
) -> list[int]:
    """Servo IDs whose positions fit in ``budget`` seconds of single READs, most useful first.

    Every leg's Femur first (it carries most of the foot-strike signal, thesis 4.2), then every
    leg's Tibia, and so on in ``joint_order``, until the next READ would exceed the budget.

    Args:
        budget: bus time available for reads in one cycle [s].
        timing: the bus's wire-time model.
        joint_order: joint indices 0..3, most important first.
        legs: legs to read.
    """
    cost = timing.read_time(p.PRESENT_POSITION.size)
    ids: list[int] = []
    spent = 0.0
    for joint in joint_order:
        for leg in legs:
            if spent + cost > budget:
                return ids
            ids.append(spec.servo_id(leg, joint))
            spent += cost
    return ids
