"""Tests of deploy.virtual_bus: servo firmware semantics, faults, backend interface, the CLI.

Firmware behaviour is checked over a real pty, either through :class:`deploy.bus.Bus` or with
raw packets written to a pyserial port when the driver would refuse to send them.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from deploy import protocol as p
from deploy.bus import Bus, ChecksumError, NoReply, ServoError
from deploy.feedback import decode_feedback
from deploy.schedule import FEEDBACK_LENGTH, FEEDBACK_SPAN, runtime_schedule
from deploy.virtual_bus import (
    FaultConfig,
    KinematicBackend,
    PresentState,
    ServoBackend,
    VirtualBus,
    VirtualServo,
    load_timing_record,
)
from hantr_rl import spec

pytestmark = pytest.mark.realtime  # on the wall clock: see conftest
REPO = Path(__file__).resolve().parents[1]
TIMING_TOLERANCE = 1e-9
"""[s]: the timing record's instants against the wire model's sums, rounding only."""


# --------------------------------------------------------------------------------------------
# Backend interface, without a pty
# --------------------------------------------------------------------------------------------
def test_kinematic_backend_slews_at_the_commanded_speed() -> None:
    backend = KinematicBackend(2)
    backend.set_torque_enable(0, True)
    backend.set_goal(0, 1.0, 0.5)
    backend.set_goal(1, 1.0, 0.5)  # torque off: stays put
    backend.step(0.4)
    assert backend.present(0).position == pytest.approx(0.2, abs=1e-12)
    assert backend.present(0).velocity == pytest.approx(0.5, abs=1e-12)
    assert backend.present(1).position == 0.0
    backend.step(2.0)
    assert backend.present(0).position == 1.0
    assert backend.present(0).velocity == pytest.approx(0.4, abs=1e-12)


def test_kinematic_backend_temperature_drifts_slowly() -> None:
    backend = KinematicBackend(2, ambient=25.0, heating=30.0, thermal_time_constant=600.0)
    backend.set_torque_enable(0, True)
    backend.step(600.0)
    assert backend.present(0).temperature == pytest.approx(25.0 + 30.0 * (1 - math.exp(-1)))
    assert backend.present(1).temperature == 25.0
    assert backend.present(0).voltage == spec.AX12_VOLTAGE_MAX


class RecordingBackend(ServoBackend):
    """A backend that records commands and reports a scripted present state."""

    def __init__(self) -> None:
        self.goals: dict[int, tuple[float, float]] = {}
        self.torque: dict[int, bool] = {}
        self.state = PresentState(0.0, 0.0, 0.0, 25.0, 12.0)

    @property
    def num_servos(self) -> int:
        return 1

    def step(self, dt: float) -> None:
        pass

    def set_goal(self, index: int, position: float, speed: float) -> None:
        self.goals[index] = (position, speed)

    def goal(self, index: int) -> float:
        return self.goals[index][0]

    def set_torque_enable(self, index: int, enabled: bool) -> None:
        self.torque[index] = enabled

    def torque_enabled(self, index: int) -> bool:
        return self.torque.get(index, False)

    def present(self, index: int) -> PresentState:
        return self.state

    def set_present_position(self, index: int, position: float) -> None:
        self.state = PresentState(position, 0.0, 0.0, 25.0, 12.0)


def test_servo_passes_goals_and_speeds_to_a_pluggable_backend() -> None:
    backend = RecordingBackend()
    servo = VirtualServo(0, backend)
    assert backend.goals[0] == (0.0, spec.AX12_NO_LOAD_SPEED)  # goal = present at power-on
    assert servo.write(p.MOVING_SPEED.address, p.MOVING_SPEED.encode(100)) == p.NO_ERROR
    assert backend.goals[0][1] == pytest.approx(100 * spec.AX12_SPEED_UNIT)
    servo.write(p.MOVING_SPEED.address, p.MOVING_SPEED.encode(1023))
    assert backend.goals[0][1] == spec.AX12_NO_LOAD_SPEED  # 113 rpm asked, 59 rpm possible
    servo.write(p.GOAL_POSITION.address, p.GOAL_POSITION.encode(612))
    assert backend.goals[0][0] == pytest.approx(100 * spec.AX12_RAD_PER_TICK)
    servo.write(p.TORQUE_ENABLE.address, b"\x01")
    assert backend.torque[0] is True


def test_servo_encodes_present_state_registers() -> None:
    backend = RecordingBackend()
    servo = VirtualServo(0, backend)
    backend.state = PresentState(
        position=-0.5, velocity=-1.0, load=-0.25, temperature=41.6, voltage=11.96
    )
    assert servo.conditions() == p.NO_ERROR
    assert servo.get(p.PRESENT_POSITION) == 414  # 512 - 0.5 / 0.00511827 = 414.3
    assert servo.get(p.PRESENT_SPEED) == 86 | 0x400  # 1 rad/s = 86 units of 0.111 rpm, CW
    assert servo.get(p.PRESENT_LOAD) == 256 | 0x400  # 0.25 * 1023 = 255.75, CW
    assert servo.get(p.PRESENT_TEMPERATURE) == 42
    assert servo.get(p.PRESENT_VOLTAGE) == 120
    # The runtime decodes the feedback span it reads back into the same state, quantised.
    error, span = servo.read(FEEDBACK_SPAN[0], FEEDBACK_LENGTH)
    assert error == p.NO_ERROR
    ticks, velocity, load, voltage, temperature = decode_feedback(span)
    assert ticks == 414 and temperature == 42.0 and voltage == 12.0
    assert velocity == pytest.approx(-86 * spec.AX12_SPEED_UNIT, rel=1e-12)
    assert load == pytest.approx(-256 / 1023, rel=1e-12)


def test_fault_config_validates() -> None:
    with pytest.raises(ValueError, match="drop_reply is a probability in 0..1, got 1.5"):
        FaultConfig(drop_reply=1.5)
    assert FaultConfig(missing_ids=[3, 3, 4]).missing_ids == frozenset({3, 4})


# --------------------------------------------------------------------------------------------
# Over a pty
# --------------------------------------------------------------------------------------------
MARGIN = 0.100
"""Timeout margin of the driver in the pty tests [s]: the host's and the virtual bus's threads
must each get the CPU within it. The suite runs on two workers on two cores, so the other core
is always busy; a 40 ms margin let a stall turn into a NoReply that the exact error counts below
would trip over."""


@pytest.fixture(scope="module")
def vbus():
    with VirtualBus() as vb:
        yield vb


@pytest.fixture
def bus(vbus: VirtualBus):
    vbus.reinitialize(angle_limits="factory")
    vbus.bulk_read = True
    with Bus.open(vbus.path, timeout_margin=MARGIN) as b:
        yield b


def exchange(bus: Bus, packet: bytes, wait: float = 0.02) -> list[p.Frame]:
    """Send raw bytes through the bus's port; return the frames that come back in ``wait`` s."""
    port = bus.port
    port.reset_input_buffer()
    port.write(packet)
    port.timeout = wait
    return p.PacketParser().feed(port.read(512))


