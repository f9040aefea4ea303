"""Servo identification: fit the simulator's servos to a robot's own logs.

``python -m training.sysid LOG.csv ... --out servo.json`` (the entry point, :mod:`training.sysid`)
calls :func:`identify`: the logs (:mod:`deploy.runlog`) are cut into segments, most are fitted,
every :attr:`SysidConfig.heldout_every`-th is held out, and the replay (:mod:`envs.replay`)
compares simulated with logged positions. The parameters (:data:`PARAMETERS`): compliance
margin and slope, punch, supply voltage (or, with ``strength="torque-speed"``, stall torque and
no-load speed at the logged voltage), gearbox friction and damping, read delay, optionally a
per-joint-group torque scale.

The optimiser is Levenberg-Marquardt over finite differences, each Jacobian one batch of
candidates on ``mujoco.batch``, the read delay's column from the trajectory's slope; chosen over
gradients through MJX, whose compile did not finish in 8 minutes on the 2-core CPU
(``benchmarks/bench_sysid.py``; figures in docs/sysid.md). Every parameter has a weak Gaussian prior
around the datasheet (so a direction the data do not determine stays where the datasheet puts it,
and says so); the uncertainty is the
segment-clustered sandwich covariance, the linearised bootstrap over segments. A fit that does
not converge raises :class:`FitError` and nothing is written.

Lives in ``envs/`` because it imports mujoco (through the replay).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np

from deploy.runlog import RunLog, check_motion
from deploy.schedule import BusSchedule
from envs import hantr_model
from envs.replay import (
    MAX_READ_DELAY,
    UNCOMPARED_ON_GROUND,
    Candidate,
    GroundReplay,
    LogTiming,
    StandReplay,
    log_timing,
    plan_segments,
    schedule_for,
)
from envs.servo import DEFAULT_SERVO, ServoCalibration, ServoParams
from hantr_rl import spec

NOISE: Final = spec.AX12_RAD_PER_TICK / math.sqrt(12.0)
"""Standard deviation of a reading's rounding to whole ticks [rad]: the residuals' unit."""
MIN_SPAN: Final = math.radians(10.0)
"""Least range of goals some joint group must cover for a fit [rad]."""
MIN_MOVING: Final = 0.2
"""Least share of cycles in which some goal changes [-]."""


STALL_CONFIDENCE: Final = 1.6449
"""The standard normal's 95th percentile: a stall whose predicted gain lies inside the fit's
95 % confidence region is convergence (:func:`levenberg_marquardt`)."""


def chi2_quantile(dof: int, z: float = STALL_CONFIDENCE) -> float:
    """The chi-square's quantile at the normal's ``z`` for ``dof`` degrees of freedom [-].

    Wilson and Hilferty's cube-root approximation, so the fit needs no scipy: against the
    exact 95th percentile 3.75 for 3.84 at 1 degree of freedom (-2.5 %), 9.46 for 9.49 at 4,
    14.05 for 14.07 at 7, within 0.4 % from 4 on (the fit has 4 to 11 parameters).
    """
    h = 2.0 / (9.0 * dof)
    return dof * (1.0 - h + z * math.sqrt(h)) ** 3


class FitError(RuntimeError):
    """The fit cannot be made or did not converge; the message says why and what to try."""


@dataclass(frozen=True)
class Parameter:
    """One fitted quantity and its prior.

    Attributes:
        name: the key in the calibration's JSON (servo fields by their ServoParams names).
        unit: for messages and the report.
        nominal: the datasheet's / model's value, the prior's centre.
        prior: the prior's standard deviation, in ``unit`` (or of the log for ``log``).
        lower: smallest allowed value.
        upper: largest allowed value.
        log: fitted as ``log(value / nominal)`` (positive quantities spanning ratios).
    """

    name: str
    unit: str
    nominal: float
    prior: float
    lower: float
    upper: float
    log: bool = False

    def to_z(self, value: float) -> float:
        """Value -> the fit's coordinate (prior standard deviations from the nominal)."""
        if self.log:
            return math.log(value / self.nominal) / self.prior
        return (value - self.nominal) / self.prior

    def from_z(self, z: float) -> float:
        """Inverse of :meth:`to_z`."""
        if self.log:
            return self.nominal * math.exp(z * self.prior)
        return self.nominal + z * self.prior


