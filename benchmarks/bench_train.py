"""Training throughput of rsl_rl PPO on the CPU backend against the raw physics of its batch.

It builds the runner exactly as ``python train.py`` does (:func:`training.config.load_config`,
:func:`training.rsl.make_runner`, torch's thread count) and prints, in one run:

- training env steps/s through ``runner.learn(k)``: rollout, returns and the PPO update, with
  rsl_rl's TensorBoard logging into a temporary directory (nothing is written to the repo);
- the raw ``mujoco.batch`` physics of the same batch (same environments, threads and states),
  stepped as many times as the training iterations step it, divided by the substeps per
  control step: what training would reach with zero task, policy and learning overhead;
- their ratio against the issue's target, training >= 70 % of raw physics;
- a profile of one iteration on the real runner, from timing wrappers installed on its
  instances (exclusive times, so nested parts are not counted twice): physics, the numpy servo
  law, the jitted JAX task, resets, host copies, the policy, the PPO update, logging.

Training and raw runs alternate, so both see the same load on a shared machine; every rate is
the median of ``--repeats`` timed runs after a warm-up iteration (JIT compilation), and the
ratio is the median of the per-pair ratios. Checkpoints are left out of the timed runs (rsl_rl
would write one at the end of every ``learn`` call); one is timed on its own and reported
amortised over ``save_interval``.

    python benchmarks/bench_train.py [--config configs/default.yaml] [--num-envs N]
        [--iterations 5] [--repeats 3] [--nthread N] [key=value ...]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

TARGET = 0.70
"""Training env steps/s over raw physics env steps/s that the issue asks for."""

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"

# Profile rows: (timer key, label), in the order printed; "other" is the remainder.
ROWS = (
    ("physics", "mujoco.batch physics (batch.step)"),
    ("servo", "numpy servo law (task.servo)"),
    ("substep_goal", "numpy substep goal (task.substep_goal)"),
    ("read_weights", "numpy bus read weights (task.read_weights)"),
    ("control", "JAX control: gait + IKT (_control_fn)"),
    ("observe", "JAX observe: gait, obs, reward (_observe_fn)"),
    ("reset", "resets (_reset_ids)"),
    ("backend", "BatchLocomotion.step rest (numpy, jax->numpy)"),
    ("wrapper", "RslRlVecEnv.step rest (torch, episode log)"),
    ("act", "policy: alg.act"),
    ("process", "policy: alg.process_env_step"),
    ("logger", "rsl_rl logger (process_env_step, log)"),
    ("returns", "learning: alg.compute_returns"),
    ("update", "learning: alg.update (PPO)"),
    ("other", "other (rsl_rl loop, check_nan, learn setup)"),
)
ENV_KEYS = ("physics", "servo", "substep_goal", "read_weights", "control", "observe", "reset")
GROUPS = (
    ("environment", (*ENV_KEYS, "backend", "wrapper")),
    ("policy", ("act", "process")),
    ("learning", ("returns", "update")),
)
"""Subtotals printed under the table: (name, timer keys)."""


def _environment() -> str:
    """Platform, CPU count and the versions of the libraries that set the speed."""
    import jax
    import mujoco
    import torch

    return (
        f"{platform.platform()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs; python {platform.python_version()}, jax {jax.__version__}, "
        f"mujoco {mujoco.__version__}, torch {torch.__version__}, numpy {np.__version__}"
    )


def _load() -> str:
    """The 1, 5 and 15 minute load averages, to judge how shared the machine was."""
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def build(config: str, overrides: list[str]) -> tuple[Any, Any, tempfile.TemporaryDirectory]:
    """The run's config and its runner, built as :func:`training.rsl.train` builds them.

    The runner logs to a temporary directory (returned, to be cleaned up by the caller) so that
    rsl_rl's TensorBoard writer and its per-step bookkeeping run as in training; with
    ``run_dir=None`` they would be skipped and the figures would flatter training.
    """
    import torch

    from training.config import load_config
    from training.rsl import _track_step_reward, make_runner

    cfg = load_config(config, overrides)
    if cfg.algorithm != "rsl_rl":
        raise SystemExit(f"bench_train measures algorithm=rsl_rl, the config has {cfg.algorithm}")
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    tmp = tempfile.TemporaryDirectory(prefix="bench_train-")
    runner = make_runner(cfg, tmp.name, progress=False)
    _track_step_reward(runner)
    logger = runner.logger
    # learn() opens the repository holding rsl_rl (here: this repo, whose venv is inside it) and
    # stores its git status and diff; that runs git on the repo and is not per-iteration work.
    logger.git_status_repos = []
    init_writer = logger.init_logging_writer

    def init_once() -> None:
        """One TensorBoard writer for all learn() calls, as one long training run has."""
        if logger.writer is None:
            init_writer()

    logger.init_logging_writer = init_once
    # learn() writes a checkpoint at its end; repeated short learn() calls would write one per
    # call instead of one per save_interval iterations. Timed apart in main() through the class.
    runner.save = lambda path, infos=None: None
    return cfg, runner, tmp


def _rate(fn: Callable[[], None], work: float) -> float:
    """``work / seconds`` of one call of ``fn``."""
    t0 = time.perf_counter()
    fn()
    return work / (time.perf_counter() - t0)


def timed_learn(runner: Any, cfg: Any, iterations: int, repeats: int) -> dict[str, Any]:
    """Training and raw physics env steps/s, timed alternately, and their ratio.

    Each repeat runs ``runner.learn(iterations)``, then steps the same ``mujoco.batch`` as many
    times as those iterations stepped it, from the states training left (holding the last servo
    torques), and restores the backend's state so that training continues from its own.
    """
    import mujoco.batch

    backend = runner.env.env
    substeps = backend.task.n_substeps
    env_steps = cfg.env_steps_per_iteration * iterations
    physics_calls = cfg.rsl_rl.num_steps_per_env * iterations * substeps

    def run_train() -> None:
        runner.learn(iterations)

    def run_raw() -> None:
        for _ in range(physics_calls):
            try:
                backend.batch.step()
            except mujoco.batch.SimulationError:
                pass  # the failed simulations stay put; the others have stepped

    def raw_rate() -> float:
        saved = backend.state_dict()
        try:
            # Physics steps/s over substeps = env steps/s at zero overhead.
            return _rate(run_raw, backend.num_envs * physics_calls / substeps)
        finally:
            backend.load_state_dict(saved)

    train, raw, ratio = [], [], []
    for i in range(repeats):
        train.append(_rate(run_train, env_steps))
        raw.append(raw_rate())
        ratio.append(train[-1] / raw[-1])
        print(
            f"  repeat {i + 1}: training {train[-1]:,.0f}, raw physics {raw[-1]:,.0f} env steps/s"
            f" ({100 * ratio[-1]:.1f} %)"
        )
    return {
        "train": float(np.median(train)),
        "raw": float(np.median(raw)),
        "ratio": float(np.median(ratio)),
    }


class Profile:
    """Exclusive wall time per category from wrappers around the runner's callables.

    A wrapped call's time, minus the time of wrapped calls made inside it, goes to its
    category, so nested parts (the physics inside ``BatchLocomotion.step`` inside
    ``RslRlVecEnv.step``) are counted once. The wrappers are instance attributes;
    :meth:`remove` restores the originals.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._children: list[float] = []  # time of wrapped calls inside each open call
        self._installed: list[tuple[Any, str, bool, Any]] = []

    def wrap(self, key: str, fn: Callable[..., Any], block: bool = False) -> Callable[..., Any]:
        """``fn`` timed into ``key``; ``block`` waits for a JAX result (dispatch is async)."""
        import jax

        def timed(*args: Any, **kwargs: Any) -> Any:
            """Call ``fn``, recording its exclusive time."""
            self._children.append(0.0)
            t0 = time.perf_counter()
            try:
                out = fn(*args, **kwargs)
                if block:
                    out = jax.block_until_ready(out)
            finally:
                total = time.perf_counter() - t0
                self.seconds[key] += total - self._children.pop()
                self.calls[key] += 1
                if self._children:
                    self._children[-1] += total
            return out

        return timed

    def patch(self, obj: Any, name: str, value: Any) -> None:
        """Set ``obj.name`` to ``value``, remembering what to restore."""
        had = name in vars(obj)
        self._installed.append((obj, name, had, vars(obj).get(name)))
        setattr(obj, name, value)

    def time_attr(self, key: str, obj: Any, name: str, block: bool = False) -> None:
        """Replace the callable ``obj.name`` with its timed wrapper."""
        self.patch(obj, name, self.wrap(key, getattr(obj, name), block))

    def remove(self) -> None:
        """Restore every patched attribute, last first."""
        for obj, name, had, old in reversed(self._installed):
            if had:
                setattr(obj, name, old)
            else:
                delattr(obj, name)
        self._installed.clear()