def test_in_process_start_and_stop() -> None:
    vb = VirtualBus()
    path = vb.start()
    assert path.startswith("/dev/pts/")
    with Bus.open(path) as b:
        assert b.ping(23) == p.NO_ERROR
    vb.stop()
    assert vb.path is None


def test_factory_control_table_over_the_wire(bus: Bus) -> None:
    table = bus.read(0, 0, p.CONTROL_TABLE_SIZE)
    expected = {
        "model_number": 12,
        "firmware_version": 24,
        "id": 0,
        "baud_rate": 1,
        "return_delay_time": 250,
        "cw_angle_limit": 0,
        "ccw_angle_limit": 1023,
        "temperature_limit": 70,
        "min_voltage_limit": 60,
        "max_voltage_limit": 140,
        "max_torque": 1023,
        "status_return_level": 2,
        "alarm_led": 36,
        "shutdown": 36,
        "torque_enable": 0,
        "led": 0,
        "cw_compliance_margin": 1,
        "ccw_compliance_margin": 1,
        "cw_compliance_slope": 32,
        "ccw_compliance_slope": 32,
        "goal_position": 512,
        "moving_speed": 0,
        "torque_limit": 1023,
        "present_position": 512,
        "present_speed": 0,
        "present_load": 0,
        "present_voltage": 120,
        "present_temperature": 25,
        "registered": 0,
        "moving": 0,
        "lock": 0,
        "punch": 32,
    }
    got = {r.name: r.decode(table[r.address : r.end]) for r in p.REGISTERS}
    assert got == expected


