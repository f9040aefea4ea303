"""The runtime's own compute per control cycle on this CPU, bus excluded.

    python benchmarks/bench_runtime.py [--cycles 2000] [--hidden 256,128,128] [--bundle DIR]
        [--repeats 5] [--pace 0.02]

What one cycle costs between reading the servos and writing the goals:

* ``policy (joint)``: observation from a reading, the numpy MLP (default 256-128-128, ELU, the
  size rsl_rl trains), action to joint goals, safety filter, goal ticks, safety monitor;
* ``policy (foottip)``: the same with the foottip action mode (adds the numpy IKT of six legs);
* ``policy (residual)``: the same over the tripod gait (:mod:`hantr_rl.gait_np`): the gait's
  period, its foot targets in the observation, the residual through the IKT;
* ``bundle``: with ``--bundle``, an exported policy bundle as ``hantr-deploy`` loads it
  (onnxruntime when installed), on the numpy MLP and, where the bundle has one, onnxruntime;
* ``tripod gait``: the thesis's gait (:mod:`hantr_rl.gait_np`, its IKT included), filter,
  ticks, monitor;
* ``safety only``: filter, goal ticks and monitor.

Each case runs ``--repeats`` blocks of ``--cycles`` cycles, the cases interleaved block by block
so that all see the same load. Prints, per cycle, the median of the blocks' medians of the CPU
time of the thread (what the load of other processes changes least) and of the wall time, and
the wall time's 99th percentile, in microseconds; the target is <= 1 ms. The networks are
random, written to a temporary directory with numpy.

By default the cycles run back to back, with every cache warm for the next. The control loop
runs one every 20 ms and sleeps (or reads the bus) in between, which evicts them: ``--pace
0.02`` starts one cycle every 0.02 s instead, and measures what the loop pays (on this machine
about twice the back-to-back figure, the CPU time too, so not the other processes'; a busy wait
instead of the sleep did not bring it back, docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from deploy.bundle import BundleError, load_bundle
from deploy.controllers import ControlInput, PolicyController, TripodGaitController
from deploy.feedback import Reading
from deploy.safety import SafetyFilter, SafetyMonitor
from hantr_rl import contract as sim2real
from hantr_rl import gait_np, spec

TARGET_S = 1e-3
N = spec.NUM_JOINTS


def make_bundle(root: Path, mode: str, hidden: tuple[int, ...]) -> Path:
    """A bundle with a random MLP and the environment's observation without the IMU.

    A ``residual`` bundle walks over the default tripod gait at the 20 ms period.
    """
    contract = sim2real.Contract(
        control_period=0.02,
        default_pose=np.zeros(N),
        joint_lower=np.tile(spec.JOINT_LOWER_CABLE_SAFE, spec.NUM_LEGS),
        joint_upper=np.tile(spec.JOINT_UPPER_CABLE_SAFE, spec.NUM_LEGS),
        segments=sim2real.observation_layout(mode, use_imu=False),
        action_mode=mode,
        action_scale=0.05,
        max_speed=0.35,
        max_yaw_rate=0.5,
        gait_frequency=1.5,
        gait=gait_np.GaitParams(control_period=0.02) if mode == "residual" else None,
        policy_files={"onnx": "policy.onnx", "numpy": "policy.npz"},
    )
    rng = np.random.default_rng(0)
    sizes = (contract.observation_size, *hidden, contract.action_size)
    arrays = {
        "obs_mean": np.zeros(sizes[0]),
        "obs_std": np.ones(sizes[0]),
        "activation": np.array("elu"),
    }
    for k in range(len(sizes) - 1):
        arrays[f"W{k}"] = rng.normal(0, 0.3 / math.sqrt(sizes[k]), (sizes[k], sizes[k + 1]))
        arrays[f"b{k}"] = np.zeros(sizes[k + 1])
    d = root / mode
    d.mkdir()
    np.savez(d / "policy.npz", **arrays)
    (d / sim2real.CONTRACT_FILE).write_text(json.dumps(contract.to_json()))
    return d


def _reading(rng: np.random.Generator) -> Reading:
    return Reading(
        t=time.monotonic(),
        present_ticks=rng.integers(480, 544, N),
        velocity=np.zeros(N),
        load=np.zeros(N),
        temperature=np.full(N, 40.0),
        voltage=np.full(N, 11.8),
        fresh=np.ones(N, bool),
        age=np.zeros(N),
        allowance=np.zeros(N),
    )


def time_cycles(
    controller: Callable[[ControlInput], np.ndarray] | None, cycles: int, pace: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Per-cycle seconds of controller + safety filter + ticks + monitor: (wall, thread CPU).

    ``pace`` > 0 starts a cycle every ``pace`` seconds, sleeping in between, as the loop does.
    """
    rng = np.random.default_rng(1)
    filt = SafetyFilter(period=0.02)
    filt.reset(np.zeros(N))
    monitor = SafetyMonitor()
    readings = [_reading(rng) for _ in range(64)]
    wall, cpu = np.empty(cycles), np.empty(cycles)
    deadline = time.perf_counter()
    for k in range(cycles):
        r = readings[k % len(readings)]
        c0, t0 = time.thread_time(), time.perf_counter()
        inp = ControlInput(r.t, 0.02, r, filt.goal_ticks(), np.array([0.2, 0.0, 0.0]))
        verdict = monitor.assess(r.staleness, r.temperature, r.voltage)
        goal = controller(inp) if controller is not None else filt.last
        filt.filter(goal)
        filt.goal_ticks()
        wall[k], cpu[k] = time.perf_counter() - t0, time.thread_time() - c0
        del verdict
        if pace > 0:
            deadline += pace
            time.sleep(max(0.0, deadline - time.perf_counter()))
    return wall, cpu


