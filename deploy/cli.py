"""``hantr-deploy``: run a gait or an exported policy on HAntR (or on a virtual bus).

Examples::

    hantr-deploy --port /dev/ttyUSB0 --gait tripod --duration 30 --log run.csv
    hantr-deploy --port /dev/ttyUSB0 --policy runs/flat/bundle --command 0.2,0,0
    hantr-deploy --port /dev/ttyUSB0 --imu /dev/ttyUSB1 --policy runs/imu/bundle
    hantr-deploy --port /dev/ttyUSB0 --pose sit
    hantr-deploy --port /dev/pts/5 --gait tripod --dry-run      # reads, prints, no torque
    hantr-deploy --port /dev/ttyUSB0 --sysid --log sysid.csv    # torso on a stand: a log to fit

Ctrl-C (or SIGTERM) ends the run in order: the robot sits down and its torque goes off; a
second Ctrl-C skips the sit ramp. With ``--imu`` the Xsens MTi-30 is configured and read every
cycle: stale data hold the robot, a tilt beyond ``--max-tilt`` sits it down, and policies trained
with ``use_imu`` observe it (without ``--imu`` they are refused).

Exit status: 0 after a normal or interrupted run, 1 after a safety stop, 2 for bad arguments or a
start-up failure (the message says what to fix).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hantr_rl import spec

from . import protocol as p
from . import xbus
from .bus import Bus, BusError
from .controllers import Controller, HoldPose, TripodGaitController, home_pose, sit_pose
from .csvlog import CsvLog
from .imu import ImuError, Mti
from .priority import raised_priority
from .runtime import DEFAULT_RATE_HZ, Runtime, RuntimeConfig, StartupError, stop_on_signals
from .safety import DEFAULT_MAX_TILT, SafetyLimits
from .schedule import SCHEDULES

EXIT_OK, EXIT_SAFETY, EXIT_USAGE = 0, 1, 2


def parse_command(text: str) -> tuple[float, float, float]:
    """``"vx,vy,yaw"`` -> a velocity command [m/s, m/s, rad/s] (an argparse ``type``)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(
            f"expected vx,vy,yaw (m/s, m/s, rad/s) such as 0.2,0,0; got {text!r}"
        )
    return values  # type: ignore[return-value]


def threshold_file(path: Path) -> Path:
    """``--thresholds``: the model file itself, or the one a bundle directory names.

    Raises:
        BundleError: a bundle without a threshold model.
    """
    return _bundle_file(path, "threshold_file", "learned thresholds", "threshold_model.npz")


def detector_file(path: Path) -> Path:
    """``--detector``: the detector file itself, or the one a bundle directory names.

    Raises:
        BundleError: a bundle without a strike detector.
    """
    return _bundle_file(path, "detector_file", "strike detector", "strike_detector.npz")


def _bundle_file(path: Path, attr: str, what: str, example: str) -> Path:
    from .bundle import BundleError, load_bundle

    if not path.is_dir():
        return path
    found = getattr(load_bundle(path, backend="numpy"), attr)
    if found is None:
        raise BundleError(
            f"{path}: this bundle has no {what}; train with thresholds.enabled=true "
            f"or pass a {example}"
        )
    return found


def load_detector(path: Path, bus_schedule: str, period: float) -> Any:
    """The strike detector of ``--detector``, checked against the loop it will run on.

    Raises:
        BundleError: it was fitted on another bus schedule or control period, or the file is
            not a detector this code reads.
    """
    from hantr_rl.strike_detector import StrikeDetector

    from .bundle import BundleError

    file = detector_file(path)
    try:
        det = StrikeDetector.load(file)
    except ValueError as exc:
        raise BundleError(str(exc)) from None
    if det.bus_schedule != bus_schedule or abs(det.control_period - period) > 1e-9:
        raise BundleError(
            f"{file}: the detector was fitted on the {det.bus_schedule!r} bus schedule at "
            f"{1.0 / det.control_period:g} Hz; this run reads the {bus_schedule!r} schedule at "
            f"{1.0 / period:g} Hz: match --bus-schedule and --rate, or refit the detector"
        )
    return det


