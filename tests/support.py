"""What several test files share: the tiny rsl_rl run, and the environment of a JAX subprocess.

Imported as ``support`` (pytest puts ``tests/`` on ``sys.path``); it imports nothing heavy, so
``conftest`` may use it before anything imports jax.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

TINY_RSL = [
    "num_envs=4",
    "iterations=3",
    "save_interval=1",
    "rsl_rl.num_steps_per_env=8",
    "env.episode_length=12",
    "thresholds.enabled=false",
]
"""``train.py`` overrides of an rsl_rl run that takes seconds: 3 iterations of 4 x 8 steps, a
checkpoint each, no threshold fit (it exports unless ``export_bundle=false`` is added)."""


def jax_cache_dir() -> Path:
    """The suite's persistent JAX compilation cache.

    ``JAX_COMPILATION_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/hantr-rl/jax`` (``~/.cache``
    without ``XDG_CACHE_HOME``).
    """
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "hantr-rl" / "jax"


def jax_subprocess_env(devices: int, xla_flags: Sequence[str] = ()) -> dict[str, str]:
    """This process's environment for a JAX subprocess on ``devices`` CPU devices.

    The CPU platform, the suite's compilation cache, the caller's XLA flags without any device
    count, then ``devices`` (a host device count above one) and ``xla_flags``.
    """
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    cache = jax_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    if devices > 1:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join([*flags, *xla_flags])
    return env
