"""The terrain curriculum of training: which ground each environment walks on, and when it changes.

The task's ``terrain="mixed"`` holds every kind of ground at every level (:mod:`envs.terrain`).
Each environment slot keeps one kind for the run, drawn in :attr:`TerrainCurriculum.proportions`
(legged_gym's terrain columns), and a level that follows how it walks (legged_gym's
``update_terrain_level``, with the criterion a blind hexapod has: its own speed tracking, since
a robot sent walking in any direction cannot be judged by distance from its start):

* an episode that ends by the time limit with a mean speed error of at most
  :attr:`~TerrainCurriculum.promote_speed_error` moves its slot one level up;
* one that ends by a fall, or a physics blow-up, or with a mean speed error above
  :attr:`~TerrainCurriculum.demote_speed_error`, one level down;
* a slot promoted beyond the top level goes to a uniformly drawn level, so that the hardest
  ground does not crowd out the rest (legged_gym does the same).

Level ``l`` of ``L`` has difficulty ``(l + 1) / L``: slopes, rises and rough amplitudes grow
linearly to the maxima. The rules are numpy functions of the slots' state; the CPU backend
(:class:`envs.batch_env.BatchLocomotion`) applies them between episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from envs.terrain import KINDS


@dataclass(frozen=True)
class TerrainCurriculum:
    """Levels of the ``mixed`` terrain and the rule that moves environments between them."""

    levels: int = 5
    """Levels of each kind of ground."""
    proportions: tuple[float, float, float, float] = (0.2, 0.3, 0.25, 0.25)
    """Shares of the environment slots on flat, rough, slope and steps ground (sum 1)."""
    max_slope: float = math.radians(15.0)
    """Inclination of the top slope level [rad]; rising towards +x."""
    max_step_height: float = 0.035
    """Rise of the top steps level [m] (the benchmark's steps rise 0.03 m)."""
    max_rough_amplitude: float = 0.04
    """Peak-to-peak height of the top rough level [m] (the benchmark's rough_high)."""
    start_level: int = 0
    """Slots start at a level drawn uniformly from 0 to this."""
    promote_speed_error: float = 0.08
    """Largest episode-mean speed error that moves a slot up [m/s]."""
    demote_speed_error: float = 0.15
    """Episode-mean speed error above which a slot moves down [m/s] (half of the fastest
    command: legged_gym demotes a robot that walked less than half its commanded distance)."""

    def __post_init__(self) -> None:
        """Validate on the host, with messages that say what to fix."""
        if not isinstance(self.levels, int) or self.levels < 1:
            raise ValueError(f"curriculum.levels must be an integer >= 1, got {self.levels!r}")
        p = np.asarray(self.proportions, float)
        if p.shape != (len(KINDS),) or np.any(p < 0) or not math.isclose(p.sum(), 1.0):
            raise ValueError(
                f"curriculum.proportions must be {len(KINDS)} non-negative shares of "
                f"{KINDS} summing to 1, got {self.proportions}"
            )
        if not 0.0 < self.max_slope < math.pi / 2:
            raise ValueError(f"curriculum.max_slope must be in (0, pi/2) rad, got {self.max_slope}")
        for name in ("max_step_height", "max_rough_amplitude"):
            if not getattr(self, name) > 0:
                value = getattr(self, name)
                raise ValueError(f"curriculum.{name} must be positive [m], got {value}")
        if not 0 <= self.start_level < self.levels:
            raise ValueError(
                f"curriculum.start_level must be in [0, levels - 1 = {self.levels - 1}], "
                f"got {self.start_level}"
            )
        if not 0 <= self.promote_speed_error <= self.demote_speed_error:
            raise ValueError(
                "curriculum needs 0 <= promote_speed_error <= demote_speed_error, got "
                f"{self.promote_speed_error}, {self.demote_speed_error}"
            )

    @property
    def difficulty(self) -> np.ndarray:
        """(levels,) difficulty of each level, ``(l + 1) / levels``."""
        return np.arange(1, self.levels + 1) / self.levels

    def model_options(self) -> dict[str, tuple[float, ...]]:
        """The ``mixed_*`` options of :class:`envs.hantr_model.ModelOptions` for these levels."""
        d = self.difficulty
        return {
            "mixed_slope_angles": tuple(float(v) for v in d * self.max_slope),
            "mixed_step_heights": tuple(float(v) for v in d * self.max_step_height),
            "mixed_rough_amplitudes": tuple(float(v) for v in d * self.max_rough_amplitude),
        }

    def assign_kinds(self, num_envs: int, rng: np.random.Generator) -> np.ndarray:
        """(num_envs,) kind index (into :data:`envs.terrain.KINDS`) of each slot.

        The proportions rounded to whole slots (largest remainders), in a random order.
        """
        share = np.asarray(self.proportions) * num_envs
        counts = np.floor(share).astype(int)
        short = num_envs - counts.sum()
        counts[np.argsort(counts - share, kind="stable")[:short]] += 1
        return rng.permutation(np.repeat(np.arange(len(KINDS)), counts))

    def start_levels(self, num_envs: int, rng: np.random.Generator) -> np.ndarray:
        """(num_envs,) first level of each slot."""
        return rng.integers(0, self.start_level + 1, num_envs)

    def next_levels(
        self,
        level: np.ndarray,
        timed_out: np.ndarray,
        speed_error: np.ndarray,
        redraw: np.ndarray,
    ) -> np.ndarray:
        """The levels after episodes that ended (the rule of this module's docstring).

        Args:
            level: (n,) levels of the slots whose episode ended.
            timed_out: (n,) bool, the episode ran to the time limit (no fall, no blow-up).
            speed_error: (n,) episode-mean speed error [m/s].
            redraw: (n,) levels uniform in ``[0, levels)``, taken by slots promoted past the top.
        """
        up = timed_out & (speed_error <= self.promote_speed_error)
        down = ~up & (~timed_out | (speed_error > self.demote_speed_error))
        new = level + up.astype(int) - down.astype(int)
        new = np.where(new >= self.levels, redraw, new)
        return np.clip(new, 0, self.levels - 1)