def build_parser() -> argparse.ArgumentParser:
    """The CLI's argument parser."""
    ap = argparse.ArgumentParser(
        prog="hantr-deploy",
        description="Run the tripod gait, an exported policy or a fixed pose on HAntR's 24"
        " AX-12A servos, behind a safety filter (joint limits with the Coxa cable limit, rate"
        " limits, watchdog, temperature and voltage checks).",
    )
    ap.add_argument("--port", required=True, help="serial device, e.g. /dev/ttyUSB0 or a pty")
    what = ap.add_mutually_exclusive_group(required=True)
    what.add_argument("--gait", choices=("tripod",), help="the thesis's fixed-threshold gait")
    what.add_argument("--policy", type=Path, help="directory of an exported policy bundle")
    what.add_argument("--pose", choices=("sit", "home"), help="go to a pose and hold it")
    what.add_argument(
        "--sysid",
        action="store_true",
        help="servo identification routine (deploy.sysid), torso on a stand, legs in the air:"
        " steps and chirps per joint group inside the safety limits; needs --log; fit the log"
        " with python -m training.sysid",
    )
    ap.add_argument("--dry-run", action="store_true", help="no torque: read and print goals")
    ap.add_argument(
        "--rate",
        type=float,
        default=None,
        help=f"control rate [Hz] (default {DEFAULT_RATE_HZ:g}, or the bundle's period)",
    )
    ap.add_argument(
        "--duration", type=float, default=None, help="run time [s] (default: until Ctrl-C)"
    )
    ap.add_argument("--log", type=Path, default=None, help="CSV log file")
    ap.add_argument("--baud", type=int, default=p.DEFAULT_BAUD, help="bus speed [bit/s]")
    ap.add_argument(
        "--command",
        type=parse_command,
        default=(0.0, 0.0, 0.0),
        help="policy velocity command vx,vy,yaw [m/s, m/s, rad/s]",
    )
    ap.add_argument(
        "--direction", type=float, default=0.0, help="tripod gait direction of travel [deg]"
    )
    ap.add_argument(
        "--yaw-rate",
        type=float,
        default=0.0,
        help="tripod gait turning rate [rad/s], counter-clockwise (0: the thesis's straight gait)",
    )
    ap.add_argument(
        "--thresholds",
        type=Path,
        help="tripod gait: learned strike thresholds instead of the fixed ones made for the loop"
        " (Table 6 on the thesis's, spec.STRIKE_THRESHOLD_TABLES): a threshold_model.npz,"
        " or a bundle directory whose run fitted them",
    )
    ap.add_argument(
        "--detector",
        type=Path,
        help="a learned strike detector decides the gait's strikes instead of its threshold"
        " (hantr_rl.strike_detector), for --gait tripod or a residual --policy (whose policy"
        " was trained with the thresholds): a strike_detector.npz, or a bundle directory whose"
        " run fitted one",
    )
    ap.add_argument("--no-bulk-read", action="store_true", help="never use BULK_READ")
    ap.add_argument(
        "--bus-schedule",
        choices=SCHEDULES,
        default=None,
        help="runtime: read, decide, SYNC_WRITE (the default); thesis: each servo's WRITE then"
        " READ, Femurs first, in the thesis's 50 ms loop (deploy.schedule)",
    )
    ap.add_argument(
        "--usb-latency-ms",
        type=float,
        default=p.DEFAULT_USB_LATENCY * 1e3,
        help="adapter turnaround [ms] for the bus deadlines (FTDI: set its latency timer to 1)",
    )
    ap.add_argument(
        "--imu",
        metavar="PORT",
        help="serial device of the Xsens MTi-30 (or a virtual MTi's pty), read every cycle:"
        " stale data hold the robot, a tilt beyond --max-tilt sits it down; policies trained"
        " with use_imu need it",
    )
    ap.add_argument("--imu-baud", type=int, default=xbus.DEFAULT_BAUD, help="MTi speed [bit/s]")
    ap.add_argument(
        "--max-tilt",
        type=float,
        default=None,
        help=f"torso tilt from upright that sits the robot down [deg] (default"
        f" {math.degrees(DEFAULT_MAX_TILT):.1f}, the thesis's Table 8 3-DoF fall); needs --imu",
    )
    ap.add_argument(
        "--backend", choices=("auto", "onnx", "numpy"), default="auto", help="policy evaluator"
    )
    ap.add_argument("-v", "--verbose", action="store_true", help="log bus details")
    return ap


