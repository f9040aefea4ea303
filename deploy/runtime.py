"""The robot's control loop: start-up, a fixed-rate loop around a controller, orderly shutdown.

:class:`Runtime` drives HAntR's 24 AX-12A servos through :class:`deploy.bus.Bus`:

1. **Start-up** (:meth:`Runtime.startup`): ping all 24 servos (:class:`MissingServos` names the
   silent ones with their leg and joint), set Return Delay Time and Status Return Level, probe
   BULK_READ, read every servo once and check temperature and supply voltage
   (:class:`StartupError`), write the present pose as the goal, torque on, and ramp to the
   controller's home pose over ``home_ramp_time`` (about 2 s).
2. **Loop** (:meth:`Runtime.loop`) at ``rate`` Hz on ``time.monotonic()``, on one of the bus
   schedules of :mod:`deploy.schedule` (``bus_schedule``):

   - ``runtime`` (default): read the servos (:class:`deploy.feedback.FeedbackReader`: one
     BULK_READ, or single READs with every leg's Femur each cycle), ask
     :class:`deploy.safety.SafetyMonitor` whether to run, hold or stop, run the
     :class:`deploy.controllers.Controller`, pass its goal through the one
     :class:`deploy.safety.SafetyFilter`, SYNC_WRITE the goal ticks;
   - ``thesis``: decide on the last cycle's reading as above, then servo by servo, Femurs
     first, WRITE its goal and READ it right after (thesis 3.2.3, 4.2.1), so the reading shows
     the regulating error before the servo removes it;

   then log a CSV row (:mod:`deploy.csvlog`) and sleep to the next deadline. A cycle that ends
   after its deadline counts as an overrun and the schedule restarts from now (no burst of
   catch-up cycles).
3. **Shutdown** (:meth:`Runtime.shutdown`), always (end of the run, Ctrl-C, SIGTERM, a safety
   stop, an exception): ramp to the sit pose, torque off. A second Ctrl-C skips the ramp.

With an IMU (:mod:`deploy.imu`, ``imu=``) each cycle also polls it, without waiting (it has its
own port, so the servo bus is not delayed); start-up waits for its first sample; the safety
monitor judges its data too: stale data hold, a torso tilted beyond ``limits.max_tilt`` stops,
which sits the robot down through the shutdown above.

Poses come from one source each: home is the controller's (:func:`deploy.controllers.home_pose`
unless it brings its own: a bundle's ``default_pose``, the gait's first goal); sit is
:func:`deploy.controllers.sit_pose`. The goal ticks a cycle writes are computed once and are the
next cycle's ``ControlInput.goal_ticks``.

numpy, pyserial (through the bus) and :mod:`hantr_rl` (spec, kinematics_np, gait_np) only.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from hantr_rl import spec

from . import protocol as p
from . import schedule as bus_schedule
from .bus import Bus, BusError
from .controllers import ControlInput, Controller, sit_pose
from .csvlog import CsvLog
from .feedback import FeedbackReader, Reading
from .imu import ImuReader
from .safety import Action, Assessment, SafetyFilter, SafetyLimits, SafetyMonitor, describe_servos

log = logging.getLogger(__name__)

DEFAULT_RATE_HZ: Final = 50.0
"""Control rate [Hz]: the simulated environment's (``LocomotionConfig.ctrl_dt`` = 20 ms); the
thesis writes both "50 Hz" and "50 ms a loop" (``spec.CONTROL_PERIOD``)."""
HOME_RAMP_TIME: Final = 2.0
"""Time to ramp from the power-on pose to home [s]."""
SIT_RAMP_TIME: Final = 2.0
"""Time to ramp to the sit pose at shutdown [s]."""
READ_BUDGET: Final = 0.6
"""Share of the control period the loop may spend reading servos [-]; the rest is compute,
the goal SYNC_WRITE and slack for a non-real-time OS (the thesis's reason for its margin)."""


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------
class StartupError(RuntimeError):
    """The robot cannot be started; the message says what to fix."""


class MissingServos(StartupError):
    """Servos that did not answer PING at start-up.

    Attributes:
        ids: the silent servo IDs, sorted.
    """

    def __init__(self, ids: Sequence[int]) -> None:
        self.ids = tuple(sorted(int(i) for i in ids))
        super().__init__(
            f"servos {describe_servos(self.ids)} do not answer PING: check that they are"
            " powered and cabled, and their ID and baud rate (servo ID = 4 * leg + joint)"
        )


class SafetyStop(RuntimeError):
    """The safety monitor ended the run; the runtime sits down and switches torque off."""


# --------------------------------------------------------------------------------------------
# The runtime
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RuntimeConfig:
    """How the runtime runs.

    Attributes:
        rate: control rate [Hz].
        home_ramp_time: ramp from the power-on pose to home [s].
        sit_ramp_time: ramp to sit at shutdown [s].
        return_delay: Return Delay Time to program [s] (0 is fastest), None to leave it.
        status_return_level: Status Return Level to program (1: servos answer reads only, so
            writes cost no reply), None to leave it.
        use_bulk_read: True/False to force, None to probe at start-up.
        read_budget: share of the period for single READs [-].
        bus_schedule: ``"runtime"`` (read, decide, SYNC_WRITE) or ``"thesis"`` (decide, then
            each servo's WRITE and READ in turn, Femurs first; 24 servos take about 48 ms, so
            it needs a rate of at most 20 Hz, the thesis's 50 ms loop). See
            :mod:`deploy.schedule`; a bundle's thresholds say which one they were made for.
        command: velocity command (vx [m/s], vy [m/s], yaw rate [rad/s]).
        dry_run: never switch torque on or write goals; print what would be commanded.
        print_every: dry-run print interval [s].
        limits: the safety limits.
        sit: the sit pose (24,) [rad]; None: :func:`sit_pose`.
    """

    rate: float = DEFAULT_RATE_HZ
    home_ramp_time: float = HOME_RAMP_TIME
    sit_ramp_time: float = SIT_RAMP_TIME
    return_delay: float | None = 0.0
    status_return_level: int | None = 1
    use_bulk_read: bool | None = None
    read_budget: float = READ_BUDGET
    bus_schedule: str = "runtime"
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dry_run: bool = False
    print_every: float = 0.5
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    sit: np.ndarray | None = None

    def __post_init__(self) -> None:
        """Validate; errors say what to fix."""
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"rate must be a positive number of Hz, got {self.rate}")
        if self.home_ramp_time < 0 or self.sit_ramp_time < 0:
            raise ValueError("ramp times must be >= 0 seconds")
        if not 0 < self.read_budget <= 1:
            raise ValueError(
                f"read_budget is a share of the period in (0, 1], got {self.read_budget}"
            )
        if len(self.command) != 3 or not all(math.isfinite(c) for c in self.command):
            raise ValueError(f"command must be 3 finite numbers (vx, vy, yaw), got {self.command}")
        if self.status_return_level is not None:
            p.STATUS_RETURN_LEVEL.check(self.status_return_level)
            if self.status_return_level == 0:
                raise ValueError("status_return_level 0 silences READs: the runtime needs 1 or 2")
        try:
            self.schedule  # noqa: B018 - validates the schedule at this rate
        except ValueError as exc:
            msg = f"bus_schedule {self.bus_schedule!r} at {self.rate:g} Hz: {exc}"
            raise ValueError(msg) from None

    @property
    def schedule(self) -> bus_schedule.BusSchedule:
        """The bus schedule model of this loop (:func:`deploy.schedule.named`)."""
        return bus_schedule.named(self.bus_schedule, self.period)

    @property
    def period(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate


@dataclass
class RunSummary:
    """What a run did.

    Attributes:
        cycles: control cycles (ramps included).
        overruns: cycles that ended after their deadline.
        holds: cycles that held the last safe goal.
        max_cycle_s: longest cycle [s].
        mean_compute_s: mean controller + safety time per cycle [s].
        stop_reason: why the loop ended (``"duration"``, ``"interrupted"``, a safety reason,
            an exception).
        warnings: distinct safety warnings seen.
        read_failures: failed reads.
        bulk_read: whether BULK_READ was used.
    """

    cycles: int = 0
    overruns: int = 0
    holds: int = 0
    max_cycle_s: float = 0.0
    mean_compute_s: float = 0.0
    stop_reason: str = ""
    warnings: list[str] = field(default_factory=list)
    read_failures: int = 0
    bulk_read: bool = False


class Runtime:
    """Start-up, control loop and shutdown of HAntR on one bus (see the module docstring).

    Args:
        bus: an open :class:`deploy.bus.Bus`.
        controller: the :class:`Controller` to run.
        config: the runtime configuration.
        log: a CSV log, or None.
        ids: servo IDs in joint order (default 0..23).
        clock: monotonic clock [s].
        sleep: sleep function [s].
        out: where dry-run and status lines go.
        imu: the IMU (:class:`deploy.imu.Mti`, configured and measuring), polled every cycle
            and judged by the safety monitor; on the same clock as ``clock``.
    """

    def __init__(
        self,
        bus: Bus,
        controller: Controller,
        config: RuntimeConfig | None = None,
        *,
        log: CsvLog | None = None,
        ids: Sequence[int] = spec.SERVO_IDS,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        out: Callable[[str], None] = print,
        imu: ImuReader | None = None,
    ) -> None:
        self.bus = bus
        self.imu = imu
        self.controller = controller
        self.config = config or RuntimeConfig()
        self.log = log
        self.ids = tuple(ids)
        if len(self.ids) != spec.NUM_JOINTS:
            raise ValueError(f"need {spec.NUM_JOINTS} servo IDs, got {len(self.ids)}")
        self.clock, self.sleep, self.out = clock, sleep, out
        self.period = self.config.period
        self._schedule = self.config.schedule
        self.filter = SafetyFilter(self.config.limits, self.period)
        # The controller's goals in the loop; ramps and poses are always rate-limited.
        self._rate_limited = bool(getattr(controller, "rate_limited", True))
        self.monitor = SafetyMonitor(self.config.limits)
        self.sit = sit_pose() if self.config.sit is None else np.asarray(self.config.sit, float)
        self.summary = RunSummary()
        self.reader: FeedbackReader | None = None
        self.reading: Reading | None = None
        self._goal_ticks: np.ndarray | None = None  # what the last cycle wrote (24,) [ticks]
        self.phase = "idle"
        self.torque_on = False
        self._command = np.asarray(self.config.command, dtype=float)
        self._stop = threading.Event()
        self._hurry = threading.Event()
        self._next = 0.0
        self._compute_total = 0.0
        self._last_print = -math.inf

    # -- stop requests ---------------------------------------------------------------------------
    def request_stop(self) -> None:
        """End the loop at the next cycle and shut down; a second request skips the sit ramp."""
        if self._stop.is_set():
            self._hurry.set()
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        """Whether :meth:`request_stop` was called."""
        return self._stop.is_set()

    # -- the whole run -----------------------------------------------------------------------------
    def run(self, duration: float | None = None) -> RunSummary:
        """Start up, run the controller for ``duration`` seconds (None: until stopped), shut down.

        Shutdown (sit, torque off) happens whatever ends the run. A :class:`SafetyStop` and a
        Ctrl-C end the run normally (see :attr:`RunSummary.stop_reason`); start-up errors and
        other exceptions propagate after the shutdown.
        """
        try:
            self.startup()
            self.loop(duration)
        except KeyboardInterrupt:
            self.summary.stop_reason = "interrupted"
            self._stop.set()
        except SafetyStop as exc:
            self.summary.stop_reason = f"safety stop: {exc}"
            self.out(f"hantr-deploy: safety stop: {exc}")
        except BaseException as exc:
            self.summary.stop_reason = f"{type(exc).__name__}: {exc}"
            raise
        finally:
            try:
                self.shutdown()
            except KeyboardInterrupt:
                self._hurry.set()
                self._torque_off()
        return self.summary

    # -- start-up ----------------------------------------------------------------------------------
    def startup(self) -> Reading:
        """Ping, configure, check, torque on, ramp home (see the module docstring)."""
        cfg, bus = self.config, self.bus
        self.phase = "startup"
        found = bus.scan(self.ids)
        missing = [sid for sid in self.ids if sid not in found]
        for sid in list(missing):  # one more, patient, try before giving up on a servo
            try:
                bus.ping(sid)
                missing.remove(sid)
            except BusError:
                pass
        if missing:
            raise MissingServos(missing)
        if cfg.return_delay is not None:
            bus.set_return_delay(cfg.return_delay)
        if cfg.status_return_level is not None:
            bus.set_status_return_level(cfg.status_return_level)
        # Temperature and voltage flags must not hide the data: the monitor judges the values.
        bus.ignored_errors |= p.StatusError.OVERHEATING | p.StatusError.INPUT_VOLTAGE
        bulk = cfg.use_bulk_read
        if cfg.bus_schedule == "thesis":
            bulk = False  # the thesis's loop reads each servo right after its WRITE
        elif bulk is None:
            bulk = bus.supports_bulk_read(self.ids[0])
        self.summary.bulk_read = bool(bulk)
        self.reader = FeedbackReader(
            bus,
            self.ids,
            cfg.read_budget * self.period,
            bulk=bulk,
            period=self.period,
            clock=self.clock,
        )
        reading = self._read_everything()
        self._wait_for_imu()
        verdict = self._assess(np.zeros(len(self.ids)), reading)
        if verdict.action is Action.STOP:
            raise StartupError("; ".join(verdict.reasons))
        self._note_warnings(verdict)
        self.filter.reset(reading.present_q)
        self._goal_ticks = self.filter.goal_ticks()
        self.reading = reading
        if not cfg.dry_run:
            # Goal = where each servo already is (clipped into the limits) before torque on, so
            # enabling torque does not jump; then ramp to the controller's home.
            bus.write_goal_positions(dict(zip(self.ids, self._goal_ticks.tolist(), strict=True)))
            bus.write(p.BROADCAST_ID, p.TORQUE_ENABLE.address, bytes((1,)))
            self.torque_on = True
            self._ramp(self.controller.home, cfg.home_ramp_time, "home")
        self.controller.reset(self.reading.present_q)
        return self.reading

    def _read_everything(self, attempts: int = 3) -> Reading:
        """One good reading of every servo, READ by READ, retried; raises StartupError."""
        assert self.reader is not None
        reading = None
        missing: list[int] = list(self.ids)
        for _ in range(attempts):
            reading = self.reader.read(missing)
            missing = [sid for k, sid in enumerate(self.ids) if not np.isfinite(reading.age[k])]
            if not missing:
                return reading
        raise StartupError(
            f"servos {describe_servos(missing)} answer PING but not READ of their present"
            " state: check the bus for noise and the Status Return Level"
        )

    def _wait_for_imu(self) -> None:
        """Poll the IMU until its data are fresh, at most ``limits.imu_stop_after`` seconds.

        A silent IMU is then judged by the start-up assessment (a stop, so a StartupError).
        """
        if self.imu is None:
            return
        lim = self.config.limits
        end = self.clock() + lim.imu_stop_after
        self.imu.poll()
        while self.imu.age > lim.imu_hold_after and self.clock() < end:
            self.sleep(min(self.period, 0.01))
            self.imu.poll()

    def _assess(self, staleness: np.ndarray, reading: Reading) -> Assessment:
        """The safety monitor's verdict on servo feedback and, with an IMU, its last poll."""
        imu_age = tilt = None
        if self.imu is not None:
            imu_age = self.imu.age
            latest = self.imu.latest
            tilt = None if latest is None else latest.tilt
        return self.monitor.assess(
            staleness, reading.temperature, reading.voltage, imu_age=imu_age, tilt=tilt
        )

    # -- the loop ----------------------------------------------------------------------------------
    def loop(self, duration: float | None = None) -> None:
        """Run the controller until ``duration`` [s] passes or a stop is requested.

        Raises:
            SafetyStop: the safety monitor says stop.
        """
        self.phase = "run"
        t_end = math.inf if duration is None else self.clock() + duration
        self._next = self.clock()
        while not self._stop.is_set():
            if self.clock() >= t_end:
                self.summary.stop_reason = self.summary.stop_reason or "duration"
                return
            self._cycle(self._control)
        self.summary.stop_reason = self.summary.stop_reason or "interrupted"

    def _control(self, reading: Reading) -> tuple[np.ndarray, str, str]:
        verdict = self._assess(reading.staleness, reading)
        self._note_warnings(verdict)
        if verdict.action is Action.STOP:
            raise SafetyStop("; ".join(verdict.reasons))
        if verdict.action is Action.HOLD:
            self.summary.holds += 1
            return self.filter.last, "hold", verdict.reasons[0]
        inp = ControlInput(
            t=reading.t,
            period=self.period,
            reading=reading,
            goal_ticks=self._goal_ticks,
            command=self._command,
        )
        return np.asarray(self.controller.act(inp), dtype=float), "run", ""

    def _cycle(
        self,
        decide: Callable[[Reading], tuple[np.ndarray, str, str]],
        *,
        tolerate_bus_errors: bool = False,
    ) -> None:
        """One cycle: read, decide, filter, write, log, sleep to the deadline."""
        assert self.reader is not None
        thesis = self.config.bus_schedule == "thesis"
        t0 = self.clock()
        if thesis:  # decide on the last cycle's reading, then write and read servo by servo
            assert self.reading is not None
            reading = self.reading
        else:
            reading = self.reader.read()
            self.reading = reading
        if self.imu is not None:
            self.imu.poll()  # never waits: what the MTi's own port holds
        t_read = self.clock()
        goal, action, note = decide(reading)
        safe = self.filter.filter(goal, rate_limited=self._rate_limited)
        ticks = self.filter.goal_ticks()
        self._goal_ticks = ticks  # once a cycle: also the next cycle's ControlInput.goal_ticks
        t_compute = self.clock()
        goals = dict(zip(self.ids, ticks.tolist(), strict=True))
        if thesis:
            if self.config.dry_run:
                self.reading = self.reader.read(self.ids)
            else:  # failed transactions are counted by the reader, never raised
                self.reading = self.reader.write_then_read(goals, self._schedule.order)
        elif not self.config.dry_run:
            try:
                self.bus.write_goal_positions(goals)
            except BusError:
                if not tolerate_bus_errors:
                    raise
        if self.config.dry_run and t_compute - self._last_print >= self.config.print_every:
            self._last_print = t_compute
            self.out(
                f"{self.phase} t={t0:.2f} would command [deg]: "
                + " ".join(f"{v:.0f}" for v in np.degrees(safe))
            )
        t_done = self.clock()
        compute = t_compute - t_read
        self._compute_total += compute
        s = self.summary
        s.cycles += 1
        s.read_failures = self.reader.failures
        s.mean_compute_s = self._compute_total / s.cycles
        if self.log is not None:
            self.log.row(
                t=t0,
                phase=self.phase,
                cycle=s.cycles,
                cycle_s=t_done - t0,
                compute_s=compute,
                bus_s=(t_read - t0) + (t_done - t_compute),
                overruns=s.overruns,
                action=action,
                goal=safe,
                reading=reading,
                note=note,
            )
        self._next += self.period
        now = self.clock()
        s.max_cycle_s = max(s.max_cycle_s, now - t0)
        if now > self._next:
            s.overruns += 1
            self._next = now  # restart the schedule: no burst of catch-up cycles
        else:
            self.sleep(self._next - now)

    def _note_warnings(self, verdict: Assessment) -> None:
        for w in verdict.warnings:
            if w not in self.summary.warnings:
                self.summary.warnings.append(w)
                self.out(f"hantr-deploy: warning: {w}")

    # -- ramps and poses ---------------------------------------------------------------------------
    def _ramp(
        self, pose: np.ndarray, duration: float, phase: str, *, tolerate_bus_errors: bool = False
    ) -> None:
        """Move the goal smoothly from the last safe goal to ``pose`` over ``duration``.

        Outside the shutdown ramp (``phase == "sit"``) the safety monitor still decides: a stale
        servo holds the ramp, a stop raises :class:`SafetyStop`; a stop request ends the ramp.
        """
        self.phase = phase
        start = self.filter.last
        pose = np.asarray(pose, dtype=float)
        n = max(1, int(math.ceil(duration / self.period)))
        # The rate limit may need a few more cycles than the ramp; bound them.
        slowest = float(np.max(np.abs(pose - start) / self.filter.limits.max_rate))
        extra = int(math.ceil(slowest / self.period)) + 1
        shutting_down = phase == "sit"
        self._next = self.clock()
        k = 0
        while k < n + extra:
            if self._hurry.is_set() or (not shutting_down and self._stop.is_set()):
                return
            s = min(1.0, (k + 1) / n)
            target = start + (pose - start) * (s * s * (3.0 - 2.0 * s))  # smoothstep
            held = self._ramp_cycle(target, phase, shutting_down, tolerate_bus_errors)
            k += not held
            if k >= n and np.allclose(self.filter.last, self.filter.limits.clip(pose), atol=1e-9):
                return

    def _ramp_cycle(
        self, target: np.ndarray, phase: str, shutting_down: bool, tolerate_bus_errors: bool
    ) -> bool:
        """One ramp cycle toward ``target``; True when the safety monitor held it instead."""
        held = False

        def decide(r: Reading) -> tuple[np.ndarray, str, str]:
            nonlocal held
            if shutting_down:
                return target, phase, ""
            verdict = self._assess(r.staleness, r)
            self._note_warnings(verdict)
            if verdict.action is Action.STOP:
                raise SafetyStop("; ".join(verdict.reasons))
            if verdict.action is Action.HOLD:
                held = True
                self.summary.holds += 1
                return self.filter.last, "hold", verdict.reasons[0]
            return target, phase, ""

        self._cycle(decide, tolerate_bus_errors=tolerate_bus_errors)
        return held

    # -- shutdown ----------------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Ramp to sit (unless in a hurry or never started), then torque off; no BusError."""
        if self.torque_on and self.reader is not None and not self._hurry.is_set():
            try:
                self._ramp(self.sit, self.config.sit_ramp_time, "sit", tolerate_bus_errors=True)
            except BusError as exc:  # pragma: no cover - the ramp tolerates bus errors
                log.warning("sit ramp failed: %s", exc)
        self._torque_off()
        self.phase = "off"

    def _torque_off(self) -> None:
        if self.config.dry_run:
            return
        # Broadcast, unanswered: reaches every servo that still listens; sent twice so one
        # garbled packet does not leave a servo powered.
        for _ in range(2):
            try:
                self.bus.write(p.BROADCAST_ID, p.TORQUE_ENABLE.address, bytes((0,)))
            except BusError as exc:
                log.warning("torque off failed: %s", exc)
        self.torque_on = False


@contextmanager
def stop_on_signals(runtime: Runtime) -> Iterator[None]:
    """While active, SIGINT and SIGTERM request an orderly stop instead of raising.

    The loop then ends at a cycle boundary (the CSV log stays whole) and shuts down; a second
    signal skips the sit ramp. Only in the main thread (elsewhere signals cannot be caught).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(_signum: int, _frame: object) -> None:
        runtime.request_stop()

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
