"""The benchmark's subset through the robot's runtime on the virtual bus: what survives the wire.

    python -m experiments.compare_bus [--bundle runs/<run>/bundle] [--repeats 3] [--seconds 10]
        [--speed 0.15] [--only learned,tripod] [--servo-params servo.json] [--in-process]
        [--out out/experiments/compare_bus]

For each controller (the tripod gait with Table 6 thresholds, the non-adaptive gait and, with
``--bundle``, the learned policy) it runs, ``--repeats`` times:

- the robot's own runtime (:class:`deploy.runtime.Runtime`: start-up, safety filter, read
  schedule, 50 Hz loop) over real Protocol 1.0 packets on a pseudo-terminal, against the MuJoCo
  HAntR behind :class:`envs.virtual_robot.VirtualRobot`, in real time, with wire time at 1 Mbps,
  Return Delay 0 and a 1 ms USB adapter latency. The virtual robot runs in its own process
  (``python -m envs.virtual_robot``, its torso pose logged with ``--pose-log``; with ``--imu``
  for a policy that observes the IMU, read through :class:`deploy.imu.Mti` as on the robot), as
  the servos are their own hardware: in the runtime's process its physics and its 24 replies
  took the interpreter from the loop, which then overran (``--in-process`` keeps the old way);
- and the same controller on the batch simulator (:func:`experiments.compare.run_batch`, the
  nominal robot, no randomisation), whose bus schedule (:mod:`deploy.schedule`) and safety
  gate (:func:`deploy.safety.gate_goal`) are the runtime's;

and writes a Markdown table and CSV of forward speed, the standard deviation of the torso's world z
(its height above the flat floor, on both sides; the benchmark's support-plane height needs the
feet, which the bus side does not log), falls and
the runtime's own figures (compute per cycle, longest cycle, overruns, holds, failed reads) side
by side. Runs are in real time: expect ``controllers x repeats x (seconds + 6)`` seconds.

With ``--servo-params`` the robot on both sides has that calibration's servos instead of the
datasheet's (:class:`envs.servo.ServoCalibration`, ``python -m training.sysid``'s format): the
virtual robot's (``python -m envs.virtual_robot --servo-json``, its read delay as the servos'
extra read latency) and the batch simulator's (``LocomotionConfig.servo_params``). A policy
trained on a fitted calibration can so be walked on the robot whose log it was fitted to,
beside one trained on the datasheet's servos.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.bus import Bus
from deploy.controllers import TripodGaitController
from deploy.runtime import Runtime, RuntimeConfig
from envs import batch_controllers
from envs.locomotion import CommandConfig, LocomotionConfig, RandomizationConfig
from envs.servo import read_calibration
from envs.virtual_robot import MujocoBackend, VirtualRobot, calibrated_servos
from experiments import _report, compare
from hantr_rl import metrics

_ROOT = Path(__file__).resolve().parents[1]
"""The checkout, where ``python -m envs.virtual_robot`` runs."""
SAMPLE_PERIOD = 0.05
"""Interval at which the torso pose of the virtual robot is sampled [s]."""
FALL_UP = math.cos(math.radians(60.0))
"""The torso's z axis below this vertical component counts as a fall (the env's max_tilt)."""


class SimImu:
    """Gyro and gravity direction of the simulated torso, for policies that observe the IMU.

    The real robot's IMU driver is not part of ``deploy/`` yet; on the virtual robot the
    simulation stands in for it.
    """

    def __init__(self, robot: VirtualRobot) -> None:
        self.robot = robot

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Torso angular velocity (3,) [rad/s] and unit gravity (3,), both in the torso frame."""
        b = self.robot.backend
        with self.robot.bus.lock:
            a = b.idx.free_dof_adr
            gyro = b.data.qvel[a + 3 : a + 6].copy()  # free joint: angular velocity, local frame
            _, q = b.torso_pose()
        w, x, y, z = q / np.linalg.norm(q)
        # Third row of the rotation matrix (world z in the torso frame), negated: gravity.
        gravity = -np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
        return gyro, gravity


@dataclass
class BusRun:
    """One runtime run on the virtual robot: sampled torso poses and the runtime's summary.

    Attributes:
        t: sample times from the loop's start [s] (n,).
        pos: torso positions in the world (n, 3) [m].
        up: vertical component of the torso's z axis (n,) [-].
        summary: the runtime's :class:`deploy.runtime.RunSummary`.
        lag: simulated time the virtual robot fell behind the wall clock [s].
        loop_cycles: control cycles of the loop (ramps excluded).
        loop_time: wall time of the loop [s].
    """

    t: np.ndarray
    pos: np.ndarray
    up: np.ndarray
    summary: Any
    lag: float
    loop_cycles: int = 0
    loop_time: float = math.nan

    @property
    def mean_period(self) -> float:
        """Mean control period the loop kept [s]: longer than the contract's when it overran."""
        return self.loop_time / self.loop_cycles if self.loop_cycles else math.nan


