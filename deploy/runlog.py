"""The runtime's CSV logs read back: the inverse of :mod:`deploy.csvlog`, validated.

:func:`read_log` turns a ``hantr-deploy --log`` file into a :class:`RunLog` of arrays (SI units:
seconds, radians, volts) and refuses, with a :class:`LogError` that says what is wrong and what
to do, a file that cannot be replayed faithfully: missing columns, non-numeric values, time that
does not increase, another robot's servos (IDs other than HAntR's 0..23), too few rows. The
servo identification (``python -m training.sysid``) replays these logs in the simulator; its
own check that a log moves enough to identify anything is :func:`check_motion`.

Standard library and numpy only: it runs wherever the logs are, the robot included.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from hantr_rl import spec

from .csvlog import LOG_COLUMNS

TIMING_COLUMNS: Final = ("t", "cycle_s", "compute_s", "bus_s", "fresh")
"""Numeric per-cycle columns the replay needs besides the goals and present positions."""
MIN_ROWS: Final = 10
"""Fewest control cycles a log must hold to be replayed."""
_SERVO_COLUMN: Final = re.compile(r"^(goal|present)_(\d+)$")


class LogError(ValueError):
    """A log cannot be used; the message names the file, what is wrong and what to do."""


@dataclass(frozen=True)
class RunLog:
    """One ``hantr-deploy`` CSV log as arrays; N rows, one a control cycle, servo ID order.

    Attributes:
        path: where it was read from.
        t: cycle start on the runtime's monotonic clock (N,) [s], strictly increasing.
        cycle_s: the cycle's own duration, read to the end of its write (N,) [s].
        compute_s: controller and safety filter time (N,) [s].
        bus_s: time on the bus (N,) [s].
        fresh: servos that answered this cycle's read (N,) int.
        phase: ``startup``, ``home``, ``run``, ``sit``... (N,) str.
        action: what the cycle did: ``run``, ``hold``... (N,) str.
        goal: the goal written this cycle, after the safety filter (N, 24) [rad].
        present: the positions read at the cycle's start (N, 24) [rad]; NaN where not read.
        voltage_min: lowest supply voltage the servos reported (N,) [V]; NaN where unknown.
    """

    path: str
    t: np.ndarray
    cycle_s: np.ndarray
    compute_s: np.ndarray
    bus_s: np.ndarray
    fresh: np.ndarray
    phase: np.ndarray
    action: np.ndarray
    goal: np.ndarray
    present: np.ndarray
    voltage_min: np.ndarray

    @property
    def rows(self) -> int:
        """Number of control cycles."""
        return int(self.t.size)

    @property
    def duration(self) -> float:
        """From the first cycle's start to the last's [s]."""
        return float(self.t[-1] - self.t[0])

    @property
    def period(self) -> float:
        """The median interval between cycle starts [s]."""
        return float(np.median(np.diff(self.t)))


def _number(path: str, line: int, column: str, text: str, *, blank_ok: bool) -> float:
    if text == "" and blank_ok:
        return float("nan")
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value):
        raise LogError(
            f"{path}, line {line}: column {column!r} holds {text!r}, not a finite number: the"
            " file is damaged or was edited; record it again with hantr-deploy --log"
        )
    return value


def _check_header(path: str, header: list[str]) -> None:
    servo_ids = {int(m.group(2)) for c in header if (m := _SERVO_COLUMN.match(c))}
    expected = set(spec.SERVO_IDS)
    if servo_ids and servo_ids != expected:
        extra, absent = sorted(servo_ids - expected), sorted(expected - servo_ids)
        raise LogError(
            f"{path}: this log is of another robot: it has goal/present columns for"
            f" {len(servo_ids)} servos (IDs {min(servo_ids)}..{max(servo_ids)}"
            + (f", beyond HAntR's: {extra}" if extra else "")
            + (f", without {absent}" if absent else "")
            + f"); HAntR has {spec.NUM_JOINTS} servos with IDs 0..{spec.NUM_JOINTS - 1}"
        )
    needed = [c for c in LOG_COLUMNS if c not in ("note",) and not c.startswith("temp_")]
    missing = [c for c in needed if c not in header]
    if missing:
        more = f" and {len(missing) - 8} more" if len(missing) > 8 else ""
        shown = ", ".join(missing[:8]) + more
        raise LogError(
            f"{path}: missing columns {shown}: a servo identification needs hantr-deploy's CSV"
            " log (hantr-deploy --log FILE writes t, phase, cycle, cycle_s, compute_s, bus_s,"
            " fresh, goal_0..23, present_0..23, voltage_min)"
        )


def read_log(path: str | Path) -> RunLog:
    """Read and validate one ``hantr-deploy --log`` file.

    Raises:
        LogError: the file is missing, empty, lacks columns, has non-numeric values, time that
            does not strictly increase, another robot's servos, or fewer than
            :data:`MIN_ROWS` rows.
    """
    name = str(path)
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None:
                raise LogError(f"{name}: the file is empty; record a log with hantr-deploy --log")
            _check_header(name, header)
            col = {c: k for k, c in enumerate(header)}
            body = [r for r in reader if r]
    except OSError as exc:
        raise LogError(f"{name}: cannot read the log ({exc})") from exc
    if len(body) < MIN_ROWS:
        raise LogError(
            f"{name}: {len(body)} control cycles; at least {MIN_ROWS} are needed (a run of a few"
            " seconds at 50 Hz has hundreds)"
        )
    width = len(header)
    short = [k + 2 for k, r in enumerate(body) if len(r) < width]
    if short:
        raise LogError(
            f"{name}, line {short[0]}: {len(body[short[0] - 2])} of {width} fields: the line is"
            " cut short (the file was truncated mid-line or edited)"
        )

    def numbers(column: str, *, blank_ok: bool = False) -> np.ndarray:
        k = col[column]
        return np.array(
            [_number(name, i + 2, column, r[k], blank_ok=blank_ok) for i, r in enumerate(body)]
        )

    t = numbers("t")
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        k = int(bad[0])
        raise LogError(
            f"{name}, line {k + 3}: time goes from {t[k]:.4f} s to {t[k + 1]:.4f} s ({bad.size}"
            " places where t does not increase): the file joins several runs or the clock"
            " jumped; split it into one file per run"
        )
    goal = np.column_stack([numbers(f"goal_{i}") for i in spec.SERVO_IDS])
    present = np.column_stack([numbers(f"present_{i}", blank_ok=True) for i in spec.SERVO_IDS])
    return RunLog(
        path=name,
        t=t,
        cycle_s=numbers("cycle_s"),
        compute_s=numbers("compute_s"),
        bus_s=numbers("bus_s"),
        fresh=numbers("fresh").astype(int),
        phase=np.array([r[col["phase"]] for r in body]),
        action=np.array([r[col["action"]] for r in body]),
        goal=goal,
        present=present,
        voltage_min=numbers("voltage_min", blank_ok=True),
    )


def check_motion(log: RunLog, *, min_span: float, min_moving: float) -> None:
    """Refuse a log whose goals hardly move: nothing can be identified from it.

    Args:
        log: the log.
        min_span: smallest range of goals [rad] a joint group must cover on some servo.
        min_moving: smallest share of cycles in which some goal changes [-].

    Raises:
        LogError: naming the joint groups that do not move enough and what to record instead.
    """
    span = np.nanmax(log.goal, axis=0) - np.nanmin(log.goal, axis=0)  # (24,)
    per_group = span.reshape(spec.NUM_LEGS, spec.JOINTS_PER_LEG).max(axis=0)
    moving = float(np.mean(np.any(np.abs(np.diff(log.goal, axis=0)) > 1e-9, axis=1)))
    still = [spec.JOINT_NAMES[j] for j in range(spec.JOINTS_PER_LEG) if per_group[j] < min_span]
    if len(still) == spec.JOINTS_PER_LEG or moving < min_moving:
        raise LogError(
            f"{log.path}: too little motion to identify the servos (joints that hardly move:"
            f" {', '.join(still) or 'none'}): the goals change in"
            f" {moving:.0%} of the cycles (at least {min_moving:.0%} needed) and span at most"
            f" {np.degrees(per_group.max()):.1f} deg (at least {np.degrees(min_span):.1f} deg"
            " needed); record hantr-deploy --sysid (torso on a stand) or a walk"
        )