class TimedBatch:
    """A ``mujoco.batch.Batch`` whose ``step`` is timed; everything else is the batch's own.

    ``Batch`` is a pybind object whose methods cannot be replaced, so the backend's ``batch``
    attribute is pointed at this proxy instead. The arrays the backend bound at construction
    (``_qpos``, ``_ctrl``...) are views of the same simulations and stay valid.
    """

    def __init__(self, batch: Any, step: Callable[..., Any]) -> None:
        self._batch = batch
        self.step = step

    def __getattr__(self, name: str) -> Any:
        """Everything but ``step`` (``bind``, ``reset``, ``forward``, ``warning``...)."""
        return getattr(self._batch, name)


def install(profile: Profile, runner: Any) -> None:
    """Install the profile's timers on the runner, its environment and its algorithm."""
    wrapper = runner.env
    backend = wrapper.env
    task = backend.task
    batch = backend.batch
    profile.patch(backend, "batch", TimedBatch(batch, profile.wrap("physics", batch.step)))
    for key in ("servo", "substep_goal", "read_weights"):
        profile.time_attr(key, task, key)
    profile.time_attr("control", backend, "_control_fn", block=True)
    profile.time_attr("observe", backend, "_observe_fn", block=True)
    profile.time_attr("reset", backend, "_reset_ids")
    profile.time_attr("backend", backend, "step")
    profile.time_attr("wrapper", wrapper, "step")
    alg = runner.alg
    profile.time_attr("act", alg, "act")
    profile.time_attr("process", alg, "process_env_step")
    profile.time_attr("returns", alg, "compute_returns")
    profile.time_attr("update", alg, "update")
    # logger.log is HantrRunner's per-iteration hook around rsl_rl's own log.
    profile.time_attr("logger", runner.logger, "process_env_step")
    profile.time_attr("logger", runner.logger, "log")


