"""The lock of tested versions (``constraints.txt``): check it, or refresh it on purpose.

    python tools/lock.py             # refresh: newest versions pyproject.toml allows, tested
    python tools/lock.py --no-test   # refresh without running the tests (not for committing)
    python tools/lock.py --check     # the lock pins every dependency, within pyproject's ranges

``pyproject.toml`` keeps compatible ranges for people who use hantr-rl as a library; the
README's commands and ``.ci/run`` install with ``pip install -c constraints.txt ...``, so every
machine gets the exact versions the suite passed with, whatever was released since (a patch
release of rsl-rl-lib once broke the export on fresh installs).

A refresh builds a new virtual environment in a temporary directory, installs the project with
every extra (``train``, ``dev``, ``onnx``) and *no* constraints, so pip resolves the newest
releases inside pyproject's ranges, freezes what it installed, runs the README's test command
(``python -m pytest``) in that environment, and only when the tests pass replaces
``constraints.txt`` (atomically) and prints what moved. A failing refresh leaves the lock as it
was and says where the failing environment is kept. The lock is made for the Python and the
platform that run the refresh (this project's machines: CPython 3.11 on Linux x86-64).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import tomllib
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
LOCK_FILE = "constraints.txt"
EXTRAS = ("train", "dev", "onnx")
PROJECT = "hantr-rl"
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)\s*$")
HEADER = """\
# The lock of tested versions: `pip install -c constraints.txt ...` (the README's commands and
# .ci/run do). pyproject.toml keeps the compatible ranges. Made by `python tools/lock.py` on
# {python} ({platform}) with the test suite passing; refresh it the same way, never by hand.
"""

Runner = Callable[..., subprocess.CompletedProcess]


class LockError(RuntimeError):
    """The lock is malformed, incomplete, or disagrees with pyproject.toml."""


def parse_lock(text: str) -> dict[str, str]:
    """``{canonical name: version}`` of a lock's ``name==version`` lines.

    Raises:
        LockError: a line that is neither a comment nor an exact pin, or a name twice.
    """
    pins: dict[str, str] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        m = _PIN.match(line)
        if m is None:
            raise LockError(f"{LOCK_FILE} line {n}: {raw!r} is not an exact pin name==version")
        name = canonicalize_name(m.group(1))
        if name in pins:
            raise LockError(f"{LOCK_FILE} line {n}: {m.group(1)} is pinned twice")
        Version(m.group(2))  # raises InvalidVersion on nonsense
        pins[name] = m.group(2)
    return pins


def render_lock(frozen: dict[str, str], python: str, platform: str) -> str:
    """The lock's text from ``pip freeze``'s ``{name: version}`` (sorted, the project dropped).

    Local version labels (``torch 2.13.0+cpu``) are dropped: a constraint without one matches
    every local build of that release, so the lock works wherever the same release is served.
    """
    lines = [HEADER.format(python=python, platform=platform)]
    for name in sorted(frozen, key=canonicalize_name):
        if canonicalize_name(name) == PROJECT:
            continue
        lines.append(f"{name}=={Version(frozen[name]).public}\n")
    return "".join(lines)


def parse_freeze(text: str) -> dict[str, str]:
    """``{name: version}`` of ``pip freeze --exclude-editable`` output (its exact pins only)."""
    out = {}
    for line in text.splitlines():
        m = _PIN.match(line.strip())
        if m:
            out[m.group(1)] = m.group(2)
    return out


def requirements(pyproject: Path) -> list[Requirement]:
    """The project's dependencies and those of every extra in :data:`EXTRAS`."""
    project = tomllib.loads(pyproject.read_text())["project"]
    reqs = [Requirement(r) for r in project.get("dependencies", [])]
    for extra in EXTRAS:
        reqs += [Requirement(r) for r in project.get("optional-dependencies", {}).get(extra, [])]
    return reqs