def _controller(
    args: argparse.Namespace, rate: float | None, imu: Mti | None = None
) -> tuple[Controller, float]:
    """The controller the arguments ask for and the rate [Hz] to run it at.

    Raises:
        BundleError: among others, a policy that observes the IMU and no ``imu``.
    """
    if args.policy is not None:
        from .bundle import BundleError, load_bundle
        from .controllers import PolicyController

        bundle = load_bundle(args.policy, backend=args.backend)
        period = bundle.contract.control_period
        if rate is not None and not math.isclose(1.0 / rate, period, rel_tol=1e-6):
            raise ValueError(
                f"the policy was trained at {1.0 / period:g} Hz; --rate {rate:g} would change"
                " its dynamics: drop --rate or re-export"
            )
        trained = bundle.contract.bus_schedule
        trained_name = "runtime" if trained is None else trained.name
        if args.bus_schedule is not None and args.bus_schedule != trained_name:
            raise ValueError(
                f"the policy was trained under the {trained_name!r} bus schedule;"
                f" --bus-schedule {args.bus_schedule} would change when its observations are"
                " read: drop --bus-schedule or re-export"
            )
        args.bus_schedule = trained_name
        detector = None
        if args.detector is not None:
            if bundle.contract.action_mode != "residual":
                raise BundleError(
                    f"--detector decides the strikes of a residual policy's gait; this policy's"
                    f" action mode is {bundle.contract.action_mode!r}: drop --detector"
                )
            detector = load_detector(args.detector, trained_name, period)
        return PolicyController(bundle, imu, detector), 1.0 / period
    rate = DEFAULT_RATE_HZ if rate is None else rate
    if args.gait == "tripod":
        from hantr_rl import gait_np

        # The strike thresholds made for the loop the gait runs on (Table 6 on the thesis's).
        params = gait_np.GaitParams(
            direction=math.radians(args.direction),
            yaw_rate=args.yaw_rate,
            control_period=1.0 / rate,
            strike_table=args.bus_schedule or "runtime",
        )
        model = detector = None
        if args.thresholds is not None and args.detector is not None:
            raise SystemExit("hantr-deploy: give --thresholds or --detector, not both")
        if args.thresholds is not None:
            from hantr_rl.thresholds import ThresholdModel

            model = ThresholdModel.load(threshold_file(args.thresholds))
        if args.detector is not None:
            detector = load_detector(args.detector, args.bus_schedule or "runtime", 1.0 / rate)
        return TripodGaitController(params, model, detector), rate
    if args.sysid:
        from .sysid import SysidController

        return SysidController(limits=SafetyLimits()), rate
    pose = sit_pose() if args.pose == "sit" else home_pose()
    return HoldPose(pose, name=f"pose_{args.pose}"), rate


def _limits(controller: Controller, max_tilt: float | None = None) -> SafetyLimits:
    """Default limits, narrowed to a policy's own joint range where it is narrower.

    ``max_tilt`` [rad] replaces the default tilt limit.
    """
    limits = SafetyLimits() if max_tilt is None else SafetyLimits(max_tilt=max_tilt)
    contract = getattr(controller, "contract", None)
    if contract is None:
        return limits
    return dataclasses.replace(
        limits,
        lower=np.maximum(limits.lower, contract.joint_lower),
        upper=np.minimum(limits.upper, contract.joint_upper),
    )