_OPTS = hantr_model.ModelOptions()
PARAMETERS: Final = {
    p.name: p
    for p in (
        Parameter("compliance_margin", "ticks", DEFAULT_SERVO.compliance_margin, 1.0, 0.0, 8.0),
        Parameter("compliance_slope", "ticks", DEFAULT_SERVO.compliance_slope, 0.7, 4, 254, True),
        Parameter("punch", "-", DEFAULT_SERVO.punch, 0.05, 0.0, 0.3),
        Parameter("voltage", "V", DEFAULT_SERVO.voltage, 2.0, 6.0, 14.0),
        Parameter("stall_torque", "N m", DEFAULT_SERVO.stall_torque, 0.5, 0.2, 5.0, True),
        Parameter("no_load_speed", "rad/s", DEFAULT_SERVO.no_load_speed, 0.5, 1.0, 20.0, True),
        Parameter("joint_frictionloss", "N m", _OPTS.joint_frictionloss, 0.05, 0.0, 0.5),
        Parameter("joint_damping", "N m s/rad", _OPTS.joint_damping, 0.05, 0.0, 0.5),
        Parameter("read_delay", "s", 0.0, 0.005, -0.01, MAX_READ_DELAY),
        *(Parameter(f"scale_{g}", "-", 1.0, 0.3, 0.3, 3.0, True) for g in spec.JOINT_NAMES),
    )
}
"""Every parameter the fit can vary, by name."""


@dataclass(frozen=True)
class SysidConfig:
    """How :func:`identify` fits.

    Attributes:
        bus_schedule: the schedule the logs were recorded under (``hantr-deploy``'s default
            ``runtime``, or ``thesis``).
        bulk_read: whether the runtime read with BULK_READ (its usual probe result).
        strength: ``voltage`` (fit the supply, datasheet stall torque and no-load speed) or
            ``torque-speed`` (the logged voltage; fit stall torque and no-load speed).
        group_scales: also fit a stall-torque scale per joint group.
        fixed: parameter names held at their nominal values.
        ground: the logs were walked with the torso free on flat ground, from sitting (any
            ``hantr-deploy`` run's log): each is replayed whole on the floor
            (:class:`envs.replay.GroundReplay`); otherwise the torso was on a stand.
        segment_seconds: length of a replayed segment [s]; on the ground, of a compared one.
        burn_in: start of each segment not compared [s].
        heldout_every: every n-th segment is held out of the fit (0: none).
        max_iterations: Levenberg-Marquardt iterations before giving up.
        tolerance: converged when an accepted step lowers the cost by less than this share, or
            when no step lowers it and the Gauss-Newton model predicts less than this share (or
            less than the fit's own uncertainty, :func:`levenberg_marquardt`) to gain.
        fd_step: finite-difference step, in prior standard deviations.
        nthread: threads of the batch stepper (0: all CPUs).
    """

    bus_schedule: Literal["runtime", "thesis"] = "runtime"
    bulk_read: bool = True
    strength: Literal["voltage", "torque-speed"] = "voltage"
    group_scales: bool = False
    fixed: tuple[str, ...] = ()
    ground: bool = False
    segment_seconds: float = 3.0
    burn_in: float = 0.3
    heldout_every: int = 4
    max_iterations: int = 30
    tolerance: float = 1e-4
    fd_step: float = 0.02
    nthread: int = 0

    def __post_init__(self) -> None:
        """Validate on the host."""
        unknown = sorted(set(self.fixed) - set(PARAMETERS))
        if unknown:
            raise ValueError(f"cannot fix {unknown}: the parameters are {sorted(PARAMETERS)}")
        if self.strength not in ("voltage", "torque-speed"):
            raise ValueError(f"strength must be 'voltage' or 'torque-speed', got {self.strength}")
        if not 0 <= self.burn_in < self.segment_seconds:
            raise ValueError("need 0 <= burn_in < segment_seconds")
        if self.heldout_every == 1 or self.heldout_every < 0:
            raise ValueError("heldout_every must be 0 (none) or at least 2")

    def parameters(self) -> list[Parameter]:
        """The fitted parameters, in order."""
        names = ["compliance_margin", "compliance_slope", "punch"]
        names += ["voltage"] if self.strength == "voltage" else ["stall_torque", "no_load_speed"]
        names += ["joint_frictionloss", "joint_damping", "read_delay"]
        if self.group_scales:
            names += [f"scale_{g}" for g in spec.JOINT_NAMES]
        return [PARAMETERS[n] for n in names if n not in self.fixed]