def profile_learn(runner: Any, cfg: Any, iterations: int) -> tuple[dict[str, float], float]:
    """Seconds per iteration of every profile category, and the iteration's wall time."""
    profile = Profile()
    install(profile, runner)
    try:
        t0 = time.perf_counter()
        runner.learn(iterations)
        wall = (time.perf_counter() - t0) / iterations
    finally:
        profile.remove()
    per_it = {k: s / iterations for k, s in profile.seconds.items()}
    per_it["other"] = wall - sum(per_it.values())
    return per_it, wall


def report_profile(per_it: dict[str, float], wall: float, env_steps: int, raw_us: float) -> None:
    """Print the profile table: ms per iteration, % of it, µs per env step."""
    print(f"  {'category':<46} {'ms/it':>9} {'%':>6} {'µs/env step':>12}")

    def row(label: str, s: float) -> None:
        """One line of the table."""
        print(f"  {label:<46} {1e3 * s:9.1f} {100 * s / wall:6.1f} {1e6 * s / env_steps:12.2f}")

    for key, label in ROWS:
        row(label, per_it.get(key, 0.0))
    print("  " + "-" * 76)
    for name, keys in GROUPS:
        row(f"subtotal {name}", sum(per_it.get(k, 0.0) for k in keys))
    row("iteration (wall)", wall)
    print(
        "  JAX rows include moving their numpy arguments in and wait for the result; turning it"
        " back into numpy is in the BatchLocomotion.step row"
    )
    print(
        f"  raw physics of the same steps: {raw_us:.2f} µs/env step (interleaved runs above); "
        f"physics inside training: {1e6 * per_it.get('physics', 0.0) / env_steps:.2f}"
    )