def test_status_return_level_one_answers_reads_only(bus: Bus) -> None:
    bus.write_register(3, p.STATUS_RETURN_LEVEL, 1)  # answered: the old level was 2
    assert exchange(bus, p.write_packet(3, p.LED.address, b"\x01")) == []
    assert exchange(bus, p.read_packet(3, p.LED.address, 1)) == [p.Packet(3, 0, b"\x01")]
    bus.write_register(4, p.STATUS_RETURN_LEVEL, 0)
    assert exchange(bus, p.read_packet(4, p.LED.address, 1)) == []
    assert exchange(bus, p.ping_packet(4)) == [p.Packet(4, 0, b"")]
    bus.status_return_level = 1
    bus.write_register(3, p.LED, 0)  # not awaited
    assert bus.read_register(3, p.LED) == 0


def test_reply_waits_for_return_delay_and_wire_time(bus: Bus) -> None:
    bus.write_register(0, p.RETURN_DELAY_TIME, 254)
    slow = p.WireTiming(return_delay=508e-6, usb_latency=1e-3).ping_time()
    fast = p.WireTiming(return_delay=0.0, usb_latency=1e-3).ping_time()
    assert (slow, fast) == pytest.approx((1.628e-3, 1.12e-3))
    for servo_id, modelled in ((0, slow), (1, fast)):
        if servo_id == 1:
            bus.write_register(1, p.RETURN_DELAY_TIME, 0)
        elapsed = []
        for _ in range(5):
            t = time.monotonic()
            bus.ping(servo_id)
            elapsed.append(time.monotonic() - t)
        assert min(elapsed) >= modelled  # the reply never comes early


def test_half_duplex_line_carries_queued_writes_first(bus: Bus) -> None:
    bus.set_return_delay(0.0)
    goals = {i: 512 for i in spec.SERVO_IDS}
    t = time.monotonic()
    for _ in range(10):
        bus.write_goal_positions(goals)  # 80 bytes, 0.8 ms of wire each
    assert bus.ping(0) == p.NO_ERROR
    timing = bus.timing
    assert time.monotonic() - t >= 10 * timing.sync_write_time(24, 2) + timing.ping_time()
    assert dict(bus.stats.errors) == {}


def test_instruction_errors(bus: Bus) -> None:
    flags = p.StatusError.INSTRUCTION
    assert exchange(bus, p.instruction_packet(3, 0x07)) == [p.Packet(3, flags, b"")]
    assert exchange(bus, p.action_packet(3)) == [p.Packet(3, flags, b"")]
    assert exchange(bus, p.instruction_packet(3, p.Instruction.READ, b"\x24\x02\x00")) == [
        p.Packet(3, flags, b"")
    ]


def test_corrupted_instruction_gets_checksum_flag(bus: Bus) -> None:
    packet = bytearray(p.read_packet(5, p.PRESENT_POSITION.address, 2))
    packet[-1] ^= 0x10
    assert exchange(bus, bytes(packet)) == [p.Packet(5, p.StatusError.CHECKSUM, b"")]


