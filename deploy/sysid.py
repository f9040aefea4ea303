"""``hantr-deploy --sysid``: a log worth fitting, recorded with the torso on a stand.

With the torso on a stand and the legs in the air, :class:`SysidController` moves one joint
group at a time (Coxa, Trochanter, Femur, Tibia; all six legs alike, so adjacent legs never close
in on each other) about the home pose: steps of several sizes, held long enough to settle, then
a linear chirp. The steps' errors saturate the servos (their duty and speed limits: voltage,
stall torque, no-load speed), their ends show the small-error law (compliance margin and slope,
punch, friction); the chirp sweeps the dynamics (damping, inertia, delay). ``python -m
training.sysid`` fits the log.

Every goal stays :data:`LIMIT_MARGIN` inside the safety limits it is given (the runtime's
filter, which clips and rate-limits every goal, comes after it), so no point of the routine,
and no fault that stops it part-way (the runtime then sits the robot down), commands a joint
outside them.

numpy and :mod:`hantr_rl.spec` only: this runs on the robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from hantr_rl import spec

from .controllers import ControlInput, home_pose
from .safety import SafetyLimits

LIMIT_MARGIN: Final = 0.05
"""How far inside the safety limits every goal of the routine stays [rad]."""


@dataclass(frozen=True)
class SysidProfile:
    """The routine's motions, one joint group after another.

    Attributes:
        groups: joint groups in the order moved (``spec.COXA`` ...).
        amplitude: largest excursion from home per joint group (Coxa, Trochanter, Femur,
            Tibia) [rad].
        steps: step targets as fractions of the amplitude, each held ``step_time``.
        step_time: how long each step is held [s].
        chirp_time: length of the chirp [s].
        chirp_start: its starting frequency [Hz].
        chirp_end: its final frequency [Hz].
        settle: rest at home before and after each group [s].
    """

    groups: tuple[int, ...] = (spec.COXA, spec.TROCHANTER, spec.FEMUR, spec.TIBIA)
    amplitude: tuple[float, float, float, float] = (0.35, 0.35, 0.45, 0.45)
    steps: tuple[float, ...] = (0.3, 1.0, -0.5, -1.0, 0.6, 0.0)
    step_time: float = 0.7
    chirp_time: float = 8.0
    chirp_start: float = 0.3
    chirp_end: float = 2.5
    settle: float = 0.5

    def __post_init__(self) -> None:
        """Validate; errors say what to fix."""
        if not self.groups or any(g not in range(spec.JOINTS_PER_LEG) for g in self.groups):
            raise ValueError(f"groups must be joint indices 0..3, got {self.groups}")
        if len(self.amplitude) != spec.JOINTS_PER_LEG or any(a < 0 for a in self.amplitude):
            raise ValueError(f"amplitude must be 4 values >= 0 [rad], got {self.amplitude}")
        if any(abs(s) > 1.0 for s in self.steps):
            raise ValueError(f"steps are fractions of the amplitude in [-1, 1], got {self.steps}")
        for name in ("step_time", "chirp_time", "settle"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 seconds")
        if not 0 < self.chirp_start <= self.chirp_end:
            raise ValueError("need 0 < chirp_start <= chirp_end [Hz]")

    @property
    def block(self) -> float:
        """Time one joint group takes [s]."""
        return 2.0 * self.settle + len(self.steps) * self.step_time + self.chirp_time

    @property
    def duration(self) -> float:
        """The whole routine [s]."""
        return len(self.groups) * self.block

    def offset(self, t: float) -> tuple[int | None, float]:
        """The group moving at ``t`` [s] from the start and its offset from home [rad]."""
        if not 0.0 <= t < self.duration:
            return None, 0.0
        k = int(t // self.block)
        group, tau = self.groups[k], t - k * self.block - self.settle
        amp = self.amplitude[group]
        n_steps = len(self.steps) * self.step_time
        if tau < 0.0:
            return group, 0.0
        if tau < n_steps:
            return group, amp * self.steps[min(int(tau // self.step_time), len(self.steps) - 1)]
        tau -= n_steps
        if tau < self.chirp_time:
            rate = (self.chirp_end - self.chirp_start) / max(self.chirp_time, 1e-9)
            phase = 2.0 * math.pi * (self.chirp_start * tau + 0.5 * rate * tau * tau)
            return group, amp * math.sin(phase)
        return group, 0.0


class SysidController:
    """Runs a :class:`SysidProfile` about the home pose, inside the safety limits.

    Args:
        profile: the motions.
        limits: the limits to stay :data:`LIMIT_MARGIN` inside (the runtime's).
        base: the pose moved about (24,) [rad]; default home.
    """

    name = "sysid"

    def __init__(
        self,
        profile: SysidProfile | None = None,
        limits: SafetyLimits | None = None,
        base: np.ndarray | None = None,
    ) -> None:
        self.profile = profile or SysidProfile()
        limits = limits or SafetyLimits()
        self._lower = limits.lower + LIMIT_MARGIN
        self._upper = limits.upper - LIMIT_MARGIN
        if np.any(self._lower > self._upper):
            raise ValueError("the safety limits are too narrow for the routine's margin")
        self._base = np.clip(home_pose() if base is None else np.asarray(base, float), *self.bounds)
        self._t0: float | None = None

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The goals' range (24,) each [rad]: the limits less the margin."""
        return self._lower, self._upper

    @property
    def home(self) -> np.ndarray:
        """The pose the routine moves about."""
        return self._base.copy()

    def reset(self, present_q: np.ndarray) -> None:
        """Start the routine at the next act."""
        self._t0 = None

    def goal(self, t: float) -> np.ndarray:
        """The goals ``t`` [s] into the routine (24,) [rad]; home before and after it."""
        group, offset = self.profile.offset(t)
        goal = self._base.copy()
        if group is not None:
            goal[[spec.servo_id(leg, group) for leg in range(spec.NUM_LEGS)]] += offset
        return np.clip(goal, self._lower, self._upper)

    def act(self, inp: ControlInput) -> np.ndarray:
        """The routine's goals at this cycle."""
        if self._t0 is None:
            self._t0 = inp.t
        return self.goal(inp.t - self._t0)
