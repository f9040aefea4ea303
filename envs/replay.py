"""A robot's log replayed in the simulator, on a stand or on the floor, for many servos at once.

The servo identification (:mod:`envs.sysid`) asks one question many times: *had the servos
these parameters, what positions would the robot have read?* :class:`StandReplay` answers it for
a batch of candidates at once on MuJoCo's thread-pooled C stepper (``mujoco.batch``), over
segments of the log: each segment starts from the logged positions of its first cycle, replays
the logged goals at their logged instants with the AX-12A torque law
(:func:`envs.servo.servo_torque`) before every physics step, and returns each servo's position
at each logged sample instant.

When, within a cycle, a goal took effect and a position was sampled is the bus schedule's
(:mod:`deploy.schedule`), anchored on each cycle's own logged timing (:func:`log_timing`):
under ``runtime``, every position is sampled at its servo's turn of the BULK_READ that starts
the cycle and the goals take effect when the cycle's SYNC_WRITE has left the host (``t +
cycle_s``); under ``thesis``, each servo's goal takes effect at its slot after the decision and
is read back at its slot's READ. A read delay (fitted) moves every sample; it is applied to the
recorded trajectory, so changing it needs no new simulation (and its derivative is the
trajectory's slope).

Segments of one length run in lockstep; the torso is welded to its stand
(``ModelOptions.stand``), so nothing but the legs moves and segments are independent.

A walking log (:class:`GroundReplay`) cannot be cut like that: the torso is free on the floor, and
its pose and velocity at a segment's start are not in the log. It is replayed whole, one
simulation per log, from the state every ``hantr-deploy`` log starts in: the robot sitting on
the floor (the ``sit`` keyframe, the logged joint angles, at rest), with contacts; the segments
then only choose which rows are compared. The sit at the end is not compared (the torso lands on
the floor, the least faithful contact of the model).

Lives in ``envs/`` because it imports mujoco.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import mujoco
import mujoco.batch
import numpy as np

from deploy.runlog import LogError, RunLog
from deploy.schedule import BusSchedule, runtime_schedule, thesis_schedule
from envs import hantr_model
from envs.servo import ServoParams, torque_across_write
from hantr_rl import spec

MAX_READ_DELAY: Final = 0.015
"""Largest read delay a replay is simulated far enough for [s]."""
SIT_TOLERANCE: Final = 0.15
"""Largest difference of a walking log's first reading from the ``sit`` keyframe's joint angles
[rad]: a log that starts elsewhere has a torso state the replay cannot know."""
UNCOMPARED_ON_GROUND: Final = ("sit",)
"""Phases of a walking log that are replayed but not compared (see the module docstring)."""


@dataclass(frozen=True)
class LogTiming:
    """When each logged goal took effect and each logged position was sampled.

    Attributes:
        write: instant goal ``k`` of servo ``i`` took effect (N, 24) [s], the log's clock.
        sample: instant the position in row ``k`` was sampled, at zero read delay (N, 24) [s];
            NaN where the row holds no position of its own (the thesis loop's first row).
    """

    write: np.ndarray
    sample: np.ndarray


def schedule_for(name: str, period: float, *, bulk_read: bool = True) -> BusSchedule:
    """The bus schedule a log was recorded under, at the log's control ``period`` [s]."""
    if name == "runtime":
        return runtime_schedule(period, bulk=bulk_read)
    if name == "thesis":
        return thesis_schedule(period)
    raise ValueError(f"bus schedule must be 'runtime' or 'thesis', got {name!r}")


def log_timing(log: RunLog, schedule: BusSchedule) -> LogTiming:
    """The instants of ``log``'s goals and samples under ``schedule`` (see the module docstring).

    Within a cycle the schedule's own offsets place each servo; the cycle's logged start,
    compute and write times anchor them, so a cycle the operating system stretched is replayed
    as it happened.
    """
    n = log.rows
    if schedule.name == "runtime":
        turn = schedule.read - schedule.read.min()  # each servo's turn in the cycle's read
        sample = log.t[:, None] + turn[None, :]
        write = np.repeat((log.t + log.cycle_s)[:, None], spec.NUM_JOINTS, axis=1)
    elif schedule.name == "thesis":
        decision = log.t + log.compute_s
        write = decision[:, None] + schedule.write[None, :]
        sample = np.full((n, spec.NUM_JOINTS), np.nan)
        sample[1:] = decision[:-1, None] + schedule.read[None, :]  # read in the cycle before
    else:
        raise ValueError(f"no log timing for bus schedule {schedule.name!r}")
    return LogTiming(write=write, sample=sample)


def usable_rows(log: RunLog, timing: LogTiming, skip_phases: Sequence[str] = ()) -> np.ndarray:
    """Rows whose every servo answered and was sampled, outside ``skip_phases`` (N,) bool."""
    ok = np.all(np.isfinite(log.present), axis=1) & (log.fresh >= spec.NUM_JOINTS)
    ok &= ~np.isin(log.phase, list(skip_phases))
    return ok & np.all(np.isfinite(timing.sample), axis=1)


@dataclass(frozen=True)
class MeasuredDelay:
    """The read delay a fit of a log should find, measured on the robot that recorded it.

    Attributes:
        delay: mean read delay against the log's instants [s] (what
            :func:`envs.sysid.identify` fits as ``read_delay``).
        jitter: spread (std) of a row's delay from cycle to cycle [s].
        rows: log rows measured.
    """

    delay: float
    jitter: float
    rows: int


def measured_read_delay(
    log: RunLog, timing: LogTiming, reads: np.ndarray, writes: np.ndarray
) -> MeasuredDelay:
    """The read delay of ``log`` from a virtual robot's record of the same run (the truth).

    The replay takes goal ``k`` at ``timing.write`` and samples servo ``i`` of row ``k`` at
    ``timing.sample`` plus the fitted delay; the robot (:class:`deploy.virtual_bus.TimingRecord`:
    ``reads`` (R, 24), ``writes`` (W,) [s], on the log's clock) took the goal ``w_k`` later and
    sampled ``s_ki`` later. Moving the whole run by the mean ``w`` leaves its dynamics as they
    were, so the delay is ``mean(s) - mean(w)``; the jitter is the spread of a row's mean ``s``
    less the write before it. A row is matched to the record's first read, and first write,
    inside its cycle ``[t_k, t_k+1)``; the runtime's schedule only (one SYNC_WRITE a cycle).

    Raises:
        ValueError: a schedule whose servos take their goals at different instants.
        deploy.runlog.LogError: fewer than half the rows matched: a record of another run.
    """
    if not np.all(timing.write == timing.write[:, :1]):
        raise ValueError("a measured read delay needs the runtime's schedule (one SYNC_WRITE)")
    t = log.t
    end = np.append(t[1:], np.inf)

    def match(instants: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the first instant in each row's cycle, and whether there is one (N,)."""
        k = np.searchsorted(instants, t, side="left")
        ok = k < instants.size
        ok[ok] &= instants[k[ok]] < end[ok]
        return np.minimum(k, max(instants.size - 1, 0)), ok

    reads = reads[np.isfinite(reads).any(axis=1)]  # a read no servo answered sampled nothing
    first = np.min(np.where(np.isfinite(reads), reads, np.inf), axis=1)
    r, r_ok = match(first)
    w, w_ok = match(np.asarray(writes, dtype=float))
    ok = r_ok & w_ok & np.all(np.isfinite(timing.sample), axis=1)
    if np.count_nonzero(ok) < max(1, log.rows // 2):
        raise LogError(
            f"{log.path}: only {np.count_nonzero(ok)} of {log.rows} rows match the timing record:"
            " it is of another run (record it with the log: python -m envs.virtual_robot"
            " --timing-log)"
        )
    idx = np.flatnonzero(ok)
    s = reads[r[idx]] - timing.sample[idx]  # (M, 24) [s]; NaN for a servo that did not answer
    wk = writes[w[idx]] - timing.write[idx, 0]  # (M,) [s]
    row = np.nanmean(s, axis=1)  # every matched row has a sample: its first
    after = np.diff(idx) == 1  # a row's sample against the write of the row before it
    shift = row[1:][after] - wk[:-1][after]
    return MeasuredDelay(
        delay=float(np.nanmean(s) - np.mean(wk)),
        jitter=float(np.std(shift)) if shift.size else 0.0,
        rows=int(idx.size),
    )


@dataclass(frozen=True)
class Segment:
    """Consecutive usable rows ``first..last`` of log ``log``.

    The first ``burn_in`` rows are not compared: the initial velocity is only estimated.
    """

    log: int
    first: int
    last: int
    burn_in: int

    @property
    def compared(self) -> slice:
        """The compared rows."""
        return slice(self.first + self.burn_in, self.last + 1)


def plan_segments(
    logs: Sequence[RunLog],
    timings: Sequence[LogTiming],
    *,
    seconds: float,
    burn_in: float,
    skip_phases: Sequence[str] = (),
) -> list[Segment]:
    """Cut every log's runs of usable rows into segments of about ``seconds`` [s].

    Runs shorter than a segment are dropped; ``burn_in`` [s] of each is not compared; rows of
    ``skip_phases`` are not usable.
    """
    out = []
    for j, (log, timing) in enumerate(zip(logs, timings, strict=True)):
        ok = usable_rows(log, timing, skip_phases)
        ok[0] = False  # the first row has no row before it to estimate the velocity from
        rows = max(2, int(round(seconds / log.period)))
        skip = int(round(burn_in / log.period))
        k = 0
        while k < log.rows:
            if not ok[k]:
                k += 1
                continue
            end = k
            while end + 1 < log.rows and ok[end + 1] and end + 1 - k < rows:
                end += 1
            if end - k + 1 == rows and end + 1 < log.rows:
                out.append(Segment(log=j, first=k, last=end, burn_in=skip))
            k = end + 1
    return out


@dataclass(frozen=True)
class Candidate:
    """One set of simulated servo and joint parameters.

    Attributes:
        servo: the torque law's parameters; floats, or (24,) arrays per servo.
        frictionloss: gearbox Coulomb friction at every joint [N m].
        damping: gearbox viscous friction at every joint [N m s / rad].
    """

    servo: ServoParams
    frictionloss: float
    damping: float


@dataclass(frozen=True)
class Replayed:
    """Simulated readings of the compared rows, per candidate.

    Attributes:
        reading: (C, M, 24) [rad], M the compared rows of every segment, in segment order.
        slope: d reading / d read delay, (C, M, 24) [rad/s].
        logged: the logged positions of those rows (M, 24) [rad].
        segment_of: the segment of each compared row (M,) int.
    """

    reading: np.ndarray
    slope: np.ndarray
    logged: np.ndarray
    segment_of: np.ndarray


@dataclass(frozen=True)
class StepGoals:
    """The goals over each physics step of a replay, as the servo law takes them.

    ``before`` acts for ``share`` of the step, ``after`` for the rest
    (:func:`envs.servo.torque_across_write`).

    Attributes:
        before: goal at each step's start (steps, S, 24) [rad].
        after: goal at its end (steps, S, 24) [rad].
        share: share of the step before the write inside it, 1 where none (steps, S, 24) [-].
    """

    before: np.ndarray
    after: np.ndarray
    share: np.ndarray


def _goals_in_force(
    log: RunLog, timing: LogTiming, rows: np.ndarray, grid: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The goals over each physics step starting at ``grid`` (steps,) [s].

    ``rows[0]``'s goal acts before the first write; each of ``rows[1:]`` from its write's
    instant, inside the step it falls in (a second write in one step would be lost: writes are
    a control period apart); after the last, the last. Returns ``(before, after, share)``, each
    (steps, 24), as :class:`StepGoals`.
    """
    before = np.empty((grid.size, spec.NUM_JOINTS))
    after, share = np.empty_like(before), np.ones_like(before)
    for i in spec.SERVO_IDS:
        written = timing.write[rows[1:], i]
        k0 = np.searchsorted(written, grid, "right")  # writes at or before the step's start
        k1 = np.searchsorted(written, grid + dt, "left")  # ... before its end
        before[:, i] = log.goal[rows[k0], i]
        after[:, i] = log.goal[rows[k1], i]
        inside = k1 > k0
        share[inside, i] = (written[k1[inside] - 1] - grid[inside]) / dt
    return before, after, share


def _step_goals(parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> StepGoals:
    """One :class:`StepGoals` of each simulation's :func:`_goals_in_force`."""
    before, after, share = (np.stack(a, axis=1) for a in zip(*parts, strict=True))
    return StepGoals(before, after, share)


def _stacked(candidates: Sequence[Candidate]) -> ServoParams:
    """The candidates' servo parameters as (C, 1, 24) arrays: one row per candidate."""
    fields = {}
    for f in dataclasses.fields(ServoParams):
        rows = [np.broadcast_to(getattr(x.servo, f.name), (spec.NUM_JOINTS,)) for x in candidates]
        fields[f.name] = np.stack(rows)[:, None, :]
    return ServoParams(**fields)


class StandReplay:
    """Replays ``segments`` of ``logs`` on the stand model for batches of candidates.

    Args:
        logs: the logs.
        timings: their :func:`log_timing`.
        segments: the segments to replay.
        nthread: threads of the batch stepper (0: all CPUs).
        **model_options: more :class:`envs.hantr_model.ModelOptions` (payload, timestep...).
    """

    keyframe: str = hantr_model.KEY_HOME
    """Where the joints' and torso's state not taken from the log comes from."""

    def __init__(
        self,
        logs: Sequence[RunLog],
        timings: Sequence[LogTiming],
        segments: Sequence[Segment],
        *,
        nthread: int = 0,
        **model_options: object,
    ) -> None:
        if not segments:
            raise ValueError("no segments to replay")
        self.model = self._make_model(**model_options)
        self.idx = hantr_model.model_indices(self.model)
        self.dt = float(self.model.opt.timestep)
        self.nthread = nthread
        self.segments = tuple(segments)
        key = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, self.keyframe)
        self._qpos0 = np.array(self.model.key_qpos[key])
        self._batches: dict[int, mujoco.batch.Batch] = {}
        self._prepare(logs, timings)

    @staticmethod
    def _make_model(**model_options: object) -> mujoco.MjModel:
        model = hantr_model.make_mj_model(stand=True, **model_options)
        # Nothing touches the legs on the stand and the replay reads no sensor.
        model.opt.disableflags |= int(
            mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_SENSOR
        )
        return model

    def _prepare(self, logs: Sequence[RunLog], timings: Sequence[LogTiming]) -> None:
        """Per segment: start time, initial state, the goal of every step, the sample grid."""
        dt, segs = self.dt, self.segments
        starts, q0, qd0, spans = [], [], [], []
        for s in segs:
            log, tm = logs[s.log], timings[s.log]
            t0 = float(np.min(tm.sample[s.first]))
            starts.append(t0)
            q0.append(log.present[s.first])
            k0, k1 = s.first - 1, s.first + 1
            v = (log.present[k1] - log.present[k0]) / (log.t[k1] - log.t[k0])
            qd0.append(np.clip(v, -spec.AX12_NO_LOAD_SPEED, spec.AX12_NO_LOAD_SPEED))
            spans.append(float(np.max(tm.sample[s.last])) + MAX_READ_DELAY - t0)
        self.steps = int(np.ceil(max(spans) / dt)) + 1
        self._start = np.array(starts)
        self._q0, self._qd0 = np.array(q0), np.array(qd0)
        grid = self._start[:, None] + dt * np.arange(self.steps)[None, :]  # (S, steps) [s]
        goals, sample, logged, owner = [], [], [], []
        for j, s in enumerate(segs):
            log, tm = logs[s.log], timings[s.log]
            rows = np.arange(s.first - 1, s.last + 1)  # the goal in force at the start, then on
            goals.append(_goals_in_force(log, tm, rows, grid[j], dt))
            cmp = s.compared
            sample.append(tm.sample[cmp] - self._start[j])
            logged.append(log.present[cmp])
            owner.append(np.full(len(log.t[cmp]), j))
        self._goals = _step_goals(goals)
        self._sample = np.concatenate(sample)  # (M, 24) [s] from the segment's start
        self._owner = np.concatenate(owner)  # (M,)
        self._sim = self._owner  # each segment is its own simulation
        self.logged = np.concatenate(logged)  # (M, 24) [rad]

    @property
    def segment_of(self) -> np.ndarray:
        """The segment of each compared row (M,) int."""
        return self._owner

    @property
    def compared_rows(self) -> int:
        """Compared rows M over every segment."""
        return int(self._owner.size)

    def _batch(self, n: int) -> mujoco.batch.Batch:
        if n not in self._batches:
            self._batches[n] = mujoco.batch.Batch(self.model, n, nthread=self.nthread)
        return self._batches[n]

    def trajectories(self, candidates: Sequence[Candidate]) -> np.ndarray:
        """Joint angles at every physics step, (C, S, steps, 24) [rad]; S simulations."""
        c, s = len(candidates), len(self._q0)  # s: simulations
        batch = self._batch(c * s)
        idx = self.idx
        dofs = np.asarray(idx.dof_adr)
        fl, dm = batch.expand("dof_frictionloss"), batch.expand("dof_damping")
        for k, cand in enumerate(candidates):
            fl[k * s : (k + 1) * s, dofs] = cand.frictionloss
            dm[k * s : (k + 1) * s, dofs] = cand.damping
        batch.set_const()
        params = _stacked(candidates)
        qpos, qvel, ctrl = batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl")
        batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos[:] = self._qpos0
        qpos[:, idx.qpos_adr] = np.tile(self._q0, (c, 1))
        qvel[:] = 0.0
        qvel[:, dofs] = np.tile(self._qd0, (c, 1))
        ctrl[:] = 0.0
        batch.forward()
        out = np.empty((self.steps, c, s, spec.NUM_JOINTS))
        qadr, act = np.asarray(idx.qpos_adr), np.asarray(idx.actuator_id)
        out[0] = qpos[:, qadr].reshape(c, s, -1)
        g = self._goals
        for n in range(self.steps - 1):
            q = qpos[:, qadr].reshape(c, s, -1)
            qd = qvel[:, dofs].reshape(c, s, -1)
            tau = torque_across_write(g.before[n], g.after[n], g.share[n], q, qd, params)
            ctrl[:, act] = tau.reshape(c * s, -1)
            batch.step()
            out[n + 1] = qpos[:, qadr].reshape(c, s, -1)
        return np.moveaxis(out, 0, 2)

    def replay(self, candidates: Sequence[Candidate], read_delay: np.ndarray) -> Replayed:
        """Readings of the compared rows for each candidate at its ``read_delay`` (C,) [s]."""
        traj = self.trajectories(candidates)  # (C, S, steps, 24)
        delay = np.asarray(read_delay, dtype=float).reshape(-1, 1, 1)
        pos = np.clip((self._sample[None] + delay) / self.dt, 0.0, self.steps - 1.000001)
        lo = np.floor(pos).astype(np.int64)
        w = pos - lo
        c = np.arange(len(candidates))[:, None, None]
        seg = self._sim[None, :, None]
        servo = np.arange(spec.NUM_JOINTS)[None, None, :]
        a, b = traj[c, seg, lo, servo], traj[c, seg, lo + 1, servo]
        return Replayed(
            reading=a + w * (b - a),
            slope=(b - a) / self.dt,
            logged=self.logged,
            segment_of=self._owner,
        )


class GroundReplay(StandReplay):
    """Replays walking logs whole, the torso free on the flat floor, from sitting.

    The interface is :class:`StandReplay`'s; the ``segments`` (planned with
    ``skip_phases=UNCOMPARED_ON_GROUND``) only choose the compared rows, and each log that holds
    one is one simulation from its first row (see the module docstring).

    Raises:
        ValueError: no segments.
        deploy.runlog.LogError: a log whose first reading is not the robot sitting.
    """

    keyframe = hantr_model.KEY_SIT

    @staticmethod
    def _make_model(**model_options: object) -> mujoco.MjModel:
        model = hantr_model.make_mj_model(**model_options)
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)  # read none
        return model

    def _prepare(self, logs: Sequence[RunLog], timings: Sequence[LogTiming]) -> None:
        """Per log: its start, the sit state, the goal of every step, the compared rows."""
        dt, segs = self.dt, self.segments
        sit = self._qpos0[np.asarray(self.idx.qpos_adr)]
        sims = sorted({s.log for s in segs})
        for j in sims:
            off = np.max(np.abs(logs[j].present[0] - sit))
            if not off <= SIT_TOLERANCE:
                raise LogError(
                    f"{logs[j].path}: its first reading is {off:.2f} rad from sitting: a walking"
                    " log is replayed from the robot sitting on the floor, where hantr-deploy's"
                    " logs start; log from the start of a run (or replay it on the stand)"
                )
        last = {j: max(s.last for s in segs if s.log == j) for j in sims}
        self._start = np.array([float(np.min(timings[j].sample[0])) for j in sims])
        self._q0 = np.array([logs[j].present[0] for j in sims])
        self._qd0 = np.zeros_like(self._q0)  # sitting still
        spans = [
            float(np.max(timings[j].sample[last[j]])) + MAX_READ_DELAY - t0
            for j, t0 in zip(sims, self._start, strict=True)
        ]
        self.steps = int(np.ceil(max(spans) / dt)) + 1
        grid = self._start[:, None] + dt * np.arange(self.steps)[None, :]  # (L, steps) [s]
        goals = []
        for n, j in enumerate(sims):
            log, tm = logs[j], timings[j]
            # Before the first write the robot holds the first goal (the pose it sits in).
            rows = np.concatenate([[0], np.arange(last[j] + 1)])
            goals.append(_goals_in_force(log, tm, rows, grid[n], dt))
        self._goals = _step_goals(goals)
        sim_of = {j: n for n, j in enumerate(sims)}
        sample, logged, owner, sim = [], [], [], []
        for k, s in enumerate(segs):
            log, tm, cmp = logs[s.log], timings[s.log], s.compared
            rows = len(log.t[cmp])
            sample.append(tm.sample[cmp] - self._start[sim_of[s.log]])
            logged.append(log.present[cmp])
            owner.append(np.full(rows, k))
            sim.append(np.full(rows, sim_of[s.log]))
        self._sample = np.concatenate(sample)  # (M, 24) [s] from the simulation's start
        self._owner = np.concatenate(owner)  # (M,) segment
        self._sim = np.concatenate(sim)  # (M,) simulation
        self.logged = np.concatenate(logged)  # (M, 24) [rad]