def test_range_errors(bus: Bus) -> None:
    with pytest.raises(ServoError) as info:
        bus.write(3, p.GOAL_POSITION.address, (1500).to_bytes(2, "little"))
    assert info.value.flags == p.StatusError.RANGE
    with pytest.raises(ServoError) as info:
        bus.write(3, p.PRESENT_POSITION.address, b"\x00\x00")
    assert info.value.flags == p.StatusError.RANGE
    beyond_table = p.instruction_packet(3, p.Instruction.READ, (45, 10))
    assert exchange(bus, beyond_table) == [p.Packet(3, p.StatusError.RANGE, b"")]
    bus.write_register(3, p.LOCK, 1)
    with pytest.raises(ServoError, match="RANGE"):
        bus.write_register(3, p.RETURN_DELAY_TIME, 0)  # EEPROM is locked
    bus.write_register(3, p.LED, 1)  # RAM is not


def test_forced_overheating_flags_and_shuts_torque_off(vbus: VirtualBus, bus: Bus) -> None:
    bus.write_register(6, p.TORQUE_ENABLE, 1)
    vbus.set_faults(overheating_ids={6})
    with pytest.raises(ServoError) as info:
        bus.read_register(6, p.PRESENT_TEMPERATURE)
    assert info.value.flags == p.StatusError.OVERHEATING
    assert info.value.packet.params == bytes((75,))  # limit 70 + 5, still delivered
    bus.ignored_errors = p.StatusError.OVERHEATING
    assert bus.read_register(6, p.TORQUE_ENABLE) == 0  # Shutdown 0x24 includes overheating


def test_forced_overload_and_input_voltage(vbus: VirtualBus, bus: Bus) -> None:
    vbus.set_faults(overload_ids={7})
    assert bus.ping(7) == p.StatusError.OVERLOAD
    bus.write_register(8, p.MAX_VOLTAGE_LIMIT, 110)  # 11.0 V, below the 12 V supply
    assert bus.ping(8) == p.StatusError.INPUT_VOLTAGE


def test_angle_limit_presets(vbus: VirtualBus, bus: Bus) -> None:
    vbus.reinitialize(angle_limits="table4")
    # Coxa +-135 deg, Trochanter +-90, Femur -90..135, Tibia -45..90; 1023 ticks per 300 deg.
    limits = [
        (bus.read_register(j, p.CW_ANGLE_LIMIT), bus.read_register(j, p.CCW_ANGLE_LIMIT))
        for j in range(4)
    ]
    assert limits == [(52, 972), (205, 819), (205, 972), (359, 819)]
    with pytest.raises(ServoError, match="ANGLE_LIMIT"):
        bus.write_register(1, p.GOAL_POSITION, 900)
    bus.write_goal_positions({1: 900, 2: 900})  # unanswered; only servo 2 takes its goal
    assert bus.read_register(1, p.GOAL_POSITION) == 512
    assert bus.read_register(2, p.GOAL_POSITION) == 900
    vbus.reinitialize(angle_limits="cable_safe")
    assert bus.read_register(0, p.CW_ANGLE_LIMIT) == 205  # Coxa cut to +-90 deg
    assert bus.read_register(0, p.CCW_ANGLE_LIMIT) == 819


def test_reset_gives_id_1_and_duplicate_ids_collide(vbus: VirtualBus, bus: Bus) -> None:
    bus.write_register(9, p.RETURN_DELAY_TIME, 10)
    bus.write_register(1, p.LED, 1)
    bus.reset(9)
    with pytest.raises(NoReply):
        bus.ping(9)
    assert vbus.servos[9].get(p.RETURN_DELAY_TIME) == 250
    # Servo 1 answers LED = 1, the reset one LED = 0, at the same time: the bytes garble.
    with pytest.raises(ChecksumError):
        bus.read_register(1, p.LED)
    assert vbus.stats.collisions == 3


def test_servo_at_another_baud_hears_nothing(bus: Bus) -> None:
    bus.write_register(10, p.BAUD_RATE, 3)  # 500 kbps on a 1 Mbps bus
    with pytest.raises(NoReply):
        bus.ping(10)


