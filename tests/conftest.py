"""Suite-wide setup: a persistent JAX compilation cache shared by every test process.

Most of the suite's time is XLA compiling MJX programs on the CPU. JAX can keep compiled
programs on disk and reuse them in later processes; the cache lives in the user's cache
directory (``$XDG_CACHE_HOME/hantr-rl/jax``, else ``~/.cache/hantr-rl/jax``), outside the
checkout, so a fresh clone on the same machine reuses it, and independent of pytest's cache
plugin (absent under ``-p no:cacheprovider``). ``JAX_COMPILATION_CACHE_DIR`` overrides the
place. The variables are set before anything imports jax, and subprocesses (the Brax training
tests) inherit them. A cached program is keyed by its HLO, the jax/jaxlib versions and the XLA
flags, so it is reused only for the identical compilation.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from support import jax_cache_dir

from deploy.priority import raised_priority

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(jax_cache_dir()))
# JAX caches only compilations longer than 1 s by default; the suite's many sub-second ones
# (kinematics, gait steps) add up as well. Entries of every size are kept.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

# The files that take longest, slowest first (measured cold on the 2-core machine: Brax
# training subprocesses and MJX compiles). Under the suite's ``--dist loadfile``, pytest-xdist
# (3.5 and later) hands out files by their number of tests, largest first, whatever this order
# says; ``--no-loadscope-reorder`` would keep it, but starting both Brax files at once made a
# cold suite slower (1172 s against 838 s, measured), so the order applies to ``-n 0`` runs.
SLOW_FIRST = (
    "test_train.py",
    "test_brax_scale.py",
    "test_compare.py",
    "test_env.py",
    "test_wrappers.py",
    "test_gait.py",
    "test_export.py",
)


def pytest_collection_modifyitems(config, items):
    """Order the collected tests: :data:`SLOW_FIRST` files first, each file's tests in order."""
    rank = {name: k for k, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: keeps file order


@pytest.fixture(autouse=True)
def _realtime_priority(request: pytest.FixtureRequest) -> Iterator[None]:
    """Run a ``realtime`` test, and the threads it starts, at the control loop's priority.

    Such a test runs the runtime against a virtual bus or the MuJoCo robot on the wall clock.
    The other worker's XLA threads starved it on 2 cores: 42 of 85 cycles overran and the
    watchdog held 21 times, or 44 reads of 220 timed out (two of 363 tests in one fresh-clone
    run of ba44d4c). At :data:`deploy.priority.CONTROL_NICENESS` it keeps its deadlines against
    two busy cores, as ``hantr-deploy`` does on the robot. Without the right to raise priority
    (not root, ``ulimit -e`` 0) it runs as before, and a busy machine can still fail it.
    """
    if request.node.get_closest_marker("realtime") is None:
        yield
        return
    with raised_priority():
        yield
