"""The control loop's scheduling priority: ask the OS for it, and give it back.

A 50 Hz loop on one serial bus misses its deadlines when other work takes the CPU: training
next to it, a logger, a second test worker. On Linux a thread's *niceness* sets its share of a
contended CPU (the CFS weight of -10 is about nine times that of 0), and a thread started later
inherits the niceness of the thread that starts it. So the runtime raises the priority of its
main thread before it starts any other thread (a virtual bus, a simulation), and everything the
loop depends on runs at that priority.

Raising priority needs ``CAP_SYS_NICE`` (root) or an ``RLIMIT_NICE`` that allows it (``ulimit
-e``; ``/etc/security/limits.conf``: ``<user> - nice -10``). Without either, the loop runs at
its normal priority and :func:`raised_priority` warns; it never fails the run, because a
robot that walks at normal priority on an idle computer is better than one that does not start.

numpy-free and stdlib-only, like the rest of :mod:`deploy`.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from typing import Final

log = logging.getLogger(__name__)

CONTROL_NICENESS: Final = -10
"""Niceness the control loop asks for: nine times the CPU share of a niceness-0 thread under
contention, well short of real-time scheduling (a busy SCHED_FIFO thread can lock a core)."""


def _current() -> int:
    # PRIO_PROCESS with who=0 is the calling thread on Linux (each thread is a task).
    return os.getpriority(os.PRIO_PROCESS, 0)


@contextlib.contextmanager
def raised_priority(niceness: int = CONTROL_NICENESS) -> Iterator[int]:
    """Run the block, and threads it starts, at ``niceness`` where the OS allows it.

    Args:
        niceness: the niceness to ask for, -20 (highest priority) to 19.

    Yields:
        The niceness the calling thread has inside the block: ``niceness``, or the old value
        when the OS refused (a warning says what to change).

    Raises:
        ValueError: ``niceness`` is outside -20..19.
    """
    if not -20 <= niceness <= 19:
        raise ValueError(f"niceness must be in -20..19 (-20 is the highest), got {niceness}")
    if not hasattr(os, "setpriority"):  # not a POSIX system: nothing to ask for
        yield 0
        return
    before = _current()
    try:
        os.setpriority(os.PRIO_PROCESS, 0, niceness)
    except PermissionError:
        log.warning(
            "running at niceness %d: raising it to %d needs root, CAP_SYS_NICE or "
            "'ulimit -e %d'; the loop may miss deadlines when the CPU is busy",
            before,
            niceness,
            20 - niceness,
        )
        yield before
        return
    try:
        yield _current()
    finally:
        # Back to where it was; lowering one's own priority is always allowed.
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, 0, before)
