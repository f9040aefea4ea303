"""Brax PPO at 64 environments on one CPU device: it finishes instead of deadlocking.

jaxlib 0.10 deadlocks in MJX's batched Cholesky factorisations once a vmapped batch is large
enough to be split over XLA:CPU's intra-op thread pool (24 or more HAntR environments; see
:mod:`envs.cpu_lapack`). Brax PPO at 64 environments on one device hung in its first training
epoch; :class:`envs.wrappers.VmapModelWrapper` now runs such batches in chunks that stay below
the split. The run here is as small as Brax allows at 64 environments (one minibatch of 64
two-step unrolls, one update, two iterations) and goes in a subprocess with a timeout, so a
deadlock fails the test instead of hanging the suite. Compiling the reset and the training
epoch is most of its time; the subprocess keeps its compiled programs in JAX's persistent cache
(``JAX_COMPILATION_CACHE_DIR``, else ``~/.cache/hantr-rl/jax``), so the warm-start resume that
follows loads them instead of compiling them again (it keeps the first run's environment models,
which are constants of the programs; the test checks that the resume writes no big program to
the cache), and so do later runs. That is why the run has ``brax.episode_stats=false``: JAX does
not cache an executable that has host callbacks, and the episode tap is one. Measured on the
2-core machine with other work on the second core: 291 to 302 s with an empty cache, 82 s with
a warm one; it was 584 s cold when the resume compiled every program anew and Brax's unused
evaluator compiled a reset of 128 environments in both runs (see
``training.brax_ppo._NoEvalEnv``).

The chunked vmap itself is checked against one plain vmap on a toy environment (no compile of
MJX), and the chunk sizes against jaxlib's split threshold.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from support import jax_subprocess_env

from envs import cpu_lapack
from envs.wrappers import VmapModelWrapper
from training.rundir import checkpoints

REPO = Path(__file__).resolve().parents[1]
NUM_ENVS = 64
ITERATIONS = 2
OVERRIDES = [
    "algorithm=brax",
    "backend=mjx",
    "env.terrain=flat",
    f"num_envs={NUM_ENVS}",
    f"iterations={ITERATIONS}",
    "env.episode_length=2",  # every environment ends and restarts in every iteration
    "brax.batch_size=64",
    "brax.num_minibatches=1",
    "brax.unroll_length=2",
    "brax.num_updates_per_batch=1",
    # No EpisodeTap: JAX never writes an executable with host callbacks to its persistent
    # cache, and the training epoch is the 2 to 3 min compile the cache should skip.
    "brax.episode_stats=false",
    "policy.actor_hidden=[16]",
    "policy.critic_hidden=[16]",
    "export_bundle=false",
    "thresholds.enabled=false",
]
RESUME_BIG_COMPILE_S = 1
"""A program the resume writes to the persistent cache with a compile time of this many whole
seconds or more was compiled anew, not loaded: the cache missed [s]."""
TIMEOUT_S = 900
"""Upper bound for the subprocess [s]: a deadlock fails here instead of hanging the suite."""

_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    from envs import cpu_lapack
    from training.brax_ppo import make_env
    from training.config import load_config
    from training.run import train
    run_dir, overrides = sys.argv[1], sys.argv[2:]
    cfg = load_config(None, overrides)
    hist = []
    train(cfg, run_dir, progress=False, on_iteration=lambda i, m: hist.append([i, m]))
    # Warm-start resume: one more iteration from the latest parameters. Its reset and training
    # epoch are the first run's programs (the same models), so they come from the persistent
    # compilation cache. Recorded: what this process writes to the cache during the resume,
    # with the whole seconds each took to compile (other test processes share the directory).
    from jax._src import compilation_cache as cc
    written, put = [], cc.put_executable_and_time
    def record(key, module, executable, backend, compile_time):
        written.append([module, compile_time])
        return put(key, module, executable, backend, compile_time)
    cc.put_executable_and_time = record
    resumed = []
    train(resume=run_dir, resume_overrides=[f"iterations={cfg.iterations + 1}"],
          progress=False, on_iteration=lambda i, m: resumed.append(i))
    cc.put_executable_and_time = put
    chunk = cpu_lapack.chunk_size(cfg.num_envs, make_env(cfg).sys.nv)
    with open(run_dir + "/test_result.json", "w") as f:
        json.dump({"devices": jax.local_device_count(), "history": hist, "chunk": chunk,
                   "resumed": resumed, "resume_cache_writes": written}, f)
    """
)


