"""One goal sequence through the simulator and through the runtime: the same regulating errors.

The strike signal is the regulating error ``goal - present`` [ticks], and its size depends on
when, within a control cycle, each goal is written and each position read (:mod:`deploy.schedule`).
The simulator models that timing (``LocomotionConfig.bus_schedule``); the runtime
(:mod:`deploy.runtime`) lives it on the wall clock. This file replays one goal sequence, the home
pose with two opposite legs lifted and swinging in the air, through both, on each bus schedule:

- the simulator: :class:`envs.batch_env.BatchLocomotion` with ``joint_absolute`` actions, no
  domain randomisation, no reading noise, the schedule at its control period; the error is the
  observation's ``regulating_error`` segment;
- the runtime: :class:`deploy.runtime.Runtime` on :class:`envs.virtual_robot.VirtualRobot` (the
  same MuJoCo model and servo law behind a virtual AX-12A bus on a pty, on the wall clock), with
  a controller that replays the sequence; the error is the goal it sent the cycle before minus
  the reading it is given.

Both stand still on the home pose for :data:`SETTLE_TIME` before the compared motion, so each
starts it from rest on the same pose: the simulator's reset drops the robot 2 mm onto its feet,
the runtime's start-up sags it with torque off and ramps it home. The goals are whole ticks, so
the simulator's servo law follows exactly the goal the runtime writes.

:func:`measure` prints the figures quoted in the tolerances' docstrings::

    .venv/bin/python -c "import sys; sys.path.insert(0, 'tests'); import test_sim_vs_runtime as t;
    [print(t.measure(s)) for s in t.RATES]"
"""

from __future__ import annotations

import csv
import functools
import io
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
import pytest

from deploy import schedule as bus_schedule
from deploy.bus import Bus
from deploy.controllers import ControlInput, home_pose
from deploy.csvlog import CsvLog
from deploy.priority import raised_priority
from deploy.runtime import Runtime, RuntimeConfig
from envs.batch_env import BatchLocomotion
from envs.gait_policy import layout_slices
from envs.locomotion import LocomotionConfig, NoiseConfig, RandomizationConfig
from envs.virtual_robot import MujocoBackend, VirtualRobot
from hantr_rl import spec

pytestmark = pytest.mark.realtime  # the runtime's side runs on the wall clock: see conftest

Schedule = Literal["runtime", "thesis"]
RATES: Final[dict[Schedule, float]] = {"runtime": 50.0, "thesis": 20.0}
"""Control rate of each bus schedule [Hz]: the runtime's default loop, and the thesis's 50 ms
(its 24 WRITE-then-READ slots need most of it)."""
SETTLE_TIME: Final = 0.6
"""Standing still on the home pose before the compared motion [s]: both sides come to rest."""
LIFT_TIME: Final = 0.4
"""Smoothstep from home to the lifted pose [s]."""
SWING_TIME: Final = 2.0
"""Sinusoidal swing of the lifted legs [s]."""
SWING_LEGS: Final = (0, 3)
"""Legs lifted and swung: two opposite ones, so the other four hold the torso level."""
LIFT: Final = {spec.FEMUR: 0.6}
"""Joint offsets from home of a lifted leg [rad]: the Femur raises the foot about 6 cm."""
SWING_AMPLITUDE: Final = {spec.COXA: 0.5, spec.FEMUR: 0.4, spec.TIBIA: 0.5}
"""Swing amplitude per joint [rad]: up to 3.9 rad/s at :data:`SWING_FREQUENCY`, inside the
runtime's rate limit (the no-load speed), for errors of tens of ticks."""
SWING_FREQUENCY: Final = 1.25
"""[Hz]."""
HOME_RAMP_TIME: Final = 0.2
"""The runtime's start-up ramp [s]: it starts on the home keyframe, so there is little to ramp."""