def test_dropped_replies(vbus: VirtualBus, bus: Bus) -> None:
    vbus.set_faults(drop_reply=1.0)
    with pytest.raises(NoReply):
        bus.ping(12)
    assert vbus.stats.dropped == 3


def test_late_reply_recovered_by_retry(vbus: VirtualBus, bus: Bus) -> None:
    # Exactly one reply is late: the first attempt's, by its whole window (the modelled
    # transaction time plus the margin) and half of it again, so the host gives up on it and
    # retries. Where the late reply then lands (before the second attempt flushes its input,
    # inside its window, where it answers the same question, or after it, for the next
    # transaction to flush) depends on both threads' scheduling, and the outcome may not: one
    # retry, one NoReply, the right value, and a clean next transaction. The only timing assumed
    # is the fixture's, that an on-time reply arrives within MARGIN of its modelled time.
    window = bus.timing.transaction_time(
        len(p.read_packet(13, p.PRESENT_POSITION.address, p.PRESENT_POSITION.size)),
        [p.packet_size(p.PRESENT_POSITION.size)],
    )
    window += MARGIN
    vbus.set_faults(late_reply=1.0, late_by=1.5 * window, max_faults=1)
    assert bus.read_register(13, p.PRESENT_POSITION) == 512
    assert bus.stats.retries == 1
    assert dict(bus.stats.errors) == {"NoReply": 1}
    assert vbus.stats.late == 1
    assert bus.read_register(13, p.GOAL_POSITION) == 512
    assert bus.stats.retries == 1 and dict(bus.stats.errors) == {"NoReply": 1}


def test_fault_budget_then_clean_replies(vbus: VirtualBus, bus: Bus) -> None:
    with pytest.raises(ValueError, match="max_faults"):
        FaultConfig(max_faults=-1)
    # Two dropped replies use up the budget; the third attempt (the last retry) is answered.
    vbus.set_faults(drop_reply=1.0, max_faults=2)
    assert bus.read_register(12, p.PRESENT_POSITION) == 512
    assert bus.stats.retries == 2 and vbus.stats.dropped == 2
    assert bus.ping(12) == p.NO_ERROR
    assert vbus.stats.dropped == 2


def test_cli_prints_the_path_first_and_stops_on_sigterm() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.virtual_bus", "--no-bulk-read", "--missing", "5"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/")
        with Bus.open(path, timeout_margin=MARGIN) as b:
            assert b.ping(0) == p.NO_ERROR
            with pytest.raises(NoReply):
                b.ping(5)
            assert b.supports_bulk_read() is False
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        assert "virtual bus stopped: 8 instructions" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_serial_port_sees_no_echo(bus: Bus) -> None:
    port: serial.Serial = bus.port  # type: ignore[assignment]
    port.reset_input_buffer()
    port.write(p.write_packet(p.BROADCAST_ID, p.LED.address, b"\x01"))
    port.timeout = 0.02
    assert port.read(64) == b""


class RampBackend(RecordingBackend):
    """Every joint turning at :data:`RAMP_RATE` on an exact clock: its reading says when."""

    def __init__(self) -> None:
        super().__init__()
        self.t = 0.0

    @property
    def num_servos(self) -> int:
        return spec.NUM_JOINTS

    def step(self, dt: float) -> None:
        self.t += dt

    def present(self, index: int) -> PresentState:
        angle = RAMP_RATE * (self.t - self.t0)
        return PresentState(angle, RAMP_RATE, 0.0, 25.0, 12.0)

    t0 = 0.0


RAMP_RATE = 20.0
"""[rad/s]: 3.9 ticks a millisecond, so a reading places its sample within a quarter ms."""