def test_brax_64_envs_one_device_finishes(tmp_path):
    run_dir = tmp_path / "run"
    # One CPU device, whatever the caller forced: the deadlock needs the whole batch on one.
    env = jax_subprocess_env(devices=1)
    for name in ("PJRT_NPROC", "NPROC"):  # the pool size the deadlock needs: all CPUs
        env.pop(name, None)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _SCRIPT, str(run_dir), *OVERRIDES],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"Brax PPO at {NUM_ENVS} environments did not finish in {TIMEOUT_S} s: {e}")
    assert proc.returncode == 0, proc.stderr[-4000:]
    result = json.loads((run_dir / "test_result.json").read_text())
    assert result["devices"] == 1
    if cpu_lapack.intra_op_threads() > 1:
        assert result["chunk"] < NUM_ENVS  # the chunked path is what ran
    assert [i for i, _ in result["history"]] == list(range(ITERATIONS))
    assert all(np.isfinite(m["value_loss"]) for _, m in result["history"])
    assert result["resumed"] == [ITERATIONS]  # the resumed run counts on from the checkpoint
    # The resume compiled nothing big anew: the reset and the epoch take 40 to 160 s to compile
    # cold, the programs it may compile again (below JAX's 0.1 s caching threshold in the first
    # run, just above it now) well under a second.
    big = [w for w in result["resume_cache_writes"] if w[1] >= RESUME_BIG_COMPILE_S]
    assert big == [], big
    assert [k for k, _ in checkpoints(run_dir)] == list(range(ITERATIONS + 2))


# ---------------------------------------------------------------------------- chunking


def test_chunk_sizes_stay_below_the_lapack_split(monkeypatch):
    assert cpu_lapack.inline_batch(30) == 22  # HAntR: 9000 FLOP per 30 x 30 Cholesky
    for nv in (6, 30, 60, 200):
        b = cpu_lapack.inline_batch(nv)
        cost = max(nv**3 // 3, nv * nv)
        # Below the work threshold (or one matrix, which jaxlib never splits), and the largest.
        assert b * cost < cpu_lapack.LAPACK_MIN_WORK or b == 1
        assert (b + 1) * cost >= cpu_lapack.LAPACK_MIN_WORK
    monkeypatch.setattr(cpu_lapack, "lapack_splits", lambda: True)
    assert cpu_lapack.chunk_size(8, 30) == 8
    assert cpu_lapack.chunk_size(64, 30) == 22  # three chunks, the last padded by two
    assert cpu_lapack.chunk_size(23, 30) == 12
    monkeypatch.setattr(cpu_lapack, "lapack_splits", lambda: False)
    assert cpu_lapack.chunk_size(4096, 30) == 4096
    monkeypatch.setenv("PJRT_NPROC", "1")
    assert cpu_lapack.intra_op_threads() == 1


class _Toy(Env):
    """A one-number environment whose model has a per-environment, a shared and an empty field."""

    def __init__(self) -> None:
        self.sys = {"gain": jnp.ones(3), "bias": jnp.arange(2.0), "empty": jnp.zeros((0, 2))}

    def reset(self, rng: jax.Array) -> State:
        x = self.sys["gain"].sum() + self.sys["bias"][0] + rng[0].astype(jnp.float32)
        return State(None, x, jnp.zeros(()), jnp.zeros(()), {}, {"empty": jnp.zeros((0,))})

    def step(self, state: State, action: jax.Array) -> State:
        x = state.obs * self.sys["gain"][0] + action.sum() + self.sys["bias"][1]
        return state.replace(obs=x, reward=x)

    observation_size = 1
    action_size = 2
    backend = "toy"


def test_chunked_vmap_equals_one_vmap():
    batch = 7

    def randomize(sys):
        scale = 1.0 + jnp.arange(batch, dtype=jnp.float32)
        return dict(sys, gain=sys["gain"][None] * scale[:, None]), {
            "gain": 0,
            "bias": None,
            "empty": None,
        }

    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    action = jnp.arange(batch * 2.0).reshape(batch, 2)
    for rand in (randomize, None):
        ref = VmapModelWrapper(_Toy(), rand, max_chunk=batch)
        want = jax.jit(ref.step)(jax.jit(ref.reset)(keys), action)
        for max_chunk in (1, 3, 4):  # even chunks, and padded last chunks
            w = VmapModelWrapper(_Toy(), rand, max_chunk=max_chunk)
            assert w.chunk(batch) <= max_chunk
            got = jax.jit(w.step)(jax.jit(w.reset)(keys), action)
            np.testing.assert_array_equal(got.obs, want.obs)
            assert got.info["empty"].shape == (batch, 0)
    with pytest.raises(ValueError, match="max_chunk"):
        VmapModelWrapper(_Toy(), None, max_chunk=0)
