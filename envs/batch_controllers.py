"""The simulator's batched controllers: the thesis's gaits and exported policies.

The benchmark (:mod:`experiments.compare`) and the live viewer (:mod:`envs.play`) run them. A
:class:`Controller` drives every environment of a :class:`envs.batch_env.BatchLocomotion`
at once: it may derive the task it needs from a base configuration (:meth:`Controller.config`),
say why it cannot walk a speed (:meth:`Controller.cannot_walk`), and maps observations to
actions (:meth:`Controller.act`), with the strike detector's decisions for the gaits. Here:

- :class:`GaitController`: the thesis's seamless tripod gait
  (:class:`envs.gait_policy.GaitPolicy`) in one of :data:`GAIT_MODES`, on its own bus schedule
  if it has one (:data:`GAIT_LOOPS`), with fixed, learned-threshold or learned-detector strikes;
- :class:`LearnedController`: an exported bundle, evaluated by the runtime's own loader and
  network (:func:`envs.contract_task.policy_action`);
- :class:`ZeroResidualController`: a residual bundle's gait alone.

:data:`TERRAINS` are the benchmark's named grounds. The robot's own controllers are
:mod:`deploy.controllers`; these are their batched, simulated counterparts.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from envs.batch_env import BatchLocomotion
from envs.contract_task import check_contract, policy_action, task_config
from envs.gait_policy import GaitPolicy
from envs.locomotion import LocomotionConfig
from hantr_rl import gait, spec
from hantr_rl.gait import GaitParams

TERRAINS: dict[str, dict[str, Any]] = {
    "flat": {"terrain": "flat"},
    "rough_low": {"terrain": "rough", "rough_amplitude": 0.02},
    "rough_high": {"terrain": "rough", "rough_amplitude": 0.04},
    "slope": {"terrain": "slope", "slope_angle": math.radians(10.0)},
    "steps": {"terrain": "steps"},
}
"""Terrain presets: keyword overrides of :class:`envs.locomotion.LocomotionConfig`."""

GAIT_MODES = {"tripod": "adaptive", "tripod_thesis": "adaptive", "non_adaptive": "non_adaptive"}
"""Benchmark controller name -> :class:`hantr_rl.gait.GaitParams` mode."""
GAIT_LOOPS = {"tripod_thesis": "thesis"}
"""Gait controllers that run another bus schedule (:mod:`deploy.schedule`) than the
environment's, at that schedule's own period; the others run the environment's."""
LOOP_PERIODS = {"thesis": spec.CONTROL_PERIOD}
"""Control period of each schedule in :data:`GAIT_LOOPS` [s]."""


def gait_params(name: str, speed: float, control_period: float, bus_schedule: str) -> GaitParams:
    """The gait of controller ``name`` at body ``speed`` [m/s] on a loop.

    Its strike thresholds follow the table made for ``bus_schedule``
    (:attr:`hantr_rl.gait.GaitParams.strike_table`). Raises ``ValueError`` (saying why) where
    the gait cannot walk that speed on that loop.
    """
    return GaitParams.for_body_speed(
        speed, mode=GAIT_MODES[name], control_period=control_period, strike_table=bus_schedule
    )


@dataclass
class StepOut:
    """What a controller did at one step: actions (N, A) and, for gaits, detector outputs."""

    action: np.ndarray
    detected: np.ndarray | None = None
    swinging: np.ndarray | None = None


class Controller:
    """A batched controller of one benchmark run; subclasses set :attr:`name`."""

    name = ""

    def config(self, base: LocomotionConfig) -> LocomotionConfig:
        """The task configuration this controller needs, derived from ``base``."""
        return base

    def cannot_walk(self, base: LocomotionConfig, speed: float) -> str | None:
        """Why the controller cannot be run at ``speed`` [m/s] on ``base``; ``None`` if it can."""
        return None

    def start(self, env: BatchLocomotion, speeds: np.ndarray) -> None:
        """Begin a rollout on ``env`` (already reset), commanded speeds (N,) [m/s] along +x."""

    def act(self, obs: dict[str, np.ndarray]) -> StepOut:
        """Actions for the current observations."""
        raise NotImplementedError

    def restart(self, done: np.ndarray) -> None:
        """Environments ``done`` (N,) were reset."""