@dataclass
class Fit:
    """What :func:`identify` found.

    Attributes:
        calibration: the fitted servo, in the simulator's conventions.
        values: fitted value per parameter name (the read delay as fitted against the log).
        std: its standard deviation (sandwich covariance) per name.
        identifiable: per name, whether the data determine it (posterior std below a third of
            the prior's).
        rms: RMS joint error [rad] of ``nominal`` and ``fitted`` on ``fit`` and ``heldout``
            segments.
        iterations: Levenberg-Marquardt iterations.
        seconds: wall time of the fit [s].
        trace: per iteration (iteration, RMS [rad], damping).
        segments: (fitted, held out) counts.
        heldout_traces: for the plot: logged, nominal and fitted readings of the held-out rows
            (3, M, 24) [rad] and their segment of each row (M,).
    """

    calibration: ServoCalibration
    values: dict[str, float]
    std: dict[str, float]
    identifiable: dict[str, bool]
    rms: dict[str, dict[str, float]]
    iterations: int
    seconds: float
    trace: list[tuple[int, float, float]]
    segments: tuple[int, int]
    heldout_traces: tuple[np.ndarray, np.ndarray] | None = None
    notes: list[str] = field(default_factory=list)


class _Problem:
    """The fit as residuals of candidate vectors ``z`` (prior standard deviations)."""

    def __init__(self, replay: StandReplay, params: list[Parameter], base: ServoParams) -> None:
        """``replay``: a :class:`StandReplay` or a :class:`GroundReplay`."""
        self.replay, self.params, self.base = replay, params, base
        self.names = [p.name for p in params]
        self.delay_col = self.names.index("read_delay") if "read_delay" in self.names else None

    def values(self, z: np.ndarray) -> dict[str, float]:
        """Parameter values of ``z``, every fixed one at its nominal."""
        out = {n: p.nominal for n, p in PARAMETERS.items()}
        out.update({p.name: p.from_z(float(v)) for p, v in zip(self.params, z, strict=True)})
        out["compliance_margin"] = max(out["compliance_margin"], 0.0)
        return out

    def candidate(self, z: np.ndarray) -> Candidate:
        """The simulated servo of ``z``."""
        v = self.values(z)
        scale = np.tile([v[f"scale_{g}"] for g in spec.JOINT_NAMES], spec.NUM_LEGS)
        servo = dataclasses.replace(
            self.base,
            compliance_margin=v["compliance_margin"],
            compliance_slope=v["compliance_slope"],
            punch=v["punch"],
            voltage=v["voltage"] if "voltage" in self.names else self.base.voltage,
            stall_torque=v["stall_torque"] * scale,
            no_load_speed=v["no_load_speed"],
        )
        return Candidate(servo, v["joint_frictionloss"], v["joint_damping"])

    def evaluate(self, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Data residuals (C, M, 24) [rad] and their slopes in the read delay (C, M, 24)."""
        out = self.replay.replay(
            [self.candidate(z) for z in zs], np.array([self.values(z)["read_delay"] for z in zs])
        )
        return out.reading - out.logged[None], out.slope


def _lower_upper(params: list[Parameter]) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([p.to_z(p.lower) for p in params])
    hi = np.array([p.to_z(p.upper) for p in params])
    return lo, hi


def _jacobian(problem: _Problem, z: np.ndarray, r: np.ndarray, slope: np.ndarray, h: float):
    """Jacobian of the data residuals (M*24, P) in ``z``, and the prior's is the identity."""
    lo, hi = _lower_upper(problem.params)
    cols = [k for k in range(z.size) if k != problem.delay_col]
    steps = np.where(z[cols] + h <= hi[cols], h, -h)
    zs = np.repeat(z[None], len(cols), axis=0)
    zs[np.arange(len(cols)), cols] += steps
    jac = np.empty((r.size, z.size))
    if cols:
        rh, _ = problem.evaluate(zs)
        for n, k in enumerate(cols):
            jac[:, k] = ((rh[n] - r) / steps[n]).reshape(-1)
    if problem.delay_col is not None:
        jac[:, problem.delay_col] = slope.reshape(-1) * problem.params[problem.delay_col].prior
    return jac / NOISE


def _roughness(problem: _Problem, z: np.ndarray, c: float, hess: np.ndarray, h: float) -> float:
    """How far the cost leaves its quadratic model over the Jacobian's own step ``h`` [cost].

    Along each coordinate ``k``, half the gap between the second difference ``c(z + h e_k) +
    c(z - h e_k) - 2 c(z)`` and the model's ``2 h^2 H_kk``: 0 for a smooth cost near ``z``; on a
    walking log, replayed whole with contacts from sitting, hundreds of units (about 2 % of the
    cost), where a nudge of a thousandth of a prior standard deviation changes which foot lands
    when. The largest over the coordinates, one batch of ``2 P`` candidates; a coordinate with
    a bound within ``h`` is skipped, and an unreadable candidate counts as infinitely rough.
    """
    lo, hi = _lower_upper(problem.params)
    ks = [k for k in range(z.size) if lo[k] <= z[k] - h and z[k] + h <= hi[k]]
    if not ks:
        return 0.0
    zs = np.repeat(z[None], 2 * len(ks), axis=0)
    for n, k in enumerate(ks):
        zs[2 * n, k] += h
        zs[2 * n + 1, k] -= h
    r, _ = problem.evaluate(zs)
    cs = np.sum((r / NOISE) ** 2, axis=(1, 2)) + np.sum(zs * zs, axis=1)
    cs = np.where(np.isfinite(cs), cs, math.inf).reshape(len(ks), 2)
    model = 2.0 * h * h * np.diag(hess)[ks]
    return float(np.max(np.abs(cs[:, 0] + cs[:, 1] - 2.0 * c - model)) / 2.0)


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r * r)))


