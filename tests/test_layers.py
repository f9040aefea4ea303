"""The packages are layers: the robot-safe core, the runtime, the simulator, training above it.

- Every module of :mod:`hantr_rl` (found by ``pkgutil.walk_packages``), imported one by one in
  a fresh interpreter, loads nothing beyond the standard library and the robot's own
  dependencies (numpy, pyserial); the JAX twins (:data:`JAX_TWINS`) may load jax, and nothing of
  the simulator or of training.
- No module of ``hantr_rl/`` imports ``envs``, ``deploy``, ``training`` or ``experiments``, and
  none of ``deploy/`` imports ``envs``, ``training`` or ``experiments``, not even inside a
  function (read from the source, so an import that only a rare path runs counts too).
- The modules of the project's packages import each other without a circle, again counting the
  imports inside functions.
"""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import hantr_rl

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("hantr_rl", "deploy", "envs", "training", "experiments")
"""The project's packages (``[tool.setuptools.packages.find]`` in pyproject.toml)."""
JAX_TWINS = ("hantr_rl.kinematics", "hantr_rl.gait")
"""The JAX kinematics and gait: the only modules of the core that import jax."""
ROBOT_DEPENDENCIES = ("numpy", "serial")
"""What the robot installs besides the standard library (``[project] dependencies``)."""
NOT_BELOW = {
    "hantr_rl": ("envs", "deploy", "training", "experiments"),
    "deploy": ("envs", "training", "experiments"),
}
"""Packages that a package must not import: they sit above it."""

_IMPORT_EACH = r"""
import importlib, json, sys
names, twins, allowed, above = json.loads(sys.argv[1])
start = {m.split(".")[0] for m in sys.modules}
bad = {}
# The jax-free modules first, so that what one loads is charged to it, not to a twin before it.
for name in sorted(names, key=lambda n: n in twins):
    before = {m.split(".")[0] for m in sys.modules}
    importlib.import_module(name)
    new = {m.split(".")[0] for m in sys.modules} - before - start - set(sys.stdlib_module_names)
    if name in twins:
        wrong = sorted(m for m in new if m in above or m in ("torch", "mujoco", "brax", "optax"))
    else:
        wrong = sorted(new - set(allowed) - {"hantr_rl"})
    if wrong:
        bad[name] = wrong
print(json.dumps(bad))
"""


def _core_modules() -> list[str]:
    return [m.name for m in pkgutil.walk_packages(hantr_rl.__path__, "hantr_rl.")]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _sources() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """Every module that ``path`` imports anywhere (module level or inside a function)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:  # ``from pkg import mod`` imports the module pkg.mod
                sub = f"{node.module}.{a.name}"
                found.add(sub if sub in modules else node.module)
    return found


def test_walk_finds_the_core() -> None:
    names = _core_modules()
    assert {"hantr_rl.spec", "hantr_rl.contract", "hantr_rl.gait_np", *JAX_TWINS} <= set(names)


def test_every_core_module_imports_only_what_the_robot_has() -> None:
    names = _core_modules()
    above = sorted({p for ps in NOT_BELOW.values() for p in ps})
    arg = json.dumps([names, list(JAX_TWINS), list(ROBOT_DEPENDENCIES), above])
    out = subprocess.run(
        [sys.executable, "-c", _IMPORT_EACH, arg],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
        check=True,
    )
    assert json.loads(out.stdout) == {}, "modules that load more than the robot has"


@pytest.mark.parametrize("package", sorted(NOT_BELOW))
def test_no_import_reaches_up(package: str) -> None:
    modules = _sources()
    wrong = {
        name: sorted(m for m in _imports(path, modules) if m.split(".")[0] in NOT_BELOW[package])
        for name, path in modules.items()
        if name.split(".")[0] == package
    }
    assert {k: v for k, v in wrong.items() if v} == {}


def test_no_import_circle() -> None:
    modules = _sources()
    graph = {name: _imports(path, modules) & set(modules) for name, path in modules.items()}
    graph = {name: deps - {name} for name, deps in graph.items()}
    done: set[str] = set()

    def circle_from(name: str, path: list[str]) -> list[str] | None:
        if name in path:
            return path[path.index(name) :] + [name]
        if name in done:
            return None
        for dep in sorted(graph[name]):
            found = circle_from(dep, [*path, name])
            if found:
                return found
        done.add(name)
        return None

    for name in sorted(graph):
        circle = circle_from(name, [])
        assert circle is None, " -> ".join(circle)
