"""Throughput of the leg kinematics: JAX (jit + vmap, float32) and the numpy twin (vectorised).

Prints legs per second for DKT and IKT over N legs (default 10^6, all six legs mixed), the median
of several timed repetitions after a warm-up (the JAX compile is excluded and printed apart).

    python benchmarks/bench_kinematics.py [--n 1000000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _inputs(n: int, dtype) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    from hantr_rl import kinematics_np as kn

    rng = np.random.default_rng(0)
    q = rng.uniform([-0.8, -0.8, -0.5, -0.5], [0.8, 0.8, 1.5, 1.0], (n, 4))
    legs = rng.integers(0, 6, n)
    c = kn.leg_dkt(q, legs)
    o = np.broadcast_to(np.array([0.0, 0.0, -1.0]), c.shape)
    return q.astype(dtype), legs.astype(np.int32), c.astype(dtype), np.ascontiguousarray(o, dtype)


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="legs per call")
    ap.add_argument("--repeats", type=int, default=7, help="timed repetitions (median)")
    args = ap.parse_args()
    n = args.n

    import jax
    import jax.numpy as jnp

    from hantr_rl import kinematics as kj
    from hantr_rl import kinematics_np as kn

    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__} "
        f"{jax.devices()[0].platform}, numpy {np.__version__}; N = {n:,} legs"
    )
    q, legs, c, o = _inputs(n, np.float32)
    qj, lj, cj, oj = (jnp.asarray(a) for a in (q, legs, c, o))

    rows = []
    dkt = jax.jit(jax.vmap(kj.leg_dkt))
    ikt = jax.jit(jax.vmap(kj.leg_ikt))
    for name, fn, fargs in (("DKT", dkt, (qj, lj)), ("IKT", ikt, (cj, oj, lj))):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*fargs))
        compile_s = time.perf_counter() - t0
        t = _median_time(lambda fn=fn, fargs=fargs: jax.block_until_ready(fn(*fargs)), args.repeats)
        rows.append((f"JAX jit+vmap float32 {name}", n / t, compile_s))

    q64, legs64, c64, o64 = _inputs(n, np.float64)
    for name, fn, fargs in (
        ("DKT", kn.leg_dkt, (q64, legs64)),
        ("IKT", kn.leg_ikt, (c64, o64, legs64)),
    ):
        t = _median_time(lambda fn=fn, fargs=fargs: fn(*fargs), max(3, args.repeats // 2))
        rows.append((f"numpy float64 {name}", n / t, None))

    print(f"{'implementation':32s} {'M legs/s':>10s} {'compile s':>10s}")
    for name, rate, comp in rows:
        comp_s = f"{comp:10.2f}" if comp is not None else f"{'':>10s}"
        print(f"{name:32s} {rate / 1e6:10.2f} {comp_s}")
    print("targets: JAX DKT >= 20 M/s, JAX IKT >= 10 M/s, numpy IKT >= 1 M/s")


if __name__ == "__main__":
    main()
