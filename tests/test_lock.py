"""The lock of tested versions: the committed lock, the installed environment, and the refresh.

The committed ``constraints.txt`` must pin every dependency of every extra within
pyproject.toml's ranges, and the environment the suite runs in must be the locked one (the
README's commands and ``.ci/run`` install with ``-c constraints.txt``). The refresh is driven
through a fake ``subprocess.run``: which commands it runs, in which order, and that the lock
changes only once the tests have passed on the new versions.
"""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
from pathlib import Path

import pytest
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import lock  # noqa: E402


def test_committed_lock_pins_every_dependency_within_range():
    text = (REPO / lock.LOCK_FILE).read_text()
    assert lock.check(text, REPO / "pyproject.toml") == []
    pins = lock.parse_lock(text)
    assert pins["torch"] == "2.13.0"  # the CPU build pip finds here; any other is CUDA
    assert lock.PROJECT not in pins
    assert lock.main(["--check"]) == 0


def test_the_suite_runs_on_the_locked_versions():
    pins = lock.parse_lock((REPO / lock.LOCK_FILE).read_text())
    off = []
    for dist in importlib.metadata.distributions():
        name = canonicalize_name(dist.metadata["Name"])
        if name in pins and Version(dist.version).public != pins[name]:
            off.append(f"{name} {dist.version} (locked {pins[name]})")
    assert not off, (
        "installed versions differ from constraints.txt; reinstall with "
        f"`pip install -c constraints.txt -e '.[train,dev]'` or refresh the lock: {off}"
    )


def test_parse_lock_rejects_what_is_not_an_exact_pin():
    assert lock.parse_lock("# c\n\nNumPy==2.0.1\nrsl_rl_lib==5.5.2\n") == {
        "numpy": "2.0.1",
        "rsl-rl-lib": "5.5.2",
    }
    with pytest.raises(lock.LockError, match="line 1.*not an exact pin"):
        lock.parse_lock("numpy>=2\n")
    with pytest.raises(lock.LockError, match="line 2: NumPy is pinned twice"):
        lock.parse_lock("numpy==2.0\nNumPy==2.1\n")


def _pyproject(tmp_path: Path) -> Path:
    path = tmp_path / "pyproject.toml"
    path.write_text(
        '[project]\nname = "hantr-rl"\ndependencies = ["numpy>=1.26"]\n'
        '[project.optional-dependencies]\ntrain = ["torch==2.13.0", "rsl-rl-lib>=5.0,<6"]\n'
        'dev = ["pytest>=8"]\n'
    )
    return path


def test_check_names_missing_and_out_of_range_pins(tmp_path):
    pyproject = _pyproject(tmp_path)
    ok = "numpy==2.4.6\ntorch==2.13.0\nrsl-rl-lib==5.5.2\npytest==9.0.0\nsix==1.16.0\n"
    assert lock.check(ok, pyproject) == []
    bad = "numpy==1.20\ntorch==2.13.0\nrsl-rl-lib==6.1.0\n"
    problems = lock.check(bad, pyproject)
    assert any("numpy==1.20" in p and ">=1.26" in p for p in problems)
    assert any("rsl-rl-lib==6.1.0" in p for p in problems)
    assert any(p.startswith("pytest (pytest>=8) is not pinned") for p in problems)


def test_render_lock_drops_the_project_and_local_labels():
    text = lock.render_lock(
        {"torch": "2.13.0+cpu", "hantr-rl": "0.1.0", "Flask": "3.1.3", "absl-py": "2.5.1"},
        "CPython 3.11.7",
        "Linux x86_64",
    )
    assert lock.parse_lock(text) == {"absl-py": "2.5.1", "flask": "3.1.3", "torch": "2.13.0"}
    assert "CPython 3.11.7 (Linux x86_64)" in text


class FakePip:
    """``subprocess.run`` for :func:`lock.refresh`: records commands, freezes ``frozen``."""

    def __init__(self, frozen: str, tests_pass: bool = True) -> None:
        self.frozen, self.tests_pass = frozen, tests_pass
        self.calls: list[list[str]] = []

    def __call__(self, args, cwd=None, **kw):
        self.calls.append(args)
        out, rc = "", 0
        if args[1:3] == ["-m", "pip"] and args[3] == "freeze":
            out = self.frozen
        elif args[1] == "-c":
            out = "3.11.7 x86_64\n"
        elif args[1:3] == ["-m", "pytest"]:
            rc = 0 if self.tests_pass else 1
        return subprocess.CompletedProcess(args, rc, stdout=out, stderr="")


def _repo(tmp_path: Path, old_lock: str) -> Path:
    repo = tmp_path / "repo"
    repo.mkdir()
    _pyproject(repo)
    (repo / lock.LOCK_FILE).write_text(old_lock)
    return repo


FROZEN = "numpy==2.4.6\ntorch==2.13.0+cpu\nrsl-rl-lib==5.5.2\npytest==9.0.0\n-e git+x#egg=y\n"


def test_refresh_installs_unconstrained_tests_then_writes_the_lock(tmp_path):
    repo = _repo(tmp_path, "numpy==2.4.5\ntorch==2.13.0\nrsl-rl-lib==5.5.1\npytest==9.0.0\n")
    fake = FakePip(FROZEN)
    moved = lock.refresh(repo, python="python3", runner=fake, workdir=tmp_path / "w")
    assert moved == ["numpy: 2.4.5 -> 2.4.6", "rsl-rl-lib: 5.5.1 -> 5.5.2"]
    steps = [c[1:4] for c in fake.calls]
    assert steps[0] == ["-m", "venv", str(tmp_path / "w" / "venv")]
    install = fake.calls[1]
    assert install[-1] == ".[train,dev,onnx]" and "-c" not in install  # newest allowed
    assert fake.calls[-1][1:3] == ["-m", "pytest"]  # the suite, on the new versions
    pins = lock.parse_lock((repo / lock.LOCK_FILE).read_text())
    assert pins == {"numpy": "2.4.6", "torch": "2.13.0", "rsl-rl-lib": "5.5.2", "pytest": "9.0.0"}


def test_refresh_with_failing_tests_leaves_the_lock(tmp_path):
    old = "numpy==2.4.5\ntorch==2.13.0\nrsl-rl-lib==5.5.1\npytest==9.0.0\n"
    repo = _repo(tmp_path, old)
    with pytest.raises(lock.LockError, match="test suite.*failed.*lock is unchanged"):
        lock.refresh(repo, runner=FakePip(FROZEN, tests_pass=False), workdir=tmp_path / "w")
    assert (repo / lock.LOCK_FILE).read_text() == old
    assert {p.name for p in repo.iterdir()} == {"pyproject.toml", lock.LOCK_FILE}  # no leftovers


def test_refresh_refuses_a_resolution_outside_pyproject(tmp_path):
    repo = _repo(tmp_path, "")
    frozen = "numpy==2.4.6\ntorch==2.14.1\nrsl-rl-lib==5.5.2\npytest==9.0.0\n"
    with pytest.raises(lock.LockError, match=r"torch==2.14.1.*outside"):
        lock.refresh(repo, runner=FakePip(frozen), workdir=tmp_path / "w")
    assert (repo / lock.LOCK_FILE).read_text() == ""