def levenberg_marquardt(
    problem: _Problem,
    config: SysidConfig,
    progress: Callable[[str], None],
) -> tuple[np.ndarray, int, list[tuple[int, float, float]]]:
    """Minimise ``|r/NOISE|^2 + |z|^2`` (data and prior) from the nominal ``z = 0``.

    Returns:
        ``(z, iterations, trace)``.

    Where no damped step lowers the cost, the fit has converged if the undamped Gauss-Newton
    step would lower it by less than ``tolerance`` of it; or by less than the 95th percentile of
    a chi-square with one degree of freedom per fitted parameter (:data:`STALL_CONFIDENCE`): the
    cost is a chi-square, so the model's optimum then lies inside the fit's own 95 % confidence
    region, which the logs cannot tell from where the fit is; or by less than the cost's own
    roughness at the Jacobian's step (:func:`_roughness`): a gain the replay cannot resolve,
    which no step can be expected to find.

    Raises:
        FitError: not converged within ``max_iterations``, or no step lowers the cost while
            the Gauss-Newton model still predicts more than that.
    """
    lo, hi = _lower_upper(problem.params)
    z = np.clip(np.zeros(len(problem.params)), lo, hi)
    (r,), (slope,) = problem.evaluate(z[None])

    def cost(r: np.ndarray, z: np.ndarray) -> float:
        return float(np.sum((r / NOISE) ** 2) + np.sum(z * z))

    c, mu = cost(r, z), 1e-3
    trace = [(0, _rms(r), mu)]
    progress(f"sysid: start, RMS joint error {np.degrees(_rms(r)):.3f} deg")
    for it in range(1, config.max_iterations + 1):
        t0 = time.perf_counter()
        jac = _jacobian(problem, z, r, slope, config.fd_step)
        g = jac.T @ (r.reshape(-1) / NOISE) + z
        hess = jac.T @ jac + np.eye(z.size)
        # What the undamped Gauss-Newton step would lower the cost by, as a share of it: the
        # model's own measure of how far the optimum is.
        predicted = float(g @ np.linalg.solve(hess, g)) / c
        settled = predicted < max(config.tolerance, chi2_quantile(z.size) / c)
        while True:
            step = np.linalg.solve(hess + mu * np.diag(np.diag(hess)), -g)
            z_new = np.clip(z + step, lo, hi)
            (r_new,), (s_new,) = problem.evaluate(z_new[None])
            c_new = cost(r_new, z_new) if np.all(np.isfinite(r_new)) else math.inf
            if c_new < c:
                break
            mu *= 4.0
            if mu <= 1e8:
                continue
            # Measured only here, at a stall: one more batch of the replay.
            rough = _roughness(problem, z, c, hess, config.fd_step) / c
            if settled or predicted < rough:
                # At the optimum within the tolerance, the fit's uncertainty or the replay's
                # resolution, where the cost is not smooth enough (contacts, the bus schedule's
                # discrete instants) for a step to lower it: converged, not failed.
                progress(
                    f"sysid: iteration {it}: no step lowers the cost, and the model predicts at"
                    f" most -{predicted:.1e} (the cost's roughness {rough:.1e}): converged"
                )
                return z, it - 1, trace
            raise FitError(
                f"no step lowers the error after {it} iterations (RMS"
                f" {np.degrees(_rms(r)):.3f} deg; the model predicted -{predicted:.1e}, above"
                f" the tolerance {config.tolerance:g}, the {z.size} parameters' 95 %"
                f" region {chi2_quantile(z.size) / c:.1e} and the cost's roughness {rough:.1e}):"
                " the logs may not excite the fitted parameters; fix some (--fix) or record"
                " hantr-deploy --sysid"
            )
        gain = (c - c_new) / c
        z, r, slope, c = z_new, r_new, s_new, c_new
        mu = max(mu / 3.0, 1e-7)
        trace.append((it, _rms(r), mu))
        shown = ", ".join(
            f"{p.name}={p.from_z(v):.4g}" for p, v in zip(problem.params, z, strict=True)
        )
        progress(
            f"sysid: iteration {it}: RMS {np.degrees(_rms(r)):.3f} deg, cost -{gain:.1e},"
            f" {time.perf_counter() - t0:.1f} s; {shown}"
        )
        if gain < config.tolerance or np.max(np.abs(step)) < 1e-4:
            return z, it, trace
    raise FitError(
        f"did not converge in {config.max_iterations} iterations (the last lowered the cost by"
        f" {gain:.1e}, tolerance {config.tolerance:g}); nothing was written: try more"
        " iterations, longer logs or fewer parameters (--fix)"
    )


