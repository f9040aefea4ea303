"""Tests of deploy.priority: the control loop's niceness is raised, inherited and given back."""

from __future__ import annotations

import logging
import os
import threading

import pytest

from deploy import priority
from deploy.priority import CONTROL_NICENESS, raised_priority


def thread_niceness() -> int:
    return os.getpriority(os.PRIO_PROCESS, 0)


def may_raise_priority() -> bool:
    """Root, or an RLIMIT_NICE that allows CONTROL_NICENESS (``ulimit -e``)."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)
    return os.geteuid() == 0 or 20 - soft <= CONTROL_NICENESS


@pytest.mark.skipif(not may_raise_priority(), reason="needs root or ulimit -e 30")
def test_raised_priority_is_inherited_by_threads_and_given_back() -> None:
    outer = thread_niceness()
    seen: list[int] = []
    with raised_priority() as niceness:
        assert niceness == CONTROL_NICENESS == thread_niceness()
        # A thread started inside (the virtual bus, the simulation) inherits the niceness.
        t = threading.Thread(target=lambda: seen.append(thread_niceness()))
        t.start()
        t.join()
    assert seen == [CONTROL_NICENESS]
    assert thread_niceness() == outer


def test_a_refusal_warns_and_keeps_the_priority(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(which: int, who: int, value: int) -> None:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(priority.os, "setpriority", refuse)
    outer = thread_niceness()
    with caplog.at_level(logging.WARNING, logger="deploy.priority"), raised_priority() as n:
        assert n == outer == thread_niceness()
    assert "ulimit -e 30" in caplog.text


@pytest.mark.parametrize("bad", [-21, 20])
def test_niceness_outside_the_range_is_refused(bad: int) -> None:
    with pytest.raises(ValueError, match=r"-20\.\.19"), raised_priority(bad):
        pass