PHYSICS_TOLERANCE: Final = 1.0
"""How far the virtual robot's errors may lie from the simulator's on the same instants [ticks].

The rounding of both readings to whole ticks: the MuJoCo model, the AX-12A torque law and its
11.1 V supply are the same on both sides. Measured: max 1 tick, rms 0.06 (50 Hz) and 0.07
(20 Hz), 0.4 and 0.5 % of the readings off by one. While the backend still slewed its goal at
the no-load speed under Moving Speed 0, it was 4 and 5 ticks (rms 1.0 and 1.5, errors 13 and
9 % larger)."""
TICK_TOLERANCE: Final = 6.0
"""How far a runtime reading's error may lie from the simulator's [ticks].

:data:`PHYSICS_TOLERANCE`, and what the wall clock adds at the swing's peak speed (3.9 rad/s,
0.76 tick per millisecond of timing):

- the virtual bus samples every servo of a BULK_READ when the instruction arrives, 0.8 to
  4.0 ms before the servo's turn that :func:`deploy.schedule.runtime_schedule` models: up to
  2 ticks, most for the last IDs (measured on simulated time; it scales the errors by 1.06);
- the virtual robot serves a BULK_READ slower than the wire model (the physics since the last
  instruction, 2.3 ms of CPU for 15 ms simulated, and 24 replies in Python, 3.9 ms, at load
  average 3.5): the runtime's read took 7 to 14 ms (5th to 95th percentile, median 9) at load
  average 2, median 20 ms at 6, where the wire model says 5.2 ms, so its SYNC_WRITE came 2 to
  4 ms later than modelled: up to 3 ticks (a scale of 1.06 to 1.13 on simulated time);
- the virtual robot's 2 ms physics steps on the wall clock, and the jitter of the loop's
  cycles (15 to 97 ms at 50 Hz, median 20 to 25 ms, on the 2-core machine under load).

At 20 Hz the error is read right after its own write, when the goal step is most of it, and
none of this matters much; but there the loop's 24 WRITE-then-READ transactions took 44 to
80 ms on the loaded machine, so its cycles ran 47 to 109 ms (median up to 75 ms) against the
simulator's 50 ms, and the servos settled further between writes.

Measured over the motion's cycles in 12 runs per schedule (load average 2 to 4.5): 50 Hz, max
|difference| 6 to 14 ticks, rms 0.7 to 1.8, 0.8 to 6.7 % of the worst servo's readings beyond
6 ticks; 20 Hz, max 2 to 12, rms 0.4 to 1.4, 0 to 6.2 %. The simulator's errors peak at 21
ticks (50 Hz) and 46 ticks (20 Hz).
"""
OUTLIER_SHARE: Final = 0.1
"""Share of a servo's readings that may lie beyond :data:`TICK_TOLERANCE`: the cycles the
operating system stretched, or within which it delayed the read or the write."""
GAIN_TOLERANCE: Final = 0.25
"""Largest relative scale between the runtime's errors and the simulator's [-].

The gain is the least-squares factor ``sum(rt * sim) / sum(sim^2)`` over every servo and
compared cycle. Measured: 1.06 to 1.22 at 50 Hz (the virtual bus's early samples and late
replies above, which shorten the time the servos get between write and read), 0.90 to 1.02 at
20 Hz (cycles longer than 50 ms give them more).
"""
MIN_PEAK_ERROR: Final = 15.0
"""Peak error the simulator must show on every swung servo [ticks], so that agreement within
:data:`TICK_TOLERANCE` says something: two and a half times it (the simulator shows 18 to 21
at 50 Hz, 38 to 46 at 20 Hz)."""