def _covariance(problem: _Problem, z: np.ndarray, config: SysidConfig) -> np.ndarray:
    """Segment-clustered sandwich covariance of ``z`` (P, P), the prior included."""
    (r,), (slope,) = problem.evaluate(z[None])
    jac = _jacobian(problem, z, r, slope, config.fd_step)
    owner = np.repeat(problem.replay.segment_of, spec.NUM_JOINTS)
    rn = r.reshape(-1) / NOISE
    hess_inv = np.linalg.inv(jac.T @ jac + np.eye(z.size))
    meat = np.eye(z.size)  # the prior's share: unit precision in z
    for s in np.unique(owner):
        g = jac[owner == s].T @ rn[owner == s]
        meat += np.outer(g, g)
    return hess_inv @ meat @ hess_inv


def read_delay_offset(timings: Sequence[LogTiming], schedule: BusSchedule) -> float:
    """What to add to a read delay fitted against the logs to get the simulator's [s].

    The simulator runs the wire model's schedule; the logs' cycles ran as the operating system
    let them. The offset is the median, over cycles, of how much older the logged errors are
    than the simulator's (``BusSchedule.error_age``), at zero delay.
    """
    ages = []
    for tm in timings:
        age = tm.sample[1:] - tm.write[:-1]  # from a goal's write to the next row's sample
        ages.append(np.nanmean(age - schedule.error_age[None, :], axis=1))
    return float(np.nanmedian(np.concatenate(ages)))


def read_jitter(r: np.ndarray, slope: np.ndarray) -> float:
    """Cycle-to-cycle spread of the read delay [s], from the fitted residuals (M, 24).

    Each row's best time shift ``sum(v r) / sum(v^2)`` (``v`` the simulated velocity); their
    spread less what the tick rounding alone gives, over rows that move (``|v|`` over 0.5 rad/s
    on some servo).
    """
    v2 = np.sum(slope * slope, axis=1)
    moving = np.max(np.abs(slope), axis=1) > 0.5
    if np.count_nonzero(moving) < 10:
        return 0.0
    shift = -np.sum(slope * r, axis=1)[moving] / v2[moving]
    floor = np.mean(NOISE**2 / v2[moving])
    return float(math.sqrt(max(np.var(shift) - floor, 0.0)))


def log_timings(logs: Sequence[RunLog], config: SysidConfig) -> tuple[BusSchedule, list[LogTiming]]:
    """The schedule the fit replays ``logs`` under, and each log's timing on it.

    The schedule at the logs' median period; each timing :func:`envs.replay.log_timing`'s.
    """
    period = float(np.median([log.period for log in logs]))
    schedule = schedule_for(config.bus_schedule, period, bulk_read=config.bulk_read)
    return schedule, [log_timing(log, schedule) for log in logs]