def _controller(name: str, speed: float, period: float, bundle: Any, imu: Any) -> Any:
    if name == "learned":
        from deploy.controllers import PolicyController

        return PolicyController(bundle, imu if bundle.contract.needs_imu else None)
    return TripodGaitController(batch_controllers.gait_params(name, speed, period, "runtime"))


def run_on_bus(
    name: str,
    speed: float,
    seconds: float,
    bundle: Any = None,
    *,
    in_process: bool = False,
    servo_json: Path | None = None,
) -> BusRun:
    """Run controller ``name`` through the runtime on a fresh virtual robot for ``seconds``.

    The virtual robot runs in its own process unless ``in_process``; its servos are those of
    the calibration file ``servo_json`` (the datasheet's if None).
    """
    if not in_process:
        return _run_on_robot_process(name, speed, seconds, bundle, servo_json)
    servo: dict[str, Any] = {}
    read_latency = 0.0
    if servo_json is not None:
        servo, read_latency = calibrated_servos(read_calibration(servo_json))
    robot = VirtualRobot(MujocoBackend(initial="sit", **servo), read_latency=read_latency)
    path = robot.start()
    period = bundle.contract.control_period if name == "learned" else 0.02
    cfg = RuntimeConfig(rate=1.0 / period, command=(speed, 0.0, 0.0))
    samples: list[tuple[float, np.ndarray, float]] = []
    stop = threading.Event()

    def sample() -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            pos, _ = robot.torso_pose()
            samples.append((time.monotonic() - t0, pos, robot.backend.torso_up()))
            time.sleep(SAMPLE_PERIOD)

    try:
        with Bus.open(path) as bus:
            rt = Runtime(
                bus, _controller(name, speed, period, bundle, SimImu(robot)), cfg, out=_quiet
            )
            rt.startup()
            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            before, t0 = rt.summary.cycles, time.monotonic()
            try:
                rt.loop(seconds)
            finally:
                loop_time, loop_cycles = time.monotonic() - t0, rt.summary.cycles - before
                stop.set()
                sampler.join()
                rt.shutdown()
    finally:
        robot.stop()
    t = np.array([s[0] for s in samples])
    return BusRun(
        t=t,
        pos=np.stack([s[1] for s in samples]),
        up=np.array([s[2] for s in samples]),
        summary=rt.summary,
        lag=robot.backend.lag,
        loop_cycles=loop_cycles,
        loop_time=loop_time,
    )


def _quiet(_line: str) -> None:
    """Status lines of the runtime, not wanted in the report."""


def _run_on_robot_process(
    name: str, speed: float, seconds: float, bundle: Any, servo_json: Path | None
) -> BusRun:
    """:func:`run_on_bus` with ``python -m envs.virtual_robot`` in a child process."""
    from deploy.imu import Mti

    needs_imu = name == "learned" and bundle.contract.needs_imu
    period = bundle.contract.control_period if name == "learned" else 0.02
    cfg = RuntimeConfig(rate=1.0 / period, command=(speed, 0.0, 0.0))
    with tempfile.TemporaryDirectory() as tmp:
        pose_log = Path(tmp) / "pose.csv"
        cmd = [sys.executable, "-m", "envs.virtual_robot", "--initial", "sit"]
        cmd += ["--pose-log", str(pose_log)] + (["--imu"] if needs_imu else [])
        cmd += ["--servo-json", str(servo_json)] if servo_json is not None else []
        child = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=_ROOT
        )
        imu = None
        try:
            path = child.stdout.readline().strip()  # its pose log's clock starts about now
            t_child = time.monotonic()
            if not path:
                raise RuntimeError(f"the virtual robot did not start: {child.stderr.read()}")
            if needs_imu:
                imu = Mti.open(child.stdout.readline().strip())
                imu.configure()
            with Bus.open(path) as bus:
                ctrl = _controller(name, speed, period, bundle, imu)
                rt = Runtime(bus, ctrl, cfg, out=_quiet, imu=imu)
                rt.startup()
                before, t0 = rt.summary.cycles, time.monotonic()
                try:
                    rt.loop(seconds)
                finally:
                    loop_time, loop_cycles = time.monotonic() - t0, rt.summary.cycles - before
                    rt.shutdown()
        finally:
            if imu is not None:
                imu.close()
            child.send_signal(signal.SIGINT)
            _, err = child.communicate(timeout=30)
        final = json.loads(err.strip().splitlines()[-1])
        rows = np.loadtxt(pose_log, delimiter=",", skiprows=1, ndmin=2)
    # Samples of the loop, on its clock: t, x, y, z, qw, qx, qy, qz.
    t = rows[:, 0] - (t0 - t_child)
    keep = (t >= 0.0) & (t <= loop_time)
    t, rows = t[keep], rows[keep]
    qx, qy = rows[:, 5], rows[:, 6]
    return BusRun(
        t=t,
        pos=rows[:, 1:4],
        up=1.0 - 2.0 * (qx * qx + qy * qy),
        summary=rt.summary,
        lag=float(final["lag"]),
        loop_cycles=loop_cycles,
        loop_time=loop_time,
    )


