"""Learned foot-strike detectors against Table 6, on held-out robots, terrains and servos.

    python -m experiments.detectors [--out detectors.json] [--detector-out strike_detector.npz]
        [--servo-params servo.json]

Fits the detectors of :mod:`training.detectors` on tripod-gait rollouts with
detection off (:func:`training.strikes.rollouts`, randomised robots of seed 0, flat
and 2 and 4 cm rough ground, foottip speeds 0.1 to 0.8 m/s, see :data:`SPEEDS`) and scores them,
with the fixed tables and the Jacobian-scaled threshold (:mod:`hantr_rl.thresholds`), on:

- held-out draws (seed 1) of the same terrains;
- a terrain not trained on: the steps, walked up (``init_yaw = 0``, directions within 30 deg
  of +x, the first step 15 cm ahead);
- shifted servos on flat ground: compliance slope 16 and 64, 10 V and 12.6 V supplies, 5 ms
  more read latency.

With ``--servo-params``, every robot is randomised about a fitted servo (issue 16's loop)
instead of the datasheet's. The compliance shifts then scale the fitted slope; the supply and
latency shifts are left out, as a calibration centres those ranges on its own fit
(:attr:`envs.locomotion.LocomotionConfig.servo_params`), which an absolute shift cannot override.

Events follow :func:`hantr_rl.metrics.strike_events` (touchdown, detection delay, false strike
per descent). Prints one table per cell and writes the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from hantr_rl import thresholds as th
from hantr_rl.atomic import write_text_atomic
from training import detectors, strikes

SPEEDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
"""Foottip speeds of every cell [m/s]: Table 6's span. From 0.7 m/s on the servos lag so far
behind the default gait's targets that no foot touches down inside segment C (measured: 0 of
672 periods of C in contact at 0.7 m/s, flat ground, 4 robots): there is nothing to detect in
C, and a detector must learn to hold off there. The benchmark's gait at 0.3 m/s body speed
swings its feet at 0.75 m/s; fitted only on 0.1 to 0.5 m/s, the classifier stopped legs in
mid-air 7 to 8.5 times a second there (docs/strike_detection.md). The price, measured: at 0.1
to 0.5 m/s, mid-air stops <= 0.05/s in 4 instead of 8 of 20 cells."""
TRAIN_TERRAINS = ("flat", "rough_low", "rough_high")
SHIFTS: dict[str, dict[str, Any]] = {
    "slope_16": {"servo_gain_scale": (2.0, 2.0)},
    "slope_64": {"servo_gain_scale": (0.5, 0.5)},
    "supply_10V": {"supply_voltage": (10.0, 10.0)},
    "supply_12.6V": {"supply_voltage": (12.6, 12.6)},
    "latency_+5ms": {"read_delay": (0.005, 0.007)},
}
"""Shifted servos (overrides of :class:`envs.locomotion.RandomizationConfig`), on flat ground:
compliance slope 32 / gain; the default read delay is 0 to 2 ms."""
STEPS_CELL = {
    "terrain_options": {"terrain": "steps", "init_yaw": 0.0},
    "model_options": {"steps_start": 0.15},
    "direction_span": math.radians(60.0),
}


def main(argv: list[str] | None = None) -> int:
    """Fit, score, print and write the comparison."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("detectors.json"), help="rows as JSON")
    ap.add_argument("--detector-out", type=Path, help="also save the chosen detector here")
    ap.add_argument("--directions", type=int, default=4, help="directions per speed and cell")
    ap.add_argument("--seconds", type=float, default=4.0, help="length of each rollout [s]")
    ap.add_argument(
        "--servo-params",
        help="a servo calibration (python -m training.sysid's JSON): every robot, trained on and"
        " held out, is randomised about it instead of the datasheet's servo",
    )
    args = ap.parse_args(argv)
    steps = int(round(args.seconds / 0.02))
    t0 = time.monotonic()

    sets: dict[str, Any] = {}  # the Jacobian-scaled threshold's dataset of the training runs

    def run(seed: int, **kw: Any) -> detectors.DetectorData:
        opts = kw.pop("terrain_options")
        r, v, d = strikes.rollouts(
            opts, SPEEDS, args.directions, steps, seed, servo_params=args.servo_params, **kw
        )
        print(f"  rollouts done at {time.monotonic() - t0:.0f} s", flush=True)
        if seed == 0:
            sets[f"train{len(sets)}"] = (strikes.dataset_of(r, v), v, d)
        return detectors.from_rollout(r, v)

    print("training data (seed 0)")
    train = {t: run(0, terrain_options=strikes.TERRAIN_OPTIONS[t]) for t in TRAIN_TERRAINS}
    # The Jacobian-scaled threshold on all of the same training data (as fit_and_score fits it).
    data_th = strikes.concat([d for d, _, _ in sets.values()])
    m = data_th.in_descent
    init = th.ThresholdModel.imitate(data_th.features[m], th.table6_thresholds(data_th)[m])
    model = th.fit(data_th, init, w_false=strikes.StrikeFitConfig.w_false)
    both = detectors.concat(list(train.values()))
    learned = {"dynamic": detectors.fit_dynamic(both), "classifier": detectors.fit_classifier(both)}
    print(f"fitted at {time.monotonic() - t0:.0f} s")
    print("held-out data (seed 1)")
    cells = {t: run(1, terrain_options=strikes.TERRAIN_OPTIONS[t]) for t in TRAIN_TERRAINS}
    cells["steps"] = run(1, **dict(STEPS_CELL))
    for name, rnd in SHIFTS.items():
        if args.servo_params is not None and "servo_gain_scale" not in rnd:
            print(f"  {name}: left out (the calibration centres this range on its fit)")
            continue
        cells[name] = run(1, terrain_options={}, randomization=rnd)
    candidates: dict[str, Any] = {
        "table6": "thesis",
        "runtime_table": "runtime",
        "jacobian": model,
        **learned,
    }
    rows = detectors.score_rows(candidates, cells)
    for cell in cells:
        print(f"\n{cell}: F1 (worst leg) / median delay [ms] / mid-air stops per s")
        print("| detector | " + " | ".join(f"{v:.1f} m/s" for v in SPEEDS) + " |")
        print("|---" * (len(SPEEDS) + 1) + "|")
        for name in candidates:
            mine = {
                r["foottip_speed"]: r for r in rows if r["cell"] == cell and r["detector"] == name
            }

            def fmt(r: dict[str, Any]) -> str:
                d = "-" if not np.isfinite(r["delay_median"]) else f"{1e3 * r['delay_median']:.0f}"
                return f"{r['f1']:.2f} ({r['f1_worst_leg']:.2f}) / {d} / {r['midair_per_s']:.2f}"

            print(f"| {name} | " + " | ".join(fmt(mine[v]) for v in SPEEDS) + " |")
    write_text_atomic(args.out, json.dumps(rows, indent=1) + "\n")
    if args.detector_out is not None:
        best = max(
            learned,
            key=lambda n: np.nanmean([r["f1"] for r in rows if r["detector"] == n]),
        )
        learned[best].save(args.detector_out)
        print(f"saved the {best} detector to {args.detector_out}")
    print(f"done in {time.monotonic() - t0:.0f} s; rows in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