def goal_sequence(period: float) -> np.ndarray:
    """The replayed goals, (cycles, 24) [rad] in whole ticks, one row a cycle of ``period`` [s].

    Home for :data:`SETTLE_TIME`, a smoothstep lift of :data:`SWING_LEGS`, then their swing.
    """
    home = home_pose()
    n_settle = round(SETTLE_TIME / period)
    n_lift = round(LIFT_TIME / period)
    n_swing = round(SWING_TIME / period)
    lift = np.zeros(spec.NUM_JOINTS)
    amplitude = np.zeros(spec.NUM_JOINTS)
    for leg in SWING_LEGS:
        for joint, value in LIFT.items():
            lift[spec.servo_id(leg, joint)] = value
        for joint, value in SWING_AMPLITUDE.items():
            amplitude[spec.servo_id(leg, joint)] = value
    rows = [home] * n_settle
    for k in range(1, n_lift + 1):
        s = k / n_lift
        rows.append(home + lift * (s * s * (3.0 - 2.0 * s)))
    for k in range(1, n_swing + 1):
        phase = 2.0 * math.pi * SWING_FREQUENCY * k * period
        rows.append(home + lift + amplitude * math.sin(phase))
    return spec.ticks_to_rad(spec.rad_to_ticks(np.array(rows)))


def swung_servos() -> list[int]:
    """Servo IDs :func:`goal_sequence` swings."""
    return [spec.servo_id(leg, joint) for leg in SWING_LEGS for joint in SWING_AMPLITUDE]


def compared(period: float) -> slice:
    """The cycles compared: the motion, after the settling."""
    return slice(round(SETTLE_TIME / period), None)


# --------------------------------------------------------------------------------------------
# Side 1: the simulator
# --------------------------------------------------------------------------------------------
@functools.cache
def simulated_errors(schedule: Schedule) -> np.ndarray:
    """Regulating errors (cycles, 24) [ticks] the simulator's observation carries.

    Row ``k`` is the observation after the control step that applied ``goals[k]`` of
    :func:`goal_sequence`: that goal minus the reading the bus schedule takes within the step.
    Deterministic, so computed once per schedule (read-only).
    """
    goals = goal_sequence(1.0 / RATES[schedule])
    cfg = LocomotionConfig(
        ctrl_dt=1.0 / RATES[schedule],
        bus_schedule=schedule,
        action_mode="joint_absolute",
        episode_length=len(goals) + 1,
        init_joint_noise=0.0,
        init_yaw=0.0,
        noise=NoiseConfig(joint_ticks=0.0, gyro=0.0, gravity=0.0),
        randomization=RandomizationConfig(enabled=False),
    )
    env = BatchLocomotion(1, config=cfg, nthread=1, seed=0)
    error, scale = layout_slices(env.task.observation_layout())["regulating_error"]
    env.reset()
    rows = []
    for goal in goals:
        res = env.step(goal[None, :])
        assert res.done[0] == 0, "the simulated robot fell or its episode ended"
        rows.append(np.rint(res.obs["state"][0, error] / scale))
    out = np.array(rows)
    out.setflags(write=False)
    return out


def backend_errors(schedule: Schedule) -> np.ndarray:
    """The virtual robot's physics driven at the schedule's own instants, on simulated time.

    :class:`envs.virtual_robot.MujocoBackend` alone, without the bus or the wall clock: each
    servo's goal is set (at the speed the virtual bus passes on for Moving Speed 0) in the
    physics step :func:`deploy.schedule.sim_timing` says, and each reading interpolated as
    :func:`deploy.schedule.read_weights` says, as the simulator does. Rows as
    :func:`simulated_errors`'s [ticks].
    """
    period = 1.0 / RATES[schedule]
    goals = goal_sequence(period)
    backend = MujocoBackend(initial="home")
    dt = backend.timestep
    n = round(period / dt)
    timing = bus_schedule.sim_timing(bus_schedule.named(schedule, period), dt)
    weights = bus_schedule.read_weights(np, timing.read_position, n)  # (n + 1, 24)

    def positions() -> np.ndarray:
        return np.array([backend.present(i).position for i in spec.SERVO_IDS])

    def set_goals(goal: np.ndarray) -> None:
        for i in spec.SERVO_IDS:
            backend.set_goal(i, float(goal[i]), spec.AX12_NO_LOAD_SPEED)

    set_goals(goals[0])
    for i in spec.SERVO_IDS:
        backend.set_torque_enable(i, True)
    previous = goals[0]
    rows = []
    for goal in goals:
        reading = weights[0] * positions()
        for k in range(n):
            set_goals(bus_schedule.goals_in_substep(np, timing.write_substep, k, goal, previous))
            backend.step(dt)
            reading += weights[k + 1] * positions()
        rows.append(spec.rad_to_ticks(goal) - spec.rad_to_ticks(reading))
        previous = goal
    return np.array(rows, dtype=float)


