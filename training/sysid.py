"""``python -m training.sysid LOG.csv [LOG2.csv ...] --out servo.json``: servo identification.

Fits the simulator's AX-12A servos (compliance margin and slope, punch, supply voltage or stall
torque and no-load speed, gearbox friction and damping, read delay and jitter, optionally a
torque scale per joint group) to ``hantr-deploy`` logs recorded with the torso on a stand
(``hantr-deploy --sysid``) or, with ``--ground``, walked on flat ground, by replaying the logged
goals in the simulator (:mod:`envs.sysid`).
Writes ``servo.json`` (the calibration that ``train.py env.servo_params=servo.json`` trains on,
the uncertainties, the error before and after) and ``servo.png`` next to it, each atomically.

Exit status: 0 after a converged fit; 1 when the fit did not converge (nothing is written);
2 for a log that cannot be used or bad arguments (the message says what to fix).

This module only parses arguments; the simulator (mujoco) is imported when a fit starts, so the
command answers ``--help`` and a bad argument without loading it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_USAGE = 0, 1, 2


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    ap = argparse.ArgumentParser(
        prog="python -m training.sysid",
        description="Fit the simulator's servo model to hantr-deploy CSV logs (torso on a"
        " stand, e.g. hantr-deploy --sysid --log LOG.csv; or walked on flat ground, --ground).",
    )
    ap.add_argument("logs", nargs="+", type=Path, metavar="LOG.csv", help="hantr-deploy logs")
    ap.add_argument("--out", type=Path, required=True, help="the calibration JSON to write")
    ap.add_argument("--plot", type=Path, default=None, help="the plot (default: --out as .png)")
    ap.add_argument("--no-plot", action="store_true", help="write no plot")
    ap.add_argument("--bus-schedule", choices=("runtime", "thesis"), default="runtime")
    ap.add_argument("--no-bulk-read", action="store_true", help="the logs used single READs")
    ap.add_argument(
        "--strength",
        choices=("voltage", "torque-speed"),
        default="voltage",
        help="fit the supply voltage (datasheet torque and speed), or the stall torque and"
        " no-load speed at the logged voltage",
    )
    ap.add_argument("--group-scales", action="store_true", help="a torque scale per joint group")
    ap.add_argument("--fix", action="append", default=[], metavar="NAME", help="hold at nominal")
    ap.add_argument(
        "--ground",
        action="store_true",
        help="the logs were walked with the torso free on flat ground (any hantr-deploy run,"
        " from sitting): replay each whole on the floor instead of on a stand",
    )
    ap.add_argument("--segment-seconds", type=float, default=3.0)
    ap.add_argument("--max-iterations", type=int, default=30)
    ap.add_argument("--threads", type=int, default=0, help="batch stepper threads (0: all)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Run the identification; return the exit status."""
    args = build_parser().parse_args(argv)
    from deploy.runlog import LogError, read_log
    from envs.sysid import FitError, SysidConfig, identify
    from envs.sysid_report import report, write_json, write_plot

    try:
        config = SysidConfig(
            bus_schedule=args.bus_schedule,
            bulk_read=not args.no_bulk_read,
            strength=args.strength,
            group_scales=args.group_scales,
            fixed=tuple(args.fix),
            ground=args.ground,
            segment_seconds=args.segment_seconds,
            max_iterations=args.max_iterations,
            nthread=args.threads,
        )
    except ValueError as exc:  # the arguments
        print(f"sysid: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        logs = [read_log(path) for path in args.logs]
        fit = identify(logs, config, progress=lambda s: print(s, flush=True))
    except LogError as exc:  # a log (only: any other error is a bug, and shows as one)
        print(f"sysid: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except FitError as exc:
        print(f"sysid: the fit did not converge: {exc}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    write_json(args.out, report(fit, logs, config))
    print(f"sysid: wrote {args.out}")
    if not args.no_plot:
        plot = args.plot or args.out.with_suffix(".png")
        write_plot(plot, fit)
        print(f"sysid: wrote {plot}")
    for name, value in fit.values.items():
        flag = "" if fit.identifiable[name] else "  (not determined by the data: near its prior)"
        print(f"  {name:20s} {value:.5g} +- {fit.std[name]:.2g}{flag}")
    for part, rms in fit.rms.items():
        print(
            f"  RMS joint error, {part} segments: nominal {rms['nominal'] * 1e3:.2f} mrad,"
            f" fitted {rms['fitted'] * 1e3:.2f} mrad"
        )
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
