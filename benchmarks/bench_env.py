"""Throughput of the two physics backends against the raw physics of the same model.

For N environments (default 1024) it prints, in one run:

- the CPU backend (:class:`envs.batch_env.BatchLocomotion`, ``mujoco.batch``) in env steps/s,
  and the raw ``mujoco.batch`` physics rate of the same batch from the same states, divided by
  the substeps per control step (what the backend would reach with zero task overhead);
- the MJX backend (``jit(vmap(MjxLocomotion.step))``) in env steps/s, and the raw rate of
  ``jit(vmap(mjx.step))`` on the same batched data, divided by the substeps; and the jit compile
  times of both.

Ratios are printed against the targets of the environment issue: CPU backend >= 75 % of raw,
MJX backend >= 90 % of raw, MJX env step compile <= 60 s. Every rate is the median of
``--repeats`` timed runs after a warm-up that also excludes compilation; backend and raw runs
alternate, and the ratio is the median of the per-pair ratios.

    python benchmarks/bench_env.py [--n 1024] [--cpu-steps 25] [--mjx-steps 2] [--repeats 3]
        [--nthread 0] [--skip-mjx]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable

import numpy as np

CPU_TARGET = 0.75
MJX_TARGET = 0.90
COMPILE_TARGET_S = 60.0


def _rate(fn: Callable[[], None], work: float) -> float:
    """``work / seconds`` of one call of ``fn``."""
    t0 = time.perf_counter()
    fn()
    return work / (time.perf_counter() - t0)


def _interleaved(
    run_env: Callable[[], None],
    env_work: float,
    run_raw: Callable[[], None],
    raw_work: float,
    repeats: int,
) -> tuple[float, float, float]:
    """Median env rate, raw rate and env/raw ratio, the two timed alternately.

    Alternating makes both see the same load when the machine is shared, so the ratio (what the
    targets judge) stays meaningful even when the absolute rates drift.
    """
    env, raw, ratio = [], [], []
    for _ in range(repeats):
        env.append(_rate(run_env, env_work))
        raw.append(_rate(run_raw, raw_work))
        ratio.append(env[-1] / raw[-1])
    return float(np.median(env)), float(np.median(raw)), float(np.median(ratio))


def bench_cpu(n: int, steps: int, repeats: int, nthread: int) -> dict[str, float]:
    """Env steps/s of the CPU backend and raw ``mujoco.batch`` physics steps/s, same states."""
    from envs.batch_env import BatchLocomotion

    env = BatchLocomotion(n, nthread=nthread, seed=0)
    env.reset()
    zero = np.zeros((n, env.task.action_size), np.float32)
    for _ in range(3):  # compile the jitted task functions, settle the robots on their feet
        env.step(zero)

    def run_env() -> None:
        for _ in range(steps):
            env.step(zero)

    substeps = env.task.n_substeps

    def run_raw() -> None:
        # The same batch from the states the env left, with its last servo torques held.
        for _ in range(steps * substeps):
            env.batch.step()

    env_rate, raw_rate, ratio = _interleaved(
        run_env, n * steps, run_raw, n * steps * substeps, repeats
    )
    return {
        "env": env_rate,
        "raw_physics": raw_rate,
        "substeps": substeps,
        "ratio": ratio * substeps,
    }


def bench_mjx(n: int, steps: int, repeats: int) -> dict[str, float]:
    """Env steps/s of the MJX backend, raw ``vmap(mjx.step)`` physics steps/s, compile times."""
    import jax
    from mujoco import mjx

    from envs.mjx_env import MjxLocomotion

    env = MjxLocomotion()
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    reset = jax.jit(jax.vmap(env.reset))
    state = jax.block_until_ready(reset(keys))
    action = jax.numpy.zeros((n, env.action_size))

    t0 = time.perf_counter()
    step = jax.jit(jax.vmap(env.step)).lower(state, action).compile()
    compile_env = time.perf_counter() - t0
    state = jax.block_until_ready(step(state, action))

    holder = {"state": state}

    def run_env() -> None:
        s = holder["state"]
        for _ in range(steps):
            s = step(s, action)
        holder["state"] = jax.block_until_ready(s)

    substeps = env.task.n_substeps

    data = holder["state"].pipeline_state
    t0 = time.perf_counter()
    raw = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0))).lower(env.sys, data).compile()
    compile_raw = time.perf_counter() - t0
    data = jax.block_until_ready(raw(env.sys, data))
    dholder = {"data": data}

    def run_raw() -> None:
        d = dholder["data"]
        for _ in range(steps * substeps):
            d = raw(env.sys, d)
        dholder["data"] = jax.block_until_ready(d)

    env_rate, raw_rate, ratio = _interleaved(
        run_env, n * steps, run_raw, n * steps * substeps, repeats
    )
    return {
        "ratio": ratio * substeps,
        "env": env_rate,
        "raw_physics": raw_rate,
        "substeps": substeps,
        "compile_env_s": compile_env,
        "compile_raw_s": compile_raw,
    }


def _report(name: str, r: dict[str, float], target: float) -> None:
    per_env = r["raw_physics"] / r["substeps"]
    ratio = r["ratio"]
    verdict = "meets" if ratio >= target else "MISSES"
    print(f"{name}: {r['env']:,.0f} env steps/s")
    print(
        f"  raw physics {r['raw_physics']:,.0f} steps/s / {r['substeps']:.0f} substeps "
        f"= {per_env:,.0f} env steps/s at zero overhead"
    )
    print(
        f"  backend / raw = {100 * ratio:.1f} % (median over interleaved runs; {verdict} the "
        f"{100 * target:.0f} % target)"
    )


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024, help="environments in the batch")
    ap.add_argument("--cpu-steps", type=int, default=25, help="control steps per CPU timing")
    ap.add_argument("--mjx-steps", type=int, default=2, help="control steps per MJX timing")
    ap.add_argument("--repeats", type=int, default=3, help="timed repetitions (median)")
    ap.add_argument("--nthread", type=int, default=0, help="mujoco.batch threads (0: all)")
    ap.add_argument("--skip-mjx", action="store_true", help="only the CPU backend")
    args = ap.parse_args()
    if args.n < 1 or args.cpu_steps < 1 or args.mjx_steps < 1 or args.repeats < 1:
        ap.error("--n, --cpu-steps, --mjx-steps and --repeats must be >= 1")

    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, N = {args.n}")
    cpu = bench_cpu(args.n, args.cpu_steps, args.repeats, args.nthread)
    _report("CPU backend (mujoco.batch)", cpu, CPU_TARGET)
    if args.skip_mjx:
        return
    mj = bench_mjx(args.n, args.mjx_steps, args.repeats)
    _report("MJX backend (jit(vmap(step)))", mj, MJX_TARGET)
    verdict = "meets" if mj["compile_env_s"] <= COMPILE_TARGET_S else "MISSES"
    print(
        f"  jit compile: env step {mj['compile_env_s']:.1f} s ({verdict} the "
        f"{COMPILE_TARGET_S:.0f} s target), raw mjx.step {mj['compile_raw_s']:.1f} s"
    )


if __name__ == "__main__":
    main()
