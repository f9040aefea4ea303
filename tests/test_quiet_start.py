"""Start-up is quiet: importing the MJX and Brax modules prints nothing a user cannot act on.

mujoco 4.0's ``mujoco.mjx`` prints two lines when NVIDIA Warp is not installed (see
:mod:`envs.mjx_import`). In a fresh interpreter, importing ``mujoco.mjx`` directly must print
them (else this test proves nothing), and importing the project's modules that bring in MJX and
Brax must not; other output of that import is passed on.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from envs import mjx_import

REPO = Path(__file__).resolve().parents[1]
NOTICE = "Failed to import warp"
IMPORT_TIMEOUT = 300
"""Seconds one fresh interpreter may take to import jax, MJX and Brax on the shared machine."""


def _stdout_of(code: str) -> str:
    proc = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=IMPORT_TIMEOUT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@pytest.mark.skipif(importlib.util.find_spec("warp") is not None, reason="Warp is installed")
def test_mjx_and_brax_modules_import_without_the_warp_notice():
    assert NOTICE in _stdout_of("import mujoco.mjx")
    quiet = "import envs.wrappers, envs.mjx_env, training.brax_ppo; print('imported')"
    assert _stdout_of(quiet) == "imported\n"


def test_only_the_warp_is_missing_lines_are_dropped():
    missing = mjx_import._WARP_MISSING
    assert missing.match("Failed to import warp: No module named 'warp'")
    assert missing.match("Failed to import mujoco_warp: No module named 'warp'")
    # A Warp that is installed but broken is something to fix: that line stays.
    assert not missing.match("Failed to import warp: CUDA driver version is insufficient")
    assert not missing.match("Failed to import mujoco_warp: No module named 'mujoco_warp._src'")