def main() -> None:
    """Print the per-cycle figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=2000, help="cycles per block")
    ap.add_argument("--repeats", type=int, default=5, help="blocks per case, interleaved")
    ap.add_argument("--hidden", default="256,128,128", help="hidden layer sizes")
    ap.add_argument("--bundle", help="also time this exported bundle")
    ap.add_argument(
        "--pace",
        type=float,
        default=0.0,
        help="start a cycle every PACE s, as the loop (0: back to back)",
    )
    args = ap.parse_args()
    if args.pace < 0:
        ap.error(f"--pace must be >= 0 s, got {args.pace}")
    hidden = tuple(int(h) for h in args.hidden.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        cases: dict[str, Callable[[ControlInput], np.ndarray] | None] = {}
        for mode in ("joint", "foottip", "residual"):
            ctrl = PolicyController(
                load_bundle(make_bundle(Path(tmp), mode, hidden), backend="numpy")
            )
            ctrl.reset(np.zeros(N))
            cases[f"policy ({mode}, numpy {args.hidden})"] = ctrl.act
        if args.bundle:
            for backend in ("numpy", "onnx"):
                try:
                    bundle = load_bundle(args.bundle, backend=backend)
                except BundleError as exc:  # no ONNX file, or no onnxruntime
                    print(f"  bundle on {backend}: {exc}")
                    continue
                ctrl = PolicyController(bundle, _StillImu() if bundle.contract.needs_imu else None)
                ctrl.reset(np.zeros(N))
                name = f"bundle ({bundle.contract.action_mode}, {bundle.policy.backend})"
                cases[name] = ctrl.act
        gait = TripodGaitController()
        gait.reset(np.zeros(N))
        cases["tripod gait (gait_np)"] = gait.act
        cases["safety only"] = None
        print(
            f"runtime compute per cycle, {args.repeats} x {args.cycles} cycles a case,"
            f" target <= {TARGET_S * 1e6:.0f} us"
            + (f", one cycle every {args.pace:g} s" if args.pace else ", back to back")
        )
        for ctrl in cases.values():
            time_cycles(ctrl, min(200, args.cycles))  # warm up
        medians = {name: [] for name in cases}
        for _ in range(args.repeats):
            for name, ctrl in cases.items():
                wall, cpu = time_cycles(ctrl, args.cycles, args.pace)
                medians[name].append((np.median(cpu), np.median(wall), np.percentile(wall, 99)))
        for name, m in medians.items():
            cpu, wall, p99 = (float(np.median(col)) * 1e6 for col in zip(*m, strict=True))
            flag = "ok" if cpu <= TARGET_S * 1e6 else "OVER"
            print(
                f"  {name:40s} CPU median {cpu:7.1f} us   wall median {wall:7.1f} us"
                f"   p99 {p99:7.1f} us   {flag}"
            )


class _StillImu:
    """A level, still torso, for a bundle that observes the IMU."""

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero rate of turn (3,) [rad/s] and gravity straight down (3,)."""
        return np.zeros(3), np.array([0.0, 0.0, -1.0])


if __name__ == "__main__":
    main()