# --------------------------------------------------------------------------------------------
# Side 2: the runtime on the MuJoCo virtual robot
# --------------------------------------------------------------------------------------------
class Replay:
    """A :class:`deploy.controllers.Controller` that sends ``goals`` (cycles, 24) one row a cycle.

    It records what each cycle shows it: the goal ticks sent the cycle before minus the present
    ticks read since. Once the last goal has been sent and its reading seen, it calls
    ``on_done`` (the runtime's ``request_stop``: the loop ends after this cycle).
    """

    name = "replay"

    def __init__(self, goals: np.ndarray) -> None:
        self._goals = goals
        self._k = 0
        self.on_done: Callable[[], None] = lambda: None
        self.errors: list[np.ndarray] = []
        self.fresh: list[int] = []

    @property
    def home(self) -> np.ndarray:
        """The first goal (24,) [rad]."""
        return self._goals[0].copy()

    def reset(self, present_q: np.ndarray) -> None:
        """Start from the first goal."""
        self._k = 0
        self.errors.clear()
        self.fresh.clear()

    def act(self, inp: ControlInput) -> np.ndarray:
        """The next goal; the last one again once the sequence is spent."""
        self.errors.append(inp.goal_ticks - inp.reading.present_ticks)
        self.fresh.append(int(np.count_nonzero(inp.reading.fresh)))
        if self._k >= len(self._goals):
            self.on_done()
            return self._goals[-1].copy()
        goal = self._goals[self._k]
        self._k += 1
        return goal.copy()


@dataclass(frozen=True)
class RuntimeRun:
    """What the runtime's side measured.

    Attributes:
        errors: (cycles, 24) [ticks]; row ``k`` shows ``goals[k]``, as the simulator's does.
        intervals: length of the cycle that applied each row's goal (cycles,) [s]: between the
            starts of the cycles in which the controller acted.
        overruns: loop cycles that ended after their deadline.
        holds: cycles the safety monitor held.
        stale: readings in which some servo did not answer.
        lag: wall time the simulation could not keep up with [s].
    """

    errors: np.ndarray
    intervals: np.ndarray
    overruns: int
    holds: int
    stale: int
    lag: float


def runtime_errors(schedule: Schedule, goals: np.ndarray) -> RuntimeRun:
    """Replay ``goals`` through the runtime on the MuJoCo virtual robot, from the home pose."""
    cfg = RuntimeConfig(rate=RATES[schedule], bus_schedule=schedule, home_ramp_time=HOME_RAMP_TIME)
    robot = VirtualRobot(MujocoBackend(initial="home"))
    path = robot.start()
    replay = Replay(goals)
    text = io.StringIO()
    try:
        with Bus.open(path) as bus:
            rt = Runtime(bus, replay, cfg, log=CsvLog(text))
            replay.on_done = rt.request_stop
            try:
                rt.startup()
                before = rt.summary.overruns
                rt.loop(2.0 * len(goals) * cfg.period + 1.0)  # a bound: the replay ends it
                overruns = rt.summary.overruns - before
            finally:
                rt.request_stop()  # the second request: torque off without the sit ramp
                rt.shutdown()
    finally:
        robot.stop()
    # The first reading shows the start-up ramp's last goal; the ones after show the replay's.
    assert len(replay.errors) == len(goals) + 1, "the replay did not run to its end"
    # Each cycle's start, where the runtime reads (the thesis's loop: writes, then reads), over
    # the cycles in which the controller acted.
    rows = list(csv.DictReader(io.StringIO(text.getvalue())))
    starts = [float(r["t"]) for r in rows if r["phase"] == "run" and r["action"] == "run"]
    assert len(starts) == len(replay.errors)
    return RuntimeRun(
        errors=np.array(replay.errors[1:], dtype=float),
        intervals=np.diff(starts),
        overruns=overruns,
        holds=rt.summary.holds,
        stale=sum(n < spec.NUM_JOINTS for n in replay.fresh[1:]),
        lag=robot.backend.lag,
    )


