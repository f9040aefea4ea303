"""How many MJX environments one vmapped call may batch on XLA:CPU without deadlocking in LAPACK.

MJX factorises the dense mass matrix (``smooth.factor_m``) and the Newton solver's Hessian with
``jax.scipy.linalg.cho_factor`` and solves with ``cho_solve``; vmapped over environments these
are one batched LAPACK custom call each (``lapack_spotrf_ffi`` on (B, nv, nv) and
``lapack_strsm_ffi`` on (B, nv, 1) right-hand sides). jaxlib 0.10 (``jaxlib/cpu/lapack_kernels.cc``,
``ParallelBatchMap``, added in jax commit bfd9e1fb) splits such a batch into chunks that it
schedules on XLA:CPU's intra-op Eigen pool, then blocks the calling thread on an
``absl::BlockingCounter`` until they have run. The calling thread is itself a thread of that
pool, so once every pool thread (two on this project's 2-core machine) is blocked in such a call
no thread is left to run the chunks: the process waits on futexes forever, with no CPU use.

Measured here (jax/jaxlib 0.10.2, 2 cores): Brax PPO at 64 environments on one device, and a
plain ``jit`` rollout of :func:`envs.wrappers.wrap_for_brax_training` at 64 environments without
Brax, hang after compiling; gdb shows both ``tf_XLAEigen`` threads in
``BlockingCounter::Wait <- ParallelBatchMap <- CholeskyFactorization <- lapack_spotrf_ffi`` and
the main thread in ``BlockUntilReady``. A 20-line jax-only script (32 independent batched
``cho_factor`` of 64 x 24 x 24 in one jit) reproduces it; with batches of 32 x 24 x 24 (below
the split threshold) or ``PJRT_NPROC=1`` (a one-thread pool) the same script completes.
``--xla_cpu_multi_thread_eigen=false`` does not help, and ``--xla_cpu_use_thunk_runtime=false``
is ignored by this XLA ("no longer supported").

jaxlib splits a call of ``batch`` matrices into chunks of ``max(ceil(batch / threads),
ceil(200000 / cost))`` when ``batch * cost >= 200000`` FLOP (``kMinWorkPerTask``) and the pool
has more than one thread, with ``cost = n**3 // 3`` for ``potrf`` and ``n * n * k`` for ``trsm``
with ``k`` right-hand sides; a call whose chunk covers the whole batch runs inline. For HAntR
``nv = 30``: 9000 FLOP per Cholesky, so batches of 24 environments or more split.
:func:`chunk_size` keeps every call below the work threshold (22 environments for HAntR), and
:class:`envs.wrappers.VmapModelWrapper` runs larger batches as a ``lax.scan`` over chunks of
that size. Upstream removed the split from open-source builds
("Don't try to parallelize LAPACK kernels in opensource builds", jax commit 859992407d, after
jax 0.11.0); with such a jaxlib this module can go.
"""

from __future__ import annotations

import os

LAPACK_MIN_WORK = 200_000
"""jaxlib's ``kMinWorkPerTask`` [FLOP]: a batched LAPACK call with less work runs inline."""

SPLITTING_JAXLIB = (0, 10, 0)
"""The first jaxlib whose CPU LAPACK kernels split batches over the intra-op pool."""


def intra_op_threads() -> int:
    """Threads of XLA:CPU's intra-op pool as PjRt sizes it: ``PJRT_NPROC``, ``NPROC``, or CPUs.

    Read from the environment now; the pool itself is sized once, when JAX creates its CPU
    backend.
    """
    for name in ("PJRT_NPROC", "NPROC"):
        value = os.environ.get(name, "")
        if value.strip().isdigit():
            return int(value)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def lapack_splits() -> bool:
    """Whether batched LAPACK calls of the default JAX backend can split (and so deadlock)."""
    import jax
    import jaxlib

    version = tuple(int(p) for p in jaxlib.__version__.split(".")[:3] if p.isdigit())
    return version >= SPLITTING_JAXLIB and jax.default_backend() == "cpu" and intra_op_threads() > 1


def inline_batch(nv: int) -> int:
    """The largest batch of (nv, nv) Choleskys and one-column solves that jaxlib never splits.

    The batch's work stays below ``LAPACK_MIN_WORK``; 1 where one matrix alone is above it (a
    batch of one is never split).
    """
    cost = max(nv**3 // 3, nv * nv, 1)
    return max(1, (LAPACK_MIN_WORK - 1) // cost)


def chunk_size(batch: int, nv: int, limit: int | None = None) -> int:
    """Environments per vmapped call for ``batch`` environments of a model with ``nv`` dofs.

    ``batch`` (no chunking) where batched LAPACK cannot split or the batch is small enough;
    otherwise the even split into the fewest chunks of at most :func:`inline_batch` (the last
    chunk is padded, see :class:`envs.wrappers.VmapModelWrapper`).

    Args:
        batch: environments in the call.
        nv: degrees of freedom of the model (the Cholesky factor is nv x nv).
        limit: largest chunk; ``None`` for :func:`inline_batch` when :func:`lapack_splits`,
            else no limit.
    """
    if limit is None:
        if not lapack_splits():
            return batch
        limit = inline_batch(nv)
    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    if batch <= limit:
        return batch
    chunks = -(-batch // limit)
    return -(-batch // chunks)