def _open_imu(args: argparse.Namespace) -> Mti | None:
    """The MTi of ``--imu``, configured and measuring; None without ``--imu``.

    Raises:
        ImuError: it cannot be opened or does not take the configuration (the message says
            what to check).
    """
    if args.imu is None:
        return None
    try:
        imu = Mti.open(args.imu, args.imu_baud)
    except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
        raise ImuError(
            f"cannot open the IMU at {args.imu} ({exc}); check the device path, that the MTi is"
            " plugged in and that you may use it (group dialout)"
        ) from exc
    try:
        imu.configure()
    except ImuError:
        imu.close()
        raise
    return imu


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``hantr-deploy``; return the exit status."""
    ap = build_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING)
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate > 0):
        ap.error(f"--rate must be a positive number of Hz, got {args.rate}")
    if args.duration is not None and not args.duration > 0:
        ap.error(f"--duration must be positive [s], got {args.duration}")
    if args.max_tilt is not None and args.imu is None:
        ap.error("--max-tilt needs --imu: only the IMU measures the tilt")
    if args.sysid and args.log is None:
        ap.error("--sysid needs --log FILE: the log is what python -m training.sysid fits")
    imu = None
    try:
        imu = _open_imu(args)
        rate = args.rate
        if rate is None and args.bus_schedule == "thesis":
            rate = 1.0 / spec.CONTROL_PERIOD  # the thesis's loop
        controller, rate = _controller(args, rate, imu)
        max_tilt = None if args.max_tilt is None else math.radians(args.max_tilt)
        schedule = {} if args.bus_schedule is None else {"bus_schedule": args.bus_schedule}
        config = RuntimeConfig(
            **schedule,
            rate=rate,
            limits=_limits(controller, max_tilt),
            command=args.command,
            dry_run=args.dry_run,
            use_bulk_read=False if args.no_bulk_read else None,
        )
    except (ValueError, ImportError, FileNotFoundError, ImuError) as exc:
        if imu is not None:
            imu.close()
        print(f"hantr-deploy: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        bus = Bus.open(args.port, args.baud, usb_latency=args.usb_latency_ms * 1e-3)
    except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
        if imu is not None:
            imu.close()
        print(
            f"hantr-deploy: error: cannot open {args.port} ({exc}); check the device path, that"
            " the adapter is plugged in and that you may use it (group dialout)",
            file=sys.stderr,
        )
        return EXIT_USAGE
    log = CsvLog(args.log) if args.log else None
    runtime = Runtime(bus, controller, config, log=log, out=lambda s: print(s, flush=True), imu=imu)
    duration = args.duration
    if args.sysid:  # the routine, then the run ends (a shorter --duration cuts it)
        routine = controller.profile.duration  # type: ignore[attr-defined]
        duration = routine if duration is None else min(duration, routine)
        print(f"hantr-deploy: sysid routine of {routine:.0f} s; the torso must be on a stand")
    try:
        with stop_on_signals(runtime), raised_priority():
            summary = runtime.run(duration)
    except StartupError as exc:
        print(f"hantr-deploy: start-up failed: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BusError as exc:
        print(f"hantr-deploy: bus error: {exc}", file=sys.stderr)
        return EXIT_SAFETY
    finally:
        if log is not None:
            log.close()
        bus.close()
        if imu is not None:
            imu.close()
            print(f"hantr-deploy: IMU: {imu.stats.summary()}", flush=True)
    print(
        f"hantr-deploy: {summary.stop_reason}; {summary.cycles} cycles, {summary.overruns}"
        f" overruns, {summary.holds} holds, {summary.read_failures} failed reads,"
        f" longest cycle {summary.max_cycle_s * 1e3:.1f} ms, mean compute"
        f" {summary.mean_compute_s * 1e3:.2f} ms, bulk read {'on' if summary.bulk_read else 'off'}",
        flush=True,
    )
    return EXIT_SAFETY if summary.stop_reason.startswith("safety stop") else EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