def main() -> None:
    """Parse the command line, run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--config", default=str(DEFAULT_CONFIG), help="YAML config (default: configs/default.yaml)"
    )
    ap.add_argument("--num-envs", type=int, default=None, help="environments (default: config's)")
    ap.add_argument("--iterations", type=int, default=5, help="iterations per timed repeat")
    ap.add_argument("--repeats", type=int, default=3, help="timed repetitions (median)")
    ap.add_argument("--nthread", type=int, default=None, help="mujoco.batch threads (config's)")
    ap.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    args = ap.parse_args()
    if args.iterations < 1 or args.repeats < 1:
        ap.error("--iterations and --repeats must be >= 1")
    overrides = list(args.overrides)
    if args.num_envs is not None:
        overrides.append(f"num_envs={args.num_envs}")
    if args.nthread is not None:
        overrides.append(f"nthread={args.nthread}")

    from hantr_rl.config import ConfigError

    print(_environment())
    load_before = _load()
    try:
        cfg, runner, tmp = build(args.config, overrides)
    except ConfigError as e:
        ap.error(str(e))
    with tmp:
        backend = runner.env.env
        substeps = backend.task.n_substeps
        steps_per_it = cfg.env_steps_per_iteration
        print(
            f"config {args.config} {' '.join(overrides)}: {cfg.num_envs} envs x "
            f"{cfg.rsl_rl.num_steps_per_env} steps = {steps_per_it} env steps per iteration, "
            f"{substeps} physics substeps per env step, action_mode={cfg.env.action_mode}, "
            f"nthread={cfg.nthread} (0: all CPUs), torch_threads={cfg.torch_threads}"
        )
        t0 = time.perf_counter()
        # Compiles the jitted task functions; random episode starts as training's first call.
        runner.learn(1, init_at_random_ep_len=cfg.rsl_rl.init_at_random_ep_len)
        print(f"warm-up iteration (JIT compile included): {time.perf_counter() - t0:.1f} s")

        print(f"timed: {args.repeats} x ({args.iterations} iterations, then the raw physics)")
        r = timed_learn(runner, cfg, args.iterations, args.repeats)
        verdict = "meets" if r["ratio"] >= TARGET else "MISSES"
        print(f"training (PPO update included): {r['train']:,.0f} env steps/s")
        print(
            f"  raw mujoco.batch physics {r['raw'] * substeps:,.0f} steps/s / {substeps} substeps"
            f" = {r['raw']:,.0f} env steps/s at zero overhead"
        )
        print(
            f"  training / raw = {100 * r['ratio']:.1f} % (median over interleaved runs; "
            f"{verdict} the {100 * TARGET:.0f} % target)"
        )

        t0 = time.perf_counter()
        type(runner).save(runner, os.path.join(tmp.name, "model_0.pt"))
        save = time.perf_counter() - t0
        print(
            f"  not included: one checkpoint {1e3 * save:.0f} ms, every {cfg.save_interval} "
            f"iterations in training = {1e3 * save / cfg.save_interval:.2f} ms per iteration"
        )

        print(
            f"profile: {args.iterations} more iterations with timers on the runner's instances "
            "(their overhead is in the table; compare the wall time with the rate above)"
        )
        per_it, wall = profile_learn(runner, cfg, args.iterations)
        print(f"  profiled pass: {steps_per_it / wall:,.0f} env steps/s")
        report_profile(per_it, wall, steps_per_it, 1e6 / r["raw"])
        if runner.logger.writer is not None:
            runner.logger.writer.close()
    print(f"load average before: {load_before}; after: {_load()}")


if __name__ == "__main__":
    main()