def identify(
    logs: Sequence[RunLog],
    config: SysidConfig | None = None,
    *,
    progress: Callable[[str], None] = print,
    **model_options: Any,
) -> Fit:
    """Fit the servo parameters to ``logs`` (see the module docstring).

    Raises:
        deploy.runlog.LogError: a log moves too little, or (``ground``) does not start sitting.
        FitError: no segments to fit, or the fit did not converge.
    """
    config = config or SysidConfig()
    t_start = time.perf_counter()
    for log in logs:
        check_motion(log, min_span=MIN_SPAN, min_moving=MIN_MOVING)
    schedule, timings = log_timings(logs, config)
    skip = UNCOMPARED_ON_GROUND if config.ground else ()
    segments = plan_segments(
        logs, timings, seconds=config.segment_seconds, burn_in=config.burn_in, skip_phases=skip
    )
    every = config.heldout_every
    held = [s for k, s in enumerate(segments) if every and k % every == every - 1]
    fitted = [s for s in segments if s not in held]
    if len(fitted) < 2:
        raise FitError(
            f"{len(segments)} segments of {config.segment_seconds:g} s with every servo read:"
            " too short a log (record at least 15 s, e.g. hantr-deploy --sysid)"
        )
    base = DEFAULT_SERVO
    notes = []
    if config.strength == "torque-speed":
        volts = np.concatenate([log.voltage_min for log in logs])
        if not np.any(np.isfinite(volts)):
            raise FitError("strength torque-speed needs the logged voltage; the logs have none")
        base = dataclasses.replace(base, voltage=float(np.nanmedian(volts)))
        notes.append(f"supply voltage {base.voltage:.1f} V from the logs")
    params = config.parameters()
    progress(
        f"sysid: {len(logs)} log(s) {'walked on the floor' if config.ground else 'on a stand'},"
        f" {sum(log.duration for log in logs):.1f} s; {len(fitted)}"
        f" segments fitted, {len(held)} held out; fitting {', '.join(p.name for p in params)}"
    )
    replay = GroundReplay if config.ground else StandReplay
    problem = _Problem(
        replay(logs, timings, fitted, nthread=config.nthread, **model_options), params, base
    )
    z, iterations, trace = levenberg_marquardt(problem, config, progress)
    cov = _covariance(problem, z, config)
    values = problem.values(z)
    std = {}
    identifiable = {}
    for k, p in enumerate(params):
        sz = math.sqrt(max(cov[k, k], 0.0))
        std[p.name] = sz * p.prior * (values[p.name] if p.log else 1.0)
        identifiable[p.name] = sz < 1.0 / 3.0
    (r_fit,), (slope_fit,) = problem.evaluate(z[None])
    (r_nom,), _ = problem.evaluate(np.zeros_like(z)[None])
    rms = {"fit": {"nominal": _rms(r_nom), "fitted": _rms(r_fit)}}
    traces = None
    if held:
        check = _Problem(
            replay(logs, timings, held, nthread=config.nthread, **model_options),
            params,
            base,
        )
        rh, _ = check.evaluate(np.stack([np.zeros_like(z), z]))
        rms["heldout"] = {"nominal": _rms(rh[0]), "fitted": _rms(rh[1])}
        logged = check.replay.logged
        traces = (np.stack([logged, logged + rh[0], logged + rh[1]]), check.replay.segment_of)
    offset = read_delay_offset(timings, schedule)
    scale = tuple(values[f"scale_{g}"] for g in spec.JOINT_NAMES)
    cal = ServoCalibration(
        servo=dataclasses.replace(problem.candidate(z).servo, stall_torque=values["stall_torque"]),
        group_torque_scale=scale,
        joint_frictionloss=values["joint_frictionloss"],
        joint_damping=values["joint_damping"],
        read_delay=values["read_delay"] + offset,
        read_jitter=read_jitter(r_fit, slope_fit),
    )
    notes.append(
        f"read delay {values['read_delay'] * 1e3:.2f} ms against the logs' instants,"
        f" {cal.read_delay * 1e3:.2f} ms in the simulator's convention (offset"
        f" {offset * 1e3:.2f} ms: the logged cycles' timing against the wire model)"
    )
    return Fit(
        calibration=cal,
        values={p.name: values[p.name] for p in params},
        std=std,
        identifiable=identifiable,
        rms=rms,
        iterations=iterations,
        seconds=time.perf_counter() - t_start,
        trace=trace,
        segments=(len(fitted), len(held)),
        heldout_traces=traces,
        notes=notes,
    )