# --------------------------------------------------------------------------------------------
# The comparison
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Agreement:
    """How the runtime's errors compare with the simulator's over the compared cycles.

    Attributes:
        schedule: the bus schedule.
        peak: the simulator's largest |error| per servo (24,) [ticks].
        max_difference: largest |runtime - simulator| [ticks].
        rms_difference: its root mean square over every servo and cycle [ticks].
        beyond: per servo, the share of cycles beyond :data:`TICK_TOLERANCE` (24,) [-].
        gain: least-squares factor from the simulator's errors to the runtime's [-].
        run: the runtime's side.
    """

    schedule: Schedule
    peak: np.ndarray
    max_difference: float
    rms_difference: float
    beyond: np.ndarray
    gain: float
    run: RuntimeRun

    def __str__(self) -> str:
        iv = self.run.intervals
        return (
            f"{self.schedule} at {RATES[self.schedule]:g} Hz: simulator's peak |error|"
            f" {self.peak.max():.0f} ticks; |runtime - simulator| max {self.max_difference:.0f},"
            f" rms {self.rms_difference:.2f} ticks; share beyond {TICK_TOLERANCE:g} ticks, worst"
            f" servo {self.beyond.max():.3f} (servo {int(self.beyond.argmax())}); gain"
            f" {self.gain:.3f}; cycles of {iv.min() * 1e3:.0f} to {iv.max() * 1e3:.0f} ms (median"
            f" {np.median(iv) * 1e3:.0f}), {self.run.overruns} overruns,"
            f" {self.run.holds} holds, {self.run.stale} stale readings, lag {self.run.lag:.3f} s"
        )


def compare(schedule: Schedule, sim: np.ndarray, run: RuntimeRun) -> Agreement:
    """The :class:`Agreement` of the simulator's errors ``sim`` and the runtime's ``run``."""
    window = compared(1.0 / RATES[schedule])
    e, r = sim[window], run.errors[window]
    diff = r - e
    return Agreement(
        schedule=schedule,
        peak=np.abs(e).max(axis=0),
        max_difference=float(np.abs(diff).max()),
        rms_difference=float(np.sqrt(np.mean(diff**2))),
        beyond=np.mean(np.abs(diff) > TICK_TOLERANCE, axis=0),
        gain=float(np.sum(r * e) / np.sum(e * e)),
        run=run,
    )


def measure(schedule: Schedule) -> Agreement:
    """Both sides on ``schedule``; the runtime at the control loop's priority, as in the suite."""
    with raised_priority():
        run = runtime_errors(schedule, goal_sequence(1.0 / RATES[schedule]))
    return compare(schedule, simulated_errors(schedule), run)


@pytest.mark.parametrize("schedule", list(RATES))
def test_virtual_robot_physics_is_the_simulators(schedule: Schedule) -> None:
    """On the schedule's own instants the virtual robot's errors are the simulator's.

    What the real-time test below allows beyond this is the wall clock's.
    """
    window = compared(1.0 / RATES[schedule])
    sim = simulated_errors(schedule)[window]
    diff = backend_errors(schedule)[window] - sim
    assert np.all(np.abs(sim).max(axis=0)[swung_servos()] >= MIN_PEAK_ERROR)
    assert np.abs(diff).max() <= PHYSICS_TOLERANCE, (
        f"max |difference| {np.abs(diff).max():.0f} ticks, rms {np.sqrt(np.mean(diff**2)):.2f}"
    )


