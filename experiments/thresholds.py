"""Learned adaptive foot-strike thresholds against Table 6, across foottip speeds and terrains.

    python -m experiments.thresholds [--speeds 0.1,0.3,0.5] [--terrains flat,rough]
        [--directions 8] [--seconds 6] [--w-false 10] [--out out/experiments/thresholds]

The thesis's open problem (4.2): a threshold that adapts to the leg's motion instead of Table 6's
fixed values. For each terrain it runs the tripod gait on the CPU batch with detection switched
off and segment C reaching deep below the support plane, the simulator's true contact ending each
descent a few periods after touchdown (:func:`envs.gait_policy.rollout`'s contact oracle), so
every descent's regulating errors are recorded in the air and in contact. The
:class:`hantr_rl.thresholds.ThresholdModel` is fitted with optax on half of the directions of
travel and both it and Table 6 are scored on the other half, per terrain and foottip speed, as a
latched detector would fire (:func:`hantr_rl.thresholds.score`): precision, recall, delay and
midair stops against the true contacts. It writes ``report.md``, ``results.csv``, a plot and the
fitted model as ``threshold_model.npz`` (numpy only; :meth:`ThresholdModel.load`).
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from collections.abc import Sequence

import numpy as np

from envs.locomotion import LocomotionConfig
from experiments import _report
from hantr_rl import thresholds as th
from hantr_rl.gait import GaitParams
from training import strikes

ORACLE_DELAY = 3
"""Control periods of true contact before the oracle ends a descent (60 ms at 50 Hz)."""
DESCENT_DEPTH = 0.035
"""Segment C's depth below the support plane for the data [m]: deep enough to reach the ground."""
BODY_HEIGHT = 0.175
"""Torso height of the data runs [m], below the home pose's: the deep descent stays reachable."""
TERRAIN_OPTIONS = {"flat": {}, "rough": {"terrain": "rough", "rough_amplitude": 0.02}}
"""Terrains of the comparison: keyword overrides of :class:`envs.locomotion.LocomotionConfig`."""
STAT_KEYS = strikes.STAT_KEYS


def collect(
    terrain: str, speeds: Sequence[float], directions: int, steps: int, seed: int
) -> tuple[th.StrikeDataset, np.ndarray, np.ndarray]:
    """Rollouts with detection off on ``terrain``: the dataset, each env's speed and direction."""
    gait = GaitParams(descent_depth=DESCENT_DEPTH, body_height=BODY_HEIGHT)
    return strikes.collect(
        TERRAIN_OPTIONS[terrain], speeds, directions, steps, seed, gait, ORACLE_DELAY
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Collect, fit, compare and write the report; returns the exit status."""
    ap = argparse.ArgumentParser(
        prog="python -m experiments.thresholds", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--speeds", default="0.1,0.3,0.5", help="foottip speeds [m/s]")
    ap.add_argument("--terrains", default="flat,rough", help=f"of {list(TERRAIN_OPTIONS)}")
    ap.add_argument("--directions", type=int, default=8, help="per speed; half train, half test")
    ap.add_argument("--seconds", type=float, default=6.0, help="rollout length [s]")
    ap.add_argument("--w-false", type=float, default=10.0, help="cost of a midair stop [periods]")
    ap.add_argument("--fit-steps", type=int, default=500, help="optax Adam steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="output folder (default out/experiments/thresholds)")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = ap.parse_args(argv)
    try:
        speeds = [float(v) for v in args.speeds.split(",")]
    except ValueError:
        ap.error(f"--speeds must be comma-separated numbers, got {args.speeds!r}")
    terrains = [t.strip() for t in args.terrains.split(",") if t.strip()]
    bad = [t for t in terrains if t not in TERRAIN_OPTIONS]
    if bad or not terrains:
        ap.error(f"unknown terrain(s) {bad}; choose from {list(TERRAIN_OPTIONS)}")
    if args.directions < 2 or args.directions % 2:
        ap.error("--directions must be an even number >= 2 (half train, half test)")
    out = _report.out_dir("thresholds", args.out)
    steps = int(round(args.seconds / LocomotionConfig().ctrl_dt))

    sets = {t: collect(t, speeds, args.directions, steps, args.seed) for t in terrains}
    model, results = strikes.fit_and_score(sets, speeds, args.w_false, args.fit_steps)
    model.save(out / "threshold_model.npz")
    names = {"table6": "Table 6", "learned": "learned"}
    rows, csv_rows = [], []
    for r in results:
        rows.append(
            [r["terrain"], f"{r['foottip_speed']:g}", names[r["threshold"]]]
            + [_report.fmt(r["precision"]), _report.fmt(r["recall"])]
            + [_report.fmt(1e3 * r["latency"]), _report.fmt(r["midair_stops"])]
            + [f"{r['detections']:.0f} / {r['touchdowns']:.0f}"]
        )
        csv_rows.append(
            [r["terrain"], r["foottip_speed"], names[r["threshold"]]]
            + [r[k] for k in (*STAT_KEYS, "detections")]
        )
    header = [
        "terrain",
        "foottip speed [m/s]",
        "threshold",
        "precision",
        "recall",
        "delay [ms]",
        "midair stops [1/s]",
        "detections / touchdowns",
    ]
    weights = ", ".join(
        f"{n} {w:+.3f}" for n, w in zip(th.FEATURE_NAMES, model.weights, strict=True)
    )
    md = (
        "# Learned strike thresholds vs Table 6\n\n"
        f"`python -m experiments.thresholds {' '.join(argv)}`\n\n"
        f"Tripod gait with detection off, segment C to {DESCENT_DEPTH * 1e3:g} mm below the "
        f"support plane, torso at {BODY_HEIGHT * 1e3:g} mm, the true contact ending each descent "
        f"after {ORACLE_DELAY} periods; {args.directions // 2} directions per speed to fit, "
        f"{args.directions // 2} others to score, {args.seconds:g} s each. Scores are those of "
        "a latched detector's first crossing in each descent (mean over test episodes).\n\n"
        + _report.markdown_table(header, rows)
        + f"\n\nFitted weights (scaled features): {weights}; floor {model.min_ticks:g} ticks; "
        f"midair stop weight {args.w_false:g} periods of delay.\n"
    )
    _report.atomic_write_text(out / "report.md", md)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["terrain", "foottip_speed", "threshold", *STAT_KEYS, "detections"])
    w.writerows(csv_rows)
    _report.atomic_write_text(out / "results.csv", buf.getvalue())
    _plot(csv_rows, terrains, speeds, out / "thresholds.png")
    print(md)
    return 0


def _plot(rows: list[list], terrains: list[str], speeds: list[float], path) -> None:
    fig, axes = _report.new_figure(1, 3, figsize=(11, 3))
    for ax, (col, title, scale) in zip(
        axes, ((3, "precision", 1), (4, "recall", 1), (5, "delay [ms]", 1e3)), strict=True
    ):
        for t in terrains:
            for name, style in (("Table 6", "--"), ("learned", "-")):
                ys = [r[col] * scale for r in rows if r[0] == t and r[2] == name]
                ax.plot(speeds, ys, style, marker="o", label=f"{t}, {name}")
        ax.set_xlabel("foottip speed [m/s]")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7)
    _report.save_figure(fig, path)


if __name__ == "__main__":
    raise SystemExit(main())