def bus_metrics(run: BusRun, warmup: float) -> dict[str, float]:
    """Speed along +x, torso world-z std and fall of one bus run, after ``warmup`` [s]."""
    keep = run.t >= warmup
    t, pos = run.t[keep], run.pos[keep]
    fell = bool(np.any(run.up < FALL_UP))
    dt = float(np.mean(np.diff(t))) if t.size > 1 else math.nan
    xy = pos[:, None, :2]
    return {
        "speed": float(metrics.speed_along(xy, np.zeros(1), dt)[0]) if t.size > 1 else math.nan,
        "height_std": float(metrics.height_std(pos[:, None, 2])[0]),
        "falls": float(fell),
    }


def sim_metrics(
    name: str,
    speed: float,
    seconds: float,
    warmup: float,
    bundle: Any,
    n: int,
    servo_json: Path | None = None,
):
    """The same controller on the batch simulator, nominal robot: per-episode metrics.

    ``height_std`` is the torso's world z, as the bus side measures it. The robot's servos are
    those of the calibration file ``servo_json`` (the datasheet's if None).
    """
    base = LocomotionConfig(
        init_yaw=0.0,
        command=CommandConfig(resample_time=1e4),
        randomization=RandomizationConfig(enabled=False),
        servo_params=None if servo_json is None else str(servo_json),
    )
    ctrl = batch_controllers.LearnedController(bundle.path) if name == "learned" else None
    ctrl = ctrl or batch_controllers.GaitController(name)
    cfg = ctrl.config(base)
    steps = int(round(seconds / cfg.ctrl_dt))
    base = dataclasses.replace(base, episode_length=steps + 1)
    trace = compare.run_batch(ctrl, base, np.full(n, speed), steps, seed=0)
    start = int(round(warmup / trace.dt))
    out = compare.episode_metrics(trace, start)
    # The bus side logs the torso alone, so both sides' height std is the torso's world z: on
    # the flat floor, its height above the terrain. The benchmark's support-plane height also
    # moves with the feet's contact set (1.61 against 1.24 mm for `tripod` here, measured).
    out["height_std"] = np.array([_z_std(trace, i, start) for i in range(n)])
    return out


def _z_std(trace: Any, i: int, start: int) -> float:
    """Std of episode ``i``'s torso world z from step ``start`` to its first end [m]."""
    ends = np.flatnonzero(trace.done[:, i])
    end = int(ends[0]) if ends.size else trace.done.shape[0]
    if end - start < 2:
        return math.nan
    return float(metrics.height_std(trace.torso_z[start:end, i : i + 1])[0])