class GaitController(Controller):
    """The thesis's tripod gait (:class:`envs.gait_policy.GaitPolicy`) in one of its modes.

    Args:
        name: a :data:`GAIT_MODES` name.
        threshold_model: adaptive strike thresholds (:class:`hantr_rl.thresholds.ThresholdModel`)
            instead of Table 6's, evaluated in numpy each period as the runtime would.
        detector: a learned strike detector (:class:`hantr_rl.strike_detector.StrikeDetector`)
            that decides the strikes instead, through the runtime's
            :class:`hantr_rl.strike_detector.DetectorRunner`.
    """

    def __init__(self, name: str, threshold_model: Any = None, detector: Any = None) -> None:
        self.name = name
        learned = threshold_model is not None or detector is not None
        self.mode = GAIT_MODES["tripod" if learned else name]
        self.threshold_model = threshold_model
        self.detector = detector
        self.runner: Any = None
        self.policy: GaitPolicy | None = None
        self.state: Any = None
        self.previous: np.ndarray | None = None

    def config(self, base: LocomotionConfig) -> LocomotionConfig:
        """The gait sends absolute servo goals, on its own loop if it has one."""
        loop = GAIT_LOOPS.get(self.name)
        cfg = dataclasses.replace(base, action_mode="joint_absolute")
        if loop is None:
            return cfg
        return dataclasses.replace(cfg, bus_schedule=loop, ctrl_dt=LOOP_PERIODS[loop])

    def _params(self, cfg: LocomotionConfig, speed: float) -> GaitParams:
        learned = self.threshold_model is not None or self.detector is not None
        return gait_params("tripod" if learned else self.name, speed, cfg.ctrl_dt, cfg.bus_schedule)

    def cannot_walk(self, base: LocomotionConfig, speed: float) -> str | None:
        """The gait's own check: e.g. one period's step must stay below its lift."""
        try:
            self._params(self.config(base), speed)
        except ValueError as exc:
            return str(exc)
        return None

    def start(self, env: BatchLocomotion, speeds: np.ndarray) -> None:
        """A fresh gait state per environment, the foottip speed from its commanded speed."""
        cfg = env.task.config
        dt = cfg.ctrl_dt
        params = [self._params(cfg, float(v)) for v in speeds]
        self.policy = GaitPolicy(env.task, params, env.num_envs)
        self.state = self.policy.init_state()
        self.foottip_speeds = np.array([p.foottip_speed for p in params])
        self.dt = dt
        self.previous = None
        self.fresh = np.ones(env.num_envs, bool)
        if self.detector is not None:
            from hantr_rl.strike_detector import DetectorRunner

            self.runner = DetectorRunner(self.detector, (env.num_envs,))

    def _thresholds(self, obs_state: np.ndarray) -> np.ndarray | None:
        """Per-leg thresholds of the model (N, 6) [ticks], or ``None`` for Table 6."""
        if self.threshold_model is None:
            return None
        from hantr_rl import thresholds

        present, _ = self.policy.decode_ticks(np.asarray(obs_state, np.float64), np)
        previous = present if self.previous is None else self.previous
        previous = np.where(self.fresh[:, None], present, previous)  # no reading before a reset
        self.previous, self.fresh = present, np.zeros_like(self.fresh)
        feats = thresholds.leg_features(
            self.foottip_speeds,
            present,
            previous,
            self.dt,
            np.asarray(gait.target_heights(self.policy.arrays, self.state)),
        )
        return self.threshold_model.threshold(feats)

    def act(self, obs: dict[str, np.ndarray]) -> StepOut:
        """One gait step for every environment."""
        thr = self._thresholds(obs["state"])
        fired = None
        if self.runner is not None:
            present, goal = self.policy.decode_ticks(np.asarray(obs["state"], np.float64), np)
            heights = np.asarray(gait.target_heights(self.policy.arrays, self.state))
            fired = self.runner.step(present, goal, self.foottip_speeds, heights)
        action, self.state, info = self.policy.act(obs["state"], self.state, None, thr, fired)
        if self.mode != "adaptive":  # no detector: its strike metrics are n/a, not zeros
            return StepOut(action)
        return StepOut(action, info["strike"].astype(bool), info["swinging"].astype(bool))

    def restart(self, done: np.ndarray) -> None:
        """Restart the gait of reset environments."""
        self.state = self.policy.reset_where(self.state, done)
        self.fresh = self.fresh | done
        if self.runner is not None:
            self.runner.reset(done)


class LearnedController(Controller):
    """An exported policy bundle, evaluated by the runtime's own loader and network.

    Args:
        bundle_dir: the bundle directory (``contract.json``, ``policy.npz``).
    """

    name = "learned"

    def __init__(self, bundle_dir: str | Path) -> None:
        from deploy.bundle import load_bundle

        self.bundle = load_bundle(bundle_dir, backend="numpy")
        self.contract = self.bundle.contract

    def config(self, base: LocomotionConfig) -> LocomotionConfig:
        """The task as the contract describes it (:func:`envs.contract_task.task_config`)."""
        return task_config(base, self.contract)

    def start(self, env: BatchLocomotion, speeds: np.ndarray) -> None:
        """Check that the simulated task matches the contract the policy was exported with."""
        check_contract(self.contract, env.task)

    def act(self, obs: dict[str, np.ndarray]) -> StepOut:
        """The policy's mean action, clipped as the contract says."""
        return StepOut(policy_action(self.bundle, obs["state"]))


class ZeroResidualController(LearnedController):
    """The gait under a ``residual`` policy, alone: the same task with zero residuals.

    It separates what the policy learned from what its gait's parameters give: a fixed-threshold
    tripod gait too, with the bundle's stride, lift and descent.
    """

    name = "learned_gait"

    def act(self, obs: dict[str, np.ndarray]) -> StepOut:
        """Zero residuals: the gait's own targets."""
        n = obs["state"].shape[0]
        return StepOut(np.zeros((n, self.contract.action_size), np.float32))
