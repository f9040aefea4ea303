"""Benchmark: a learned policy against the thesis's fixed-threshold and non-adaptive tripod gaits.

    python -m experiments.compare [--bundle runs/<run>/bundle] [--seeds 32] [--seconds 20]
        [--speeds 0.1,0.2,0.3] [--terrains flat,rough_low,rough_high,slope,steps]
        [--servo-params servo.json] [--only learned,learned_gait] [--out out/experiments/compare]

runs, in batch on the CPU backend (:class:`envs.batch_env.BatchLocomotion`), every controller on
every terrain at every commanded forward speed over ``--seeds`` randomised robots (friction,
masses, payload, Tibia lengths, servo gains, read latency: the same draws for every controller),
and reports per terrain, speed and controller the mean and 95% interval over seeds of the
metrics of :mod:`hantr_rl.metrics`. It writes ``results.md`` (tables, thesis numbers beside
ours), ``results.csv`` (long format) and plots: traces of the torso's height above its feet like
the thesis's Fig. 16,
and per-terrain comparisons. A progress bar shows the simulated steps.

Controllers:

- ``learned``: the exported policy bundle (``--bundle``), evaluated by the same numpy network the
  robot runs (:mod:`deploy.bundle`); the task is configured from the bundle's contract (action
  mode and scale, control period, command scales, IMU) and its observation layout is checked
  against the contract, so the policy sees exactly what it was trained on;
- ``learned_gait`` (``residual`` bundles): the gait under the policy with zero residuals, a
  fixed-threshold tripod gait with the bundle's own stride, lift and descent;
- ``tripod``: the thesis's seamless tripod gait (adaptive mode) on the environment's loop (the
  runtime's bus schedule, 20 ms), with the fixed thresholds made for that loop by the thesis's
  rule (``spec.STRIKE_THRESHOLD_TABLES["runtime"]``: Table 6 was read off errors read right
  after the write, and this loop reads them 14 to 17 ms later);
- ``tripod_thesis``: the same gait as the thesis ran it, with Table 6 on the thesis's loop (its
  bus schedule, 50 ms), at the commanded speeds its swing fits into that loop (a speed it cannot
  walk is reported as not run, with the reason);
- ``non_adaptive``: the gait without strike detection, feet to a fixed height.

Every robot starts facing +x (``init_yaw = 0``), so forward is up the slope and the steps. The
gaits' foottip speed is set so that their nominal support speed equals the commanded speed
(:meth:`hantr_rl.gait.GaitParams.for_body_speed`).
Metrics are taken after a ``--warmup`` (the robot drops onto its feet and starts its gait) and
up to the first fall; a fall counts in ``falls`` and ends that episode's other metrics.

With ``--servo-params`` the robots are randomised about a servo calibration (``python -m
training.sysid``'s ``servo.json``, :attr:`envs.locomotion.LocomotionConfig.servo_params`) instead
of the datasheet's servo: the benchmark on the robot a log was fitted to.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from envs.batch_controllers import (
    TERRAINS,
    Controller,
    GaitController,
    LearnedController,
    ZeroResidualController,
)
from envs.batch_env import BatchLocomotion
from envs.gait_policy import privileged_slices
from envs.locomotion import CommandConfig, LocomotionConfig
from experiments import _report
from hantr_rl import metrics, spec

METRICS: tuple[tuple[str, str, float], ...] = (
    ("speed", "speed [m/s]", 1.0),
    ("tracking_error", "tracking error [m/s]", 1.0),
    ("yaw_drift", "yaw drift [deg/s]", 180.0 / math.pi),
    ("height_std", "height std above the feet [mm]", 1e3),
    ("precision", "strike precision", 1.0),
    ("recall", "strike recall", 1.0),
    ("latency", "strike delay [ms]", 1e3),
    ("midair_stops", "midair stops [1/s]", 1.0),
    ("body_lifts", "body lifts", 1.0),
    ("falls", "falls", 1.0),
    ("torque_sq", "sum sq. torque [N^2 m^2]", 1.0),
    ("foot_slip", "foot slip [m/s]", 1.0),
)
"""(key, column title, display scale) of every reported metric, in table order."""


# --------------------------------------------------------------------------------------------
# Rollouts
# --------------------------------------------------------------------------------------------


@dataclass
class Trace:
    """Time-major records of one batched run (T, N, ...), numpy; see :func:`run_batch`."""

    dt: float
    speeds: np.ndarray
    torso_xy: np.ndarray
    torso_z: np.ndarray
    heading: np.ndarray
    feet_xy: np.ndarray
    feet_z: np.ndarray
    contact: np.ndarray
    torque_sq: np.ndarray
    fell: np.ndarray
    done: np.ndarray
    detected: np.ndarray | None
    swinging: np.ndarray | None
    read_contact: np.ndarray | None
    """True contacts in the observation each decision was made on (T, N, 6): a strike detected
    from a reading is judged against the feet as they were at that reading, not after the step
    it commanded (``contact``, one period later)."""


def run_batch(
    controller: Controller,
    base: LocomotionConfig,
    speeds: np.ndarray,
    steps: int,
    seed: int,
    nthread: int = 0,
    progress: Callable[[int], None] | None = None,
) -> Trace:
    """Run ``controller`` on ``len(speeds)`` environments for ``steps`` control periods.

    Args:
        controller: the controller.
        base: task configuration (terrain etc.); the controller adapts it.
        speeds: commanded forward speed of each environment (N,) [m/s].
        steps: control periods ``T``.
        seed: seed of the batch (the same seed gives every controller the same robots).
        nthread: ``mujoco.batch`` threads (0: all CPUs).
        progress: called with the number of steps done since the last call.

    Returns:
        The records, one row per control period after the step.
    """
    cfg = controller.config(base)
    env = BatchLocomotion(len(speeds), cfg, nthread=nthread, seed=seed)
    task = env.task
    command = np.stack([speeds, np.zeros_like(speeds), np.zeros_like(speeds)], axis=-1)
    env.reset()
    obs = env.set_command(command)
    controller.start(env, speeds)
    qpos, site_xpos = env.batch.bind("qpos"), env.batch.bind("site_xpos")
    fq, feet = task.idx.free_qpos_adr, np.asarray(task.idx.foot_site_id)
    priv = privileged_slices(task)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in Trace.__dataclass_fields__}
    sl, scale = priv["contact"]
    for _ in range(steps):
        out = controller.act(obs)
        read_contact = np.asarray(obs["privileged_state"])[:, sl] / scale > 0.5
        res = env.step(out.action)
        # The physics state after the step: for a reset environment the new episode's start,
        # which the fall flag (and truncation at the first fall) keeps out of the metrics.
        rec["torso_xy"].append(qpos[:, fq : fq + 2].copy())
        rec["torso_z"].append(qpos[:, fq + 2].copy())
        rec["heading"].append(metrics.heading(qpos[:, fq + 3 : fq + 7]))
        rec["feet_xy"].append(site_xpos[:, feet, :2].copy())
        rec["feet_z"].append(site_xpos[:, feet, 2].copy())
        p = np.asarray(res.obs["privileged_state"])
        rec["contact"].append(p[:, sl] / scale > 0.5)
        rec["torque_sq"].append(np.asarray(res.metrics["reward/torques"]))
        rec["fell"].append(np.asarray(res.metrics["fall"]) > 0)
        rec["done"].append(res.done > 0)
        if out.detected is not None:
            rec["detected"].append(out.detected)
            rec["swinging"].append(out.swinging)
            rec["read_contact"].append(read_contact)
        if res.done.any():
            controller.restart(res.done > 0)
        obs = env.set_command(command)
        if progress is not None:
            progress(1)
    arrays = {k: np.stack(v) if v else None for k, v in rec.items() if k not in ("dt", "speeds")}
    return Trace(dt=cfg.ctrl_dt, speeds=np.asarray(speeds), **arrays)


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


def _support(trace: Trace, s: slice, e: slice) -> np.ndarray:
    """:func:`hantr_rl.metrics.support_height` of time slice ``s`` and episodes ``e``, (T, n)."""
    torso = np.concatenate([trace.torso_xy[s, e], trace.torso_z[s, e][..., None]], axis=-1)
    feet = np.concatenate([trace.feet_xy[s, e], trace.feet_z[s, e][..., None]], axis=-1)
    return metrics.support_height(torso, feet, trace.contact[s, e])


def episode_metrics(trace: Trace, warmup: int) -> dict[str, np.ndarray]:
    """Per-episode metrics (N,) from ``warmup`` to the first fall (or the end).

    Strike metrics are NaN for controllers without a strike detector.
    """
    n = trace.speeds.shape[0]
    out = {k: np.full(n, np.nan) for k, _, _ in METRICS}
    dt = trace.dt
    for i in range(n):
        end = trace.done.shape[0]
        fell_at = np.flatnonzero(trace.done[:, i])
        if fell_at.size:
            end = int(fell_at[0])  # the record at a done step is already the next episode
        out["falls"][i] = float(trace.fell[:, i].any())
        if end - warmup < 2:
            continue
        s, e = slice(warmup, end), slice(i, i + 1)  # one episode's time slice, keep the N axis

        def col(a: np.ndarray, s: slice = s, e: slice = e) -> np.ndarray:
            return a[s, e]

        heading0 = trace.heading[warmup, i : i + 1]
        xy = col(trace.torso_xy)
        out["speed"][i] = metrics.speed_along(xy, heading0, dt)[0]
        vel = np.diff(xy, axis=0) / dt
        cmd = trace.speeds[i] * np.stack(
            [np.cos(col(trace.heading)[1:]), np.sin(col(trace.heading)[1:])], axis=-1
        )
        out["tracking_error"][i] = metrics.tracking_error(vel, cmd)[0]
        out["yaw_drift"][i] = metrics.yaw_drift(col(trace.heading), dt)[0]
        support = _support(trace, s, e)
        out["height_std"][i] = metrics.height_std(support)[0]
        out["body_lifts"][i] = metrics.body_lifts(support)[0]
        out["torque_sq"][i] = metrics.torque_effort(col(trace.torque_sq), dt)[0]
        out["foot_slip"][i] = metrics.foot_slip(col(trace.feet_xy), col(trace.contact), dt)[0]
        if trace.detected is not None:
            st = metrics.strike_stats(
                col(trace.detected), col(trace.read_contact), col(trace.swinging), dt
            )
            for k in ("precision", "recall", "latency", "midair_stops"):
                out[k][i] = getattr(st, k)[0]
    return out


@dataclass(frozen=True)
class Row:
    """One line of the results: a terrain, a speed, a controller and its intervals."""

    terrain: str
    speed: float
    controller: str
    values: dict[str, metrics.Interval]


def summarize(
    terrain: str, controller: str, trace: Trace, warmup: int
) -> tuple[list[Row], dict[str, np.ndarray]]:
    """Rows per commanded speed of one run, and the per-episode metrics they came from."""
    per = episode_metrics(trace, warmup)
    rows = []
    for v in np.unique(trace.speeds):
        sel = trace.speeds == v
        rows.append(
            Row(terrain, float(v), controller, {k: metrics.summarize(per[k][sel]) for k in per})
        )
    return rows, per


# --------------------------------------------------------------------------------------------
# Reports
# --------------------------------------------------------------------------------------------


def _cell(iv: metrics.Interval, scale: float) -> str:
    if not math.isfinite(iv.mean):
        return "n/a"
    if not math.isfinite(iv.low):
        return f"{iv.mean * scale:.3g}"
    return f"{iv.mean * scale:.3g} [{iv.low * scale:.3g}, {iv.high * scale:.3g}]"


def markdown(
    rows: Sequence[Row],
    args: argparse.Namespace,
    not_run: dict[tuple[str, float], str] | None = None,
) -> str:
    """The report: one table per terrain, then what was not run and why.

    The thesis's numbers and the definitions follow.
    """
    out = io.StringIO()
    out.write("# Learned vs fixed-threshold tripod gaits (simulation)\n\n")
    out.write(
        f"{args.seeds} seeds (randomised robots) per cell, {args.seconds:g} s per episode, "
        f"metrics after {args.warmup:g} s and until the first fall; mean [95% interval].\n"
        f"Command: `{args.command_line}`\n\n"
    )
    header = ["speed cmd [m/s]", "controller"] + [title for _, title, _ in METRICS]
    for terrain in dict.fromkeys(r.terrain for r in rows):
        out.write(f"## {terrain}\n\n")
        body = [
            [f"{r.speed:g}", r.controller] + [_cell(r.values[k], s) for k, _, s in METRICS]
            for r in rows
            if r.terrain == terrain
        ]
        out.write(_report.markdown_table(header, body) + "\n\n")
    if not_run:
        out.write("## Not run\n\n")
        for (name, v), why in not_run.items():
            out.write(f"- `{name}` at {v:g} m/s (every terrain): {why}\n")
        out.write("\n")
    mean, ci = spec.THESIS_MAX_SPEED
    out.write(
        "## The thesis's numbers\n\n"
        f"- Maximum speed of the fixed tripod gait on the robot: {mean} +- {ci} m/s.\n"
        "- Adaptive (strike-detecting) walking about halved the torso height variance of "
        "non-adaptive walking in the thesis's example (Fig. 16).\n\n"
        "Definitions: see `hantr_rl/metrics.py`. The height std and the body lifts are taken on "
        "the torso's height above the plane of its feet in contact (`support_height`), so up the "
        "slope and the steps they measure steadiness, not the climb. Strike metrics exist only "
        "for controllers with a strike detector (n/a otherwise). `torque_sq` is the mean over "
        "time of the summed squared joint torques.\n"
    )
    return out.getvalue()


def write_csv(rows: Sequence[Row], path: Path) -> Path:
    """Long-format CSV: one line per terrain, speed, controller and metric."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["terrain", "speed_cmd", "controller", "metric", "mean", "low", "high", "n"])
    for r in rows:
        for k, _, _ in METRICS:
            iv = r.values[k]
            w.writerow([r.terrain, r.speed, r.controller, k, iv.mean, iv.low, iv.high, iv.n])
    return _report.atomic_write_text(path, buf.getvalue())