@pytest.mark.parametrize("schedule", list(RATES))
def test_simulator_and_runtime_see_the_same_regulating_errors(schedule: Schedule) -> None:
    goals = goal_sequence(1.0 / RATES[schedule])
    result = compare(schedule, simulated_errors(schedule), runtime_errors(schedule, goals))
    # The errors are large enough for the comparison to mean something.
    assert np.all(result.peak[swung_servos()] >= MIN_PEAK_ERROR), str(result)
    # Per servo, the error sequences agree within the tolerance, but for cycles the host upset...
    worst = int(np.argmax(result.beyond))
    assert result.beyond[worst] <= OUTLIER_SHARE, f"servo {worst}: {result}"
    # ...and the runtime's errors are not the simulator's scaled up or down.
    assert abs(result.gain - 1.0) <= GAIN_TOLERANCE, str(result)


CARRY_GAIN = 0.25
"""The carried readings' error (norm over the 24 joints) against the angles midway between two
physics steps, as a share of the last step's angles' (a first-order estimate: measured 0.05 just
after a goal step, where the joints accelerate hardest)."""


def test_a_reading_between_physics_steps_is_the_angle_at_that_instant() -> None:
    """The virtual servos answer with the angle at the asking instant, not the last step's.

    The simulator interpolates each reading to its schedule instant (``read_weights``); the
    virtual robot carries the last step's angle forward by the joint's velocity over the time it
    has not integrated yet. Checked against the state midway between two steps.
    """
    robots = [MujocoBackend(initial="home") for _ in range(2)]
    for b in robots:
        for i in range(spec.NUM_JOINTS):
            b.set_torque_enable(i, True)
            b.set_goal(i, b.goal(i) + (0.3 if i % 2 else -0.3), math.inf)  # swing every joint
    ts = robots[0].timestep
    robots[0].step(5.5 * ts)  # 5 steps integrated, half a step carried
    robots[1].step(6.0 * ts)
    q5 = np.array([robots[0].data.qpos[robots[0].idx.qpos_adr[i]] for i in range(spec.NUM_JOINTS)])
    q6 = np.array([robots[1].data.qpos[robots[1].idx.qpos_adr[i]] for i in range(spec.NUM_JOINTS)])
    midway = 0.5 * (q5 + q6)
    read = np.array([robots[0].present(i).position for i in range(spec.NUM_JOINTS)])
    assert np.count_nonzero(np.abs(q5 - midway) > 1e-4) >= spec.NUM_JOINTS // 2
    assert np.linalg.norm(read - midway) <= CARRY_GAIN * np.linalg.norm(q5 - midway)


def test_the_virtual_robot_starts_a_goal_at_its_write_inside_a_step() -> None:
    """A goal written 0.5 ms into a 2 ms physics step holds the old goal for its first quarter.

    Against the same step taken by hand with :func:`envs.servo.torque_across_write`: the
    virtual robot's bookkeeping of the wall time not yet integrated, bit for bit.
    """
    import mujoco

    from envs.servo import torque_across_write

    robot = MujocoBackend(initial="home", stand=True)
    twin = MujocoBackend(initial="home", stand=True)
    for i in range(spec.NUM_JOINTS):
        robot.set_torque_enable(i, True)
        twin.set_torque_enable(i, True)
    dt = robot.timestep
    old = robot.data.qpos[robot.idx.qpos_adr].copy()
    new = old + 0.1
    robot.step(0.25 * dt)  # under a step: nothing integrated yet, a quarter carried
    for i in range(spec.NUM_JOINTS):
        robot.set_goal(i, float(new[i]), math.inf)
    robot.step(0.75 * dt)  # the rest of the step

    d, idx = twin.data, twin.idx
    q, qd = d.qpos[idx.qpos_adr], d.qvel[idx.dof_adr]
    d.ctrl[idx.actuator_id] = torque_across_write(old, new, 0.25, q, qd, twin.servo)
    mujoco.mj_step(twin.model, d)
    assert np.array_equal(robot.data.qpos, twin.data.qpos)
    assert robot.sim_time == pytest.approx(dt)