def check(lock_text: str, pyproject: Path) -> list[str]:
    """What is wrong with the lock against pyproject's requirements (empty: nothing).

    Every direct requirement (with its extras' dependencies) must be pinned, at a version its
    range allows. Transitive dependencies are pinned by construction (the lock is a freeze).
    """
    pins = parse_lock(lock_text)
    problems = []
    for req in requirements(pyproject):
        if req.marker is not None and not req.marker.evaluate():
            continue
        name = canonicalize_name(req.name)
        if name not in pins:
            problems.append(f"{req.name} ({req}) is not pinned in {LOCK_FILE}")
        elif not req.specifier.contains(pins[name], prereleases=True):
            problems.append(
                f"{req.name}=={pins[name]} in {LOCK_FILE} is outside pyproject's {req.specifier}"
            )
    return problems


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def changes(old: dict[str, str], new: dict[str, str]) -> list[str]:
    """Human-readable lines of what a refresh moved: ``name old -> new``, added, removed."""
    out = []
    for name in sorted(set(old) | set(new)):
        a, b = old.get(name), new.get(name)
        if a != b:
            out.append(f"{name}: {a or '(new)'} -> {b or '(removed)'}")
    return out


def refresh(
    repo: Path = REPO,
    *,
    python: str = sys.executable,
    run_tests: bool = True,
    runner: Runner = subprocess.run,
    workdir: Path | None = None,
) -> list[str]:
    """Re-resolve the newest allowed versions, test them, and write the lock.

    Args:
        repo: the project checkout (its ``pyproject.toml`` and ``constraints.txt``).
        python: the interpreter the new environment is made from.
        run_tests: run ``python -m pytest`` in the new environment before writing the lock.
        runner: ``subprocess.run`` (tests inject a fake).
        workdir: where the new environment goes (default: a new temporary directory).

    Returns:
        :func:`changes` between the old lock and the new one.

    Raises:
        LockError: the install or the tests failed; the lock is unchanged.
    """
    work = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="hantr-lock-"))
    venv = work / "venv"
    vpy = venv / "bin" / "python"

    def run(args: Sequence[str], what: str, **kw) -> subprocess.CompletedProcess:
        print(f"[lock] {what}: {' '.join(map(str, args))}", flush=True)
        proc = runner(list(map(str, args)), cwd=repo, **kw)
        if proc.returncode != 0:
            raise LockError(f"{what} failed (exit {proc.returncode}); the lock is unchanged, "
                            f"the environment is kept in {work}")  # fmt: skip
        return proc

    run([python, "-m", "venv", venv], "create a fresh environment")
    run([vpy, "-m", "pip", "install", "-q", f".[{','.join(EXTRAS)}]"], "install, unconstrained")
    frozen = run(
        [vpy, "-m", "pip", "freeze", "--exclude-editable"],
        "freeze",
        capture_output=True,
        text=True,
    ).stdout
    info = run(
        [vpy, "-c", "import platform; print(platform.python_version(), platform.machine())"],
        "platform",
        capture_output=True,
        text=True,
    ).stdout.split()
    text = render_lock(parse_freeze(frozen), f"CPython {info[0]}", f"Linux {info[1]}")
    problems = check(text, repo / "pyproject.toml")
    if problems:
        raise LockError("the resolved environment breaks pyproject: " + "; ".join(problems))
    if run_tests:
        run([vpy, "-m", "pytest", "-q"], "the test suite on the new versions")
    lock = repo / LOCK_FILE
    old = parse_lock(lock.read_text()) if lock.is_file() else {}
    _write_atomic(lock, text)
    return changes(old, parse_lock(text))


def main(argv: Sequence[str] | None = None) -> int:
    """``python tools/lock.py [--check | --no-test]``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="check the lock; change nothing")
    mode.add_argument("--no-test", action="store_true", help="refresh without running tests")
    args = parser.parse_args(argv)
    try:
        if args.check:
            problems = check((REPO / LOCK_FILE).read_text(), REPO / "pyproject.toml")
            for line in problems:
                print(f"error: {line}", file=sys.stderr)
            if not problems:
                print(f"{LOCK_FILE}: every dependency pinned within pyproject's ranges")
            return 1 if problems else 0
        moved = refresh(run_tests=not args.no_test)
    except (LockError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{LOCK_FILE} refreshed: " + ("; ".join(moved) if moved else "nothing moved"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