def plot_heights(traces: dict[tuple[str, str], Trace], speed: float, path: Path) -> Path:
    """Fig. 16 style: seed 0's torso height above its feet at ``speed``, per terrain and controller.

    The height is :func:`hantr_rl.metrics.support_height`, which the height std is taken on.
    """
    terrains = list(dict.fromkeys(t for t, _ in traces))
    fig, axes = _report.new_figure(len(terrains), 1, figsize=(8, 2.2 * len(terrains)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, terrain in zip(axes, terrains, strict=True):
        for (t, name), tr in traces.items():
            if t != terrain or not np.any(tr.speeds == speed):
                continue
            i = int(np.flatnonzero(tr.speeds == speed)[0])
            support = _support(tr, slice(None), slice(i, i + 1))
            time = np.arange(support.shape[0]) * tr.dt
            ax.plot(time, 1e3 * support[:, 0], label=name, lw=1)
        ax.set_title(f"{terrain}, {speed:g} m/s", fontsize=9)
        ax.set_ylabel("height above the feet [mm]")
        ax.legend(fontsize=7, loc="lower right")
    axes[-1].set_xlabel("time [s]")
    return _report.save_figure(fig, path)


def plot_comparison(rows: Sequence[Row], key: str, title: str, scale: float, path: Path) -> Path:
    """Bars of one metric per terrain and controller (all speeds side by side), 95% intervals."""
    terrains = list(dict.fromkeys(r.terrain for r in rows))
    names = list(dict.fromkeys(r.controller for r in rows))
    speeds = sorted({r.speed for r in rows})
    fig, axes = _report.new_figure(1, len(terrains), figsize=(3.2 * len(terrains), 3), sharey=True)
    axes = np.atleast_1d(axes)
    width = 0.8 / max(1, len(names))
    for ax, terrain in zip(axes, terrains, strict=True):
        for j, name in enumerate(names):
            vals = {
                r.speed: r.values[key]
                for r in rows
                if r.terrain == terrain and r.controller == name
            }
            x = np.arange(len(speeds)) + j * width
            m = np.array([vals[s].mean * scale if s in vals else np.nan for s in speeds])
            lo = np.array([vals[s].low * scale if s in vals else np.nan for s in speeds])
            hi = np.array([vals[s].high * scale if s in vals else np.nan for s in speeds])
            err = np.nan_to_num(np.stack([m - lo, hi - m]), nan=0.0)
            ax.bar(x, m, width, yerr=err, label=name, capsize=2)
        ax.set_xticks(np.arange(len(speeds)) + 0.4 - width / 2, [f"{s:g}" for s in speeds])
        ax.set_title(terrain, fontsize=9)
        ax.set_xlabel("commanded speed [m/s]")
    axes[0].set_ylabel(title)
    axes[0].legend(fontsize=7)
    return _report.save_figure(fig, path)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def _floats(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None
    if not values or any(not v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive speeds [m/s], got {text!r}")
    return values


def _terrains(text: str) -> list[str]:
    names = [x.strip() for x in text.split(",") if x.strip()]
    bad = [n for n in names if n not in TERRAINS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown terrain(s) {bad}; choose from {list(TERRAINS)}")
    return names


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line."""
    ap = argparse.ArgumentParser(
        prog="python -m experiments.compare", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--bundle", help="exported policy bundle (omit to compare the gaits only)")
    ap.add_argument(
        "--thresholds",
        help="learned strike thresholds (threshold_model.npz of experiments.thresholds): adds "
        "the tripod gait with them as 'tripod_learned_thr'",
    )
    ap.add_argument(
        "--detector",
        help="a learned strike detector (strike_detector.npz of train.py or "
        "experiments.detectors): adds the tripod gait with it as 'tripod_learned_det'",
    )
    ap.add_argument("--seeds", type=int, default=32, help="randomised robots per cell")
    ap.add_argument("--seconds", type=float, default=20.0, help="episode length [s]")
    ap.add_argument("--warmup", type=float, default=1.0, help="ignored start of an episode [s]")
    ap.add_argument("--speeds", type=_floats, default=[0.1, 0.2, 0.3], help="forward [m/s]")
    ap.add_argument("--terrains", type=_terrains, default=list(TERRAINS))
    ap.add_argument("--seed", type=int, default=0, help="seed of the robots' randomisation")
    ap.add_argument("--nthread", type=int, default=0, help="mujoco.batch threads (0: all)")
    ap.add_argument(
        "--servo-params",
        help="randomise the robots about this servo calibration (python -m training.sysid's"
        " servo.json) instead of the datasheet's servo",
    )
    ap.add_argument(
        "--only",
        type=lambda text: text.split(","),
        help="comma-separated controllers to run (default: all; the same seeds give every"
        " controller the same robots, so rows of separate runs compare)",
    )
    ap.add_argument("--out", help="output folder (default out/experiments/compare)")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = ap.parse_args(argv)
    if args.seeds < 2:
        ap.error("--seeds must be >= 2 for a confidence interval")
    if not args.seconds > args.warmup >= 0:
        ap.error("need --seconds > --warmup >= 0")
    if args.servo_params is not None:
        try:
            LocomotionConfig(servo_params=args.servo_params)  # reads and checks the file
        except ValueError as exc:
            ap.error(f"--servo-params: {exc}")
    args.command_line = "python -m experiments.compare " + " ".join(argv)
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and write its report; returns the exit status."""
    from tqdm import tqdm

    args = parse_args(argv)
    out = _report.out_dir("compare", args.out)
    controllers: list[Controller] = [
        GaitController("tripod"),
        GaitController("tripod_thesis"),
        GaitController("non_adaptive"),
    ]
    if args.thresholds:
        from hantr_rl.thresholds import ThresholdModel

        model = ThresholdModel.load(args.thresholds)
        controllers.insert(1, GaitController("tripod_learned_thr", model))
    if args.detector:
        from hantr_rl.strike_detector import StrikeDetector

        det = StrikeDetector.load(args.detector)
        controllers.insert(1, GaitController("tripod_learned_det", detector=det))
    if args.bundle:
        learned = LearnedController(args.bundle)
        controllers.insert(0, learned)
        if learned.contract.action_mode == "residual":
            controllers.insert(1, ZeroResidualController(args.bundle))
    if args.only:
        names = [c.name for c in controllers]
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            print(
                f"--only {','.join(unknown)}: not a controller of this run; it has"
                f" {', '.join(names)} (learned and learned_gait need --bundle, tripod_learned_det"
                " --detector, tripod_learned_thr --thresholds)",
                file=sys.stderr,
            )
            return 2
        controllers = [c for c in controllers if c.name in args.only]
    rows: list[Row] = []
    traces: dict[tuple[str, str], Trace] = {}
    plan = []
    not_run: dict[tuple[str, float], str] = {}  # (controller, speed) -> why
    for terrain in args.terrains:
        base = LocomotionConfig(
            init_yaw=0.0,
            command=CommandConfig(resample_time=1e4),
            servo_params=args.servo_params,
            **TERRAINS[terrain],
        )
        for ctrl in controllers:
            walkable = []
            for v in args.speeds:
                why = ctrl.cannot_walk(base, v)
                if why is None:
                    walkable.append(v)
                else:
                    not_run[(ctrl.name, v)] = why
            if not walkable:
                continue
            steps = int(round(args.seconds / ctrl.config(base).ctrl_dt))
            speeds = np.repeat(np.asarray(walkable), args.seeds)
            base_t = dataclasses.replace(base, episode_length=steps + 1)
            plan.append((terrain, ctrl, base_t, speeds, steps))
    with tqdm(total=sum(p[-1] for p in plan), unit="step", dynamic_ncols=True) as bar:
        for terrain, ctrl, base, speeds, steps in plan:
            bar.set_description(f"{terrain}/{ctrl.name}")
            trace = run_batch(ctrl, base, speeds, steps, args.seed, args.nthread, bar.update)
            new, _ = summarize(terrain, ctrl.name, trace, int(round(args.warmup / trace.dt)))
            rows.extend(new)
            traces[(terrain, ctrl.name)] = trace
            bar.set_postfix_str(
                ", ".join(f"{r.speed:g}: {r.values['speed'].mean:.3f} m/s" for r in new)
            )
    _report.atomic_write_text(out / "results.md", markdown(rows, args, not_run))
    write_csv(rows, out / "results.csv")
    plot_heights(traces, args.speeds[len(args.speeds) // 2], out / "torso_height.png")
    for key, title, scale in METRICS:
        if key in ("speed", "height_std", "falls", "tracking_error", "midair_stops", "latency"):
            plot_comparison(rows, key, title, scale, out / f"compare_{key}.png")
    print((out / "results.md").read_text())
    print(f"wrote {out}/results.md, results.csv and plots")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