def main(argv: Sequence[str] | None = None) -> int:
    """Run the comparison and write its report; returns the exit status."""
    ap = argparse.ArgumentParser(
        prog="python -m experiments.compare_bus", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--bundle", help="exported policy bundle (omit for the gaits only)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per controller on the bus")
    ap.add_argument("--seconds", type=float, default=10.0, help="walking time per run [s]")
    ap.add_argument("--warmup", type=float, default=1.0, help="ignored start of a run [s]")
    ap.add_argument("--speed", type=float, default=0.15, help="forward command [m/s]")
    ap.add_argument("--only", help="comma-separated controllers (learned, tripod, non_adaptive)")
    ap.add_argument(
        "--in-process",
        action="store_true",
        help="run the virtual robot in this process, as before (its threads take the loop's CPU)",
    )
    ap.add_argument(
        "--servo-params",
        type=Path,
        help="the robot's servos on both sides, from a calibration (python -m training.sysid's"
        " format; default: the datasheet's)",
    )
    ap.add_argument("--out", help="output folder (default out/experiments/compare_bus)")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = ap.parse_args(argv)
    if args.repeats < 1 or not args.seconds > args.warmup >= 0 or not args.speed > 0:
        ap.error("need --repeats >= 1, --seconds > --warmup >= 0 and --speed > 0")
    if args.servo_params is not None:
        try:  # before any run, as the virtual robot would refuse it
            calibrated_servos(read_calibration(args.servo_params))
        except ValueError as exc:
            ap.error(f"--servo-params {args.servo_params}: {exc}")
    bundle = None
    names = ["tripod", "non_adaptive"]
    if args.bundle:
        from deploy.bundle import load_bundle

        bundle = load_bundle(args.bundle, backend="numpy")
        names.insert(0, "learned")
    if args.only:
        wanted = args.only.split(",")
        if not set(wanted) <= set(names):
            ap.error(f"--only takes some of {', '.join(names)} (learned needs --bundle)")
        names = [n for n in names if n in wanted]
    out = _report.out_dir("compare_bus", args.out)
    rows, csv_rows = [], []
    for name in names:
        sim = sim_metrics(
            name, args.speed, args.seconds, args.warmup, bundle, args.repeats, args.servo_params
        )
        runs = [
            run_on_bus(
                name,
                args.speed,
                args.seconds,
                bundle,
                in_process=args.in_process,
                servo_json=args.servo_params,
            )
            for _ in range(args.repeats)
        ]
        bus = [bus_metrics(r, args.warmup) for r in runs]
        cells = {}
        for key in ("speed", "height_std", "falls"):
            scale = 1e3 if key == "height_std" else 1.0
            s_iv = metrics.summarize(sim[key])
            b_iv = metrics.summarize(np.array([b[key] for b in bus]))
            cells[key] = (s_iv, b_iv, scale)
            for where, iv in (("batch_sim", s_iv), ("runtime_bus", b_iv)):
                csv_rows.append([name, where, key, iv.mean, iv.low, iv.high, iv.n])
        summ = [r.summary for r in runs]
        rows.append(
            [name]
            + [f"{c[0].mean * c[2]:.3g} / {c[1].mean * c[2]:.3g}" for c in cells.values()]
            + [
                f"{1e3 * np.mean([s.mean_compute_s for s in summ]):.2f}",
                f"{1e3 * np.mean([r.mean_period for r in runs]):.1f}",
                f"{1e3 * max(s.max_cycle_s for s in summ):.0f}",
                f"{np.mean([s.overruns / max(1, s.cycles) for s in summ]):.1%}",
                f"{sum(s.holds for s in summ)}",
                f"{sum(s.read_failures for s in summ)}",
                f"{np.mean([s.bulk_read for s in summ]):.0%}",
                f"{sum(r.lag for r in runs):.2f}",
            ]
        )
        print(f"{name}: " + ", ".join(rows[-1][1:4]))
    header = [
        "controller",
        "speed [m/s] sim / bus",
        "z std [mm] sim / bus",
        "falls sim / bus",
        "compute [ms]",
        "period [ms]",
        "max cycle [ms]",
        "overruns",
        "holds",
        "failed reads",
        "BULK_READ",
        "sim lag [s]",
    ]
    md = (
        "# Through the runtime on the virtual bus\n\n"
        f"`python -m experiments.compare_bus {' '.join(argv)}`: {args.repeats} runs of "
        f"{args.seconds:g} s per controller at {args.speed:g} m/s forward, metrics after "
        f"{args.warmup:g} s. *sim*: the batch simulator, nominal robot (mean of {args.repeats} "
        f"seeds; servos: {args.servo_params or 'the datasheet'}); *bus*: the robot's runtime "
        "over Protocol 1.0 on the MuJoCo virtual robot "
        "(mean of the runs). Compute: the runtime's controller and safety time per cycle; "
        "period: the loop's mean control period (the contract's, unless cycles overran: the "
        "gait and the policy advance once a cycle, so a longer period walks slower); "
        "max cycle: the longest control cycle, bus included; sim lag: simulated time the "
        "virtual robot fell behind the wall clock (CPU overload).\n\n"
        + _report.markdown_table(header, rows)
        + "\n"
    )
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["controller", "where", "metric", "mean", "low", "high", "n"])
    w.writerows(csv_rows)
    _report.atomic_write_text(out / "results.csv", buf.getvalue())
    _report.atomic_write_text(out / "results.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