def test_bulk_read_samples_each_servo_at_its_own_turn() -> None:
    """Servo k of a BULK_READ samples when its reply starts, as deploy.schedule models it.

    After the servos before it: each one's Return Delay Time and reply. Sampled all at the
    instruction's arrival (as before), every servo read the same angle.
    """
    backend = RampBackend()
    with VirtualBus(backend=backend) as vb, Bus.open(vb.path, timeout_margin=MARGIN) as bus:
        bus.set_return_delay(0.0)
        length = p.PRESENT_POSITION.size
        requests = [(i, p.PRESENT_POSITION.address, length) for i in spec.SERVO_IDS]
        for _ in range(3):  # the ramp restarts just before each instruction: readings stay small
            with vb.lock:
                backend.t0 = backend.t
            replies = bus.bulk_read(requests)
            ticks = [p.PRESENT_POSITION.decode(replies[i]) for i in spec.SERVO_IDS]
            step = p.WireTiming(vb.baud, 0.0, 0.0).wire_time(p.packet_size(length))
            expected = [RAMP_RATE * k * step / spec.AX12_RAD_PER_TICK for k in range(24)]
            seen = [t - ticks[0] for t in ticks]
            # Each reading rounds to a tick, and the first sample's own instant is unknown.
            assert max(abs(a - b) for a, b in zip(seen, expected, strict=True)) <= 1.0 + 1e-9
            assert seen[-1] >= 0.9 * expected[-1]  # 23 replies of 0.08 ms: 7 ticks


def test_the_timing_record_is_when_each_servo_sampled_and_took_its_goal(tmp_path: Path) -> None:
    """The truth of a fitted read delay: each servo's sample where deploy.schedule places it.

    A BULK_READ of the runtime's feedback span arriving at ``now``: servo k samples the added
    read latency, the instruction's wire time and its turn later, the schedule's offsets
    (``runtime_schedule``); a SYNC_WRITE of goals takes effect at its last byte. Reads and
    writes of other registers are not recorded. Driven without the pty, at chosen instants.
    """
    latency = 0.003
    vbus = VirtualBus(record_timing=True, read_latency=latency, usb_latency=0.0)
    for i in spec.SERVO_IDS:
        vbus.poke(i, p.RETURN_DELAY_TIME, 0)  # as hantr-deploy programs it
    now = time.monotonic() + 1.0
    span = [(i, FEEDBACK_SPAN[0], FEEDBACK_LENGTH) for i in spec.SERVO_IDS]
    vbus.receive(p.bulk_read_packet(span), now)
    vbus.receive(p.bulk_read_packet([(0, p.MODEL_NUMBER.address, 2)]), now + 0.01)
    goals = {i: p.GOAL_POSITION.encode(512) for i in spec.SERVO_IDS}
    vbus.receive(p.sync_write_packet(p.GOAL_POSITION.address, goals), now + 0.02)
    vbus.receive(p.sync_write_packet(p.MOVING_SPEED.address, goals), now + 0.03)

    wire = p.WireTiming(vbus.baud, 0.0, 0.0)
    sched = runtime_schedule(timing=wire, length=FEEDBACK_LENGTH)
    cmd = wire.wire_time(p.packet_size(1 + 3 * spec.NUM_JOINTS))
    (reads,) = vbus.timing.reads
    expected = now + latency + cmd + sched.read - sched.read.min()
    assert np.max(np.abs(reads - expected)) <= TIMING_TOLERANCE
    sync = wire.sync_write_time(spec.NUM_JOINTS, p.GOAL_POSITION.size)
    assert vbus.timing.writes == pytest.approx([now + 0.02 + sync], abs=TIMING_TOLERANCE)

    # Saved whole (atomically), loaded as arrays; off by default.
    vbus.timing.save(tmp_path / "timing.npz")
    got_reads, got_writes = load_timing_record(tmp_path / "timing.npz")
    assert got_reads.shape == (1, spec.NUM_JOINTS) and np.array_equal(got_reads[0], reads)
    assert np.array_equal(got_writes, vbus.timing.writes)
    assert VirtualBus().timing is None
