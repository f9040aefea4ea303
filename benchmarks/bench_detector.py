"""Cost of strike detection per control cycle on the robot: six legs, numpy, no jax.

Times one cycle of each detector as the runtime evaluates it
(:class:`deploy.controllers.TripodGaitController`): the fixed threshold (the gait's own test,
nothing to add), the learned classifier and the dynamic model through
:class:`hantr_rl.strike_detector.DetectorRunner` (features, history, score), and the
Jacobian-scaled threshold (:func:`hantr_rl.thresholds.leg_features`, whose geometric Jacobian
of six legs dominates). The issue's budget for a learned detector is 0.2 ms a cycle.

Run: ``.venv/bin/python benchmarks/bench_detector.py [--detector strike_detector.npz]``. Prints
the median over repeats of the per-cycle time, and the load average, since timings on a busy
machine are inflated. A script that prints figures, not a test.
"""

from __future__ import annotations

import argparse
import os
import time
import timeit
from pathlib import Path

import numpy as np

from hantr_rl import _strike_core as core
from hantr_rl import spec
from hantr_rl import thresholds as th
from hantr_rl.strike_detector import DetectorRunner, StrikeDetector

BUDGET = 2e-4
"""[s] the learned detector's budget a cycle for six legs (issue 13)."""


def _example_classifier(hidden: int = 8) -> StrikeDetector:
    """A classifier of the fitted shape (its cost does not depend on the weights' values)."""
    rng = np.random.default_rng(0)
    n = core.NUM_SUMMARY
    arrays = {
        "mean": np.zeros(n),
        "std": np.ones(n),
        "w0": rng.normal(size=(n, hidden)),
        "b0": np.zeros(hidden),
        "w1": rng.normal(size=(hidden, 1)),
        "b1": np.zeros(1),
        "offset": np.asarray(0.0),
    }
    return StrikeDetector("classifier", arrays)


def per_cycle(fn, number: int, repeat: int) -> tuple[float, float]:
    """Median over ``repeat`` runs of ``number`` calls, per call: wall and CPU time [s].

    The process's CPU time is the steadier figure on a shared machine: waiting for a core
    does not count in it.
    """
    wall = timeit.repeat(fn, number=number, repeat=repeat)
    cpu = timeit.repeat(fn, number=number, repeat=repeat, timer=time.process_time)
    return float(np.median(wall)) / number, float(np.median(cpu)) / number


def main() -> None:
    """Time each detector and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--detector", type=Path, help="a fitted strike_detector.npz to time too")
    ap.add_argument("--number", type=int, default=500, help="cycles per repeat")
    ap.add_argument("--repeat", type=int, default=7, help="repeats")
    args = ap.parse_args()
    rng = np.random.default_rng(1)
    present = spec.AX12_CENTER_TICK + rng.integers(-100, 100, spec.NUM_JOINTS).astype(float)
    goal = present + rng.integers(-5, 5, spec.NUM_JOINTS)
    heights = rng.uniform(-0.01, 0.03, spec.NUM_LEGS)
    detectors = {
        "classifier (8 hidden)": _example_classifier(),
        "dynamic": StrikeDetector("dynamic", {"coef": np.zeros((4, 3)), "margin": np.zeros(2)}),
    }
    if args.detector is not None:
        detectors[f"fitted {args.detector.name}"] = StrikeDetector.load(args.detector)
    rows = {}
    for name, det in detectors.items():
        runner = DetectorRunner(det)
        runner.step(present, goal, 0.3, heights)  # the history filled
        rows[name] = per_cycle(
            lambda r=runner: r.step(present, goal, 0.3, heights), args.number, args.repeat
        )
    model = th.ThresholdModel.constant(10.0)
    rows["Jacobian-scaled threshold"] = per_cycle(
        lambda: model.threshold(th.leg_features(0.3, present, present, 0.02, heights)),
        max(1, args.number // 10),
        args.repeat,
    )
    load = os.getloadavg()[0]
    print(f"per-cycle cost, six legs, numpy (load average {load:.2f} on {os.cpu_count()} CPUs)")
    for name, (wall, cpu) in rows.items():
        print(
            f"  {name:28s} wall {wall * 1e6:8.1f} us, CPU {cpu * 1e6:8.1f} us"
            f"   (CPU {cpu / BUDGET:5.2f} of the 0.2 ms budget)"
        )


if __name__ == "__main__":
    main()
