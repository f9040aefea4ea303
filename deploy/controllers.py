"""The controllers: what turns servo feedback into 24 joint goals each cycle, all in one place.

A controller (the :class:`Controller` protocol) has a ``home`` pose to stand up to, ``reset``
from the present joint angles, and ``act`` on a :class:`ControlInput`, returning joint goals
(24,) [rad] in servo ID order that :class:`deploy.runtime.Runtime` passes through its safety
filter. Here:

- :class:`HoldPose`: one pose (``--pose home|sit``), :func:`home_pose` or :func:`sit_pose`;
- :class:`SwayController`: home plus a sinusoid, a smooth motion for tests and bench checks;
- :class:`TripodGaitController`: the thesis's tripod gait with strike detection
  (:mod:`hantr_rl.gait_np`), with fixed or learned strike thresholds;
- :class:`PolicyController`: an exported policy (:mod:`deploy.bundle`); its observation
  (:class:`ObservationBuilder`) and its action's decoding are the sim-to-real contract's
  (:mod:`hantr_rl.contract`), the same code the simulator runs.

numpy and :mod:`hantr_rl` (spec, poses, contract, kinematics_np, gait_np) only: this runs on the
robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hantr_rl import contract as sim2real
from hantr_rl import kinematics_np, poses, spec

from .bundle import Bundle, BundleError
from .feedback import Reading


# --------------------------------------------------------------------------------------------
# Poses
# --------------------------------------------------------------------------------------------
def home_pose() -> np.ndarray:
    """The home pose (24,) [rad]: ``spec.HOME_JOINT_ANGLES``, the MJCF ``home`` keyframe."""
    return np.array(spec.HOME_JOINT_ANGLES, dtype=float)


def sit_pose(sole_height: float = -spec.MOUNT_HEIGHT) -> np.ndarray:
    """The sit pose (24,) [rad]: torso down, feet tucked out in their Femur-Tibia planes.

    Each foot's sole is placed ``sole_height`` [m] in R0 (default: as far below the torso
    origin as J0 is above it, above the torso's underside, so the torso rests on the ground),
    radially below its leg (q0 = 0, orientation straight down), at the smallest radius at which
    every joint stays :data:`hantr_rl.poses.SIT_LIMIT_CLEARANCE` inside the cable-safe limits.

    Raises:
        ValueError: no such radius exists for ``sole_height``.
    """
    q = poses.sit_leg_angles(sole_height)
    if q is None:
        raise ValueError(f"no sit pose keeps the joints inside their limits at {sole_height} m")
    return np.tile(q, spec.NUM_LEGS)


# --------------------------------------------------------------------------------------------
# Controllers
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ControlInput:
    """What a controller sees each cycle.

    Attributes:
        t: monotonic time [s].
        period: the control period [s].
        reading: the servos' feedback.
        goal_ticks: the goals sent last cycle [ticks] (24,) int64, after the safety filter.
        command: velocity command (vx [m/s], vy [m/s], yaw rate [rad/s]) in the torso frame.
    """

    t: float
    period: float
    reading: Reading
    goal_ticks: np.ndarray
    command: np.ndarray


@runtime_checkable
class Controller(Protocol):
    """Anything that turns servo feedback into joint goals.

    ``home`` is the pose to stand up to before the first :meth:`act` (24,) [rad]; ``reset``
    starts an episode from the present joint angles; ``act`` returns joint goals (24,) [rad]
    in servo ID order, which the runtime passes through its safety filter. A controller with
    ``rate_limited = False`` (the thesis's gaits) is spared the filter's rate limit, never its
    joint limits; the runtime reads ``getattr(controller, "rate_limited", True)``.
    """

    name: str

    @property
    def home(self) -> np.ndarray:
        """Pose to ramp to before the first :meth:`act` (24,) [rad]."""
        ...

    def reset(self, present_q: np.ndarray) -> None:
        """Start from ``present_q`` (24,) [rad]."""
        ...

    def act(self, inp: ControlInput) -> np.ndarray:
        """Joint goals (24,) [rad]."""
        ...


class HoldPose:
    """Holds one pose (``--pose home|sit``, and the simplest test controller).

    Args:
        pose: joint angles (24,) [rad]; default home.
        name: for logs.
    """

    def __init__(self, pose: np.ndarray | None = None, name: str = "hold") -> None:
        self._pose = home_pose() if pose is None else np.asarray(pose, dtype=float).copy()
        if self._pose.shape != (spec.NUM_JOINTS,):
            raise ValueError(f"pose must have shape ({spec.NUM_JOINTS},), got {self._pose.shape}")
        self.name = name

    @property
    def home(self) -> np.ndarray:
        """The held pose."""
        return self._pose.copy()

    def reset(self, present_q: np.ndarray) -> None:
        """Nothing to reset."""

    def act(self, inp: ControlInput) -> np.ndarray:
        """The held pose."""
        return self._pose.copy()


class SwayController:
    """Home plus a sinusoid on chosen joints: a smooth motion for tests and bench checks.

    Args:
        amplitude: joint amplitude [rad], scalar, (4,) per joint or (24,) per servo.
        frequency: [Hz].
        base: pose to sway about (24,) [rad]; default home.
    """

    name = "sway"

    def __init__(
        self,
        amplitude: float | np.ndarray = 0.2,
        frequency: float = 0.5,
        base: np.ndarray | None = None,
    ) -> None:
        a = np.asarray(amplitude, dtype=float)
        self._amp = np.tile(a, spec.NUM_LEGS) if a.shape == (spec.JOINTS_PER_LEG,) else a
        self._freq = frequency
        self._base = home_pose() if base is None else np.asarray(base, dtype=float)
        self._t0: float | None = None

    @property
    def home(self) -> np.ndarray:
        """The pose swayed about."""
        return self._base.copy()

    def reset(self, present_q: np.ndarray) -> None:
        """Restart the sinusoid's clock at the next act."""
        self._t0 = None

    def act(self, inp: ControlInput) -> np.ndarray:
        """``base + amplitude * sin(2 pi f t)``."""
        if self._t0 is None:
            self._t0 = inp.t
        return self._base + self._amp * math.sin(2.0 * math.pi * self._freq * (inp.t - self._t0))


class TripodGaitController:
    """The thesis's seamless tripod gait with strike detection (thesis 4.2.2).

    An adapter of :mod:`hantr_rl.gait_np` (numpy, no jax). ``home`` is the gait's first goal,
    the feet on their nominal footprints.

    Args:
        params: gait parameters (a ``hantr_rl.gait_np.GaitParams``); default: travel along R0
            x at the runtime's period.
        threshold_model: learned strike thresholds (a ``hantr_rl.thresholds.ThresholdModel``,
            e.g. loaded from ``threshold_model.npz``) evaluated every cycle from the readings;
            ``None`` for the fixed thresholds of ``params.strike_table`` (Table 6, or the table
            made for the runtime's loop).
        detector: a learned strike detector (a ``hantr_rl.strike_detector.StrikeDetector``,
            e.g. loaded from ``strike_detector.npz``) that decides the strikes instead of any
            threshold; ``None`` for none.
    """

    name = "tripod"
    rate_limited = False
    """The thesis's gait runs as the thesis ran it, without the safety filter's rate limit: its
    goals jump by up to 0.6 rad a cycle (a support triplet levelled at a stride switch, a leg
    frozen at its strike), and the rate limit, capping them at the AX-12A's no-load speed, hid
    most of the regulating error that its strike detection reads (Table 6 at 0.5 m/s detected
    no strike in the simulator with it, 24 without). The joint limits still apply."""

    def __init__(
        self, params: Any = None, threshold_model: Any = None, detector: Any = None
    ) -> None:
        from hantr_rl import gait_np  # Imported here: the runtime also runs without the gait.
        from hantr_rl.strike_detector import DetectorRunner

        if threshold_model is not None and detector is not None:
            raise ValueError("give a threshold model or a strike detector, not both")

        self._gait = gait_np
        self.params = params if params is not None else gait_np.GaitParams()
        self._arrays = gait_np.arrays(self.params)
        self._state = gait_np.init_state(self._arrays)
        self.threshold_model = threshold_model
        self._detector = None if detector is None else DetectorRunner(detector)
        self._previous: np.ndarray | None = None
        self.last_info: dict[str, Any] = {}

    @property
    def home(self) -> np.ndarray:
        """The gait's initial joint goals (24,) [rad]."""
        return np.array(self._gait.init_state(self._arrays).q_goal, dtype=float)

    def reset(self, present_q: np.ndarray) -> None:
        """Start the first stride from the nominal footprints."""
        self._state = self._gait.init_state(self._arrays)
        self._previous = None
        if self._detector is not None:
            self._detector.reset()

    def _thresholds(self, present_ticks: np.ndarray, period: float) -> np.ndarray | None:
        if self.threshold_model is None:
            return None
        from hantr_rl import thresholds

        previous = present_ticks if self._previous is None else self._previous
        self._previous = np.array(present_ticks, dtype=float)
        feats = thresholds.leg_features(
            self.params.foottip_speed,
            present_ticks,
            previous,
            period,
            np.asarray(self._gait.target_heights(self._arrays, self._state)),
        )
        return self.threshold_model.threshold(feats)

    def act(self, inp: ControlInput) -> np.ndarray:
        """One gait period from the present and last goal ticks."""
        present = inp.reading.present_ticks
        thr = self._thresholds(present, inp.period)
        fired = None
        if self._detector is not None:
            fired = self._detector.step(
                present,
                inp.goal_ticks,
                self.params.foottip_speed,
                self._gait.target_heights(self._arrays, self._state),
            )
        self._state, q_goal, self.last_info = self._gait.step(
            self._arrays, self._state, present, inp.goal_ticks, thr, fired
        )
        return np.asarray(q_goal, dtype=float)


# --------------------------------------------------------------------------------------------
# An exported policy
# --------------------------------------------------------------------------------------------
class ImuSource(Protocol):
    """Where gyro and gravity come from on a robot with an IMU (:class:`deploy.imu.Mti`)."""

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Torso angular velocity (3,) [rad/s] and unit gravity direction (3,), torso frame."""
        ...


class ObservationBuilder:
    """The actor observation from bus readings, encoded by the contract as in the simulator.

    Keeps the phase clock, advanced one period before each observation (as the environment's
    ``observe`` advances it), and reads the IMU for the gyro and gravity segments.

    Args:
        contract: the bundle's contract.
        imu: the IMU source, required when the contract has gyro or gravity segments.

    Raises:
        BundleError: the contract needs an IMU and none is given.
    """

    def __init__(self, contract: sim2real.Contract, imu: ImuSource | None = None) -> None:
        if contract.needs_imu and imu is None:
            raise BundleError(
                "the policy observes the IMU (gyro/gravity segments: trained with use_imu) but no"
                " IMU is given: run hantr-deploy with --imu PORT (the MTi-30's serial device),"
                " or export a policy trained with use_imu=False"
            )
        self.contract = contract
        self.imu = imu
        self.phase = 0.0
        self.out = np.zeros(contract.observation_size, dtype=np.float32)
        """The last observation (N,) float32."""

    def reset(self) -> None:
        """Restart the phase clock."""
        self.phase = 0.0

    def build(
        self,
        present_ticks: np.ndarray,
        goal_ticks: np.ndarray,
        last_action: np.ndarray,
        command: np.ndarray,
        gait: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """The observation (N,) float32; advances the phase clock by one period.

        Args:
            present_ticks: present positions [ticks] (24,), servo ID order.
            goal_ticks: goals sent last cycle [ticks] (24,), servo ID order.
            last_action: the previous action (A,).
            command: (vx [m/s], vy [m/s], yaw rate [rad/s]), torso frame.
            gait: for ``gait_feet``/``gait_swing``: the gait's foot targets minus their
                nominal footprints (6, 3) [m] and its swinging legs (6,).

        Raises:
            ContractError: the contract has gait segments and ``gait`` is None.
        """
        c = self.contract
        self.phase = float(sim2real.advance_phase(np, c, self.phase))
        gyro = gravity = None
        if self.imu is not None and c.needs_imu:
            gyro, gravity = self.imu.read()
        extra = {}
        if gait is not None:
            extra.update(gait_feet=np.asarray(gait[0], dtype=float), gait_swing=gait[1])
        if gyro is not None:
            extra.update(gyro=np.asarray(gyro, dtype=float), gravity=np.asarray(gravity, float))
        # Ticks stay integers where they are: their differences are exact either way.
        inputs = sim2real.ObservationInputs(
            present_ticks=np.asarray(present_ticks),
            goal_ticks=np.asarray(goal_ticks),
            last_action=np.asarray(last_action, dtype=float),
            command=np.asarray(command, dtype=float),
            phase=self.phase,
            **extra,
        )
        self.out[:] = sim2real.encode_observation(np, c, inputs)
        return self.out.copy()


class PolicyController:
    """Runs an exported policy as a :class:`Controller`.

    Args:
        bundle: the loaded bundle.
        imu: IMU source for policies that observe it.
        detector: a learned strike detector (``hantr_rl.strike_detector.StrikeDetector``) that
            decides the strikes of a residual policy's gait instead of its threshold table;
            ``None`` keeps the contract's gait as trained.
    """

    name = "policy"

    def __init__(self, bundle: Bundle, imu: ImuSource | None = None, detector: Any = None) -> None:
        self.bundle = bundle
        c = bundle.contract
        self.contract = c
        self.observations = ObservationBuilder(c, imu)
        self.last_action = np.zeros(c.action_size)
        self.goal = c.default_pose.copy()
        """The last decoded goals (24,) [rad], before the safety filter."""
        pose = c.default_pose.reshape(spec.NUM_LEGS, spec.JOINTS_PER_LEG)
        self.home_feet = kinematics_np.body_dkt(pose)  # (6, 3) [m]: what foottip actions offset
        self._gait: Any = None
        if c.action_mode == "residual":
            from hantr_rl import gait_np  # numpy only

            self._gait = gait_np
            self._gait_base = gait_np.arrays(c.gait)
            self._table6 = gait_np.follows_table6(c.gait)
            self.gait_state = gait_np.init_state(self._gait_base)
            self.gait_goal = np.asarray(self.gait_state.q_goal, dtype=float)
            self._walking: tuple[tuple[float, ...], Any] | None = None  # see _gait_arrays
        elif detector is not None:
            raise ValueError(
                f"a strike detector needs a residual policy's gait; this bundle's action mode is "
                f"{c.action_mode!r}"
            )
        self._detector = None
        if detector is not None:
            from hantr_rl.strike_detector import DetectorRunner

            self._detector = DetectorRunner(detector)

    @property
    def home(self) -> np.ndarray:
        """The contract's default pose (24,) [rad]."""
        return self.contract.default_pose.copy()

    def reset(self, present_q: np.ndarray) -> None:
        """Zero the previous action, restart the phase clock (and the gait)."""
        self.observations.reset()
        c = self.contract
        self.goal = np.array(present_q, dtype=float)
        self.last_action = (
            self.goal.copy() if c.action_mode == "joint_absolute" else np.zeros(c.action_size)
        )
        if self._gait is not None:  # the first stride starts from the nominal footprints
            self.gait_state = self._gait.init_state(self._gait_base)
        if self._detector is not None:
            self._detector.reset()

    def observe(self, inp: ControlInput) -> np.ndarray:
        """The observation for this cycle (N,); a residual policy's gait runs its period here.

        The gait runs on the same present and goal ticks, and walks at the same command, as in
        the environment (``envs.locomotion.Locomotion.observe``).
        """
        gait = None
        if self._gait is not None:
            arrays = self._gait_arrays(
                sim2real.gait_command(self.contract, np.asarray(inp.command, dtype=float))
            )
            fired = None
            if self._detector is not None:
                fired = self._detector.step(
                    inp.reading.present_ticks,
                    inp.goal_ticks,
                    arrays.foottip_speed,
                    self._gait.target_heights(arrays, self.gait_state),
                )
            self.gait_state, q_goal, _ = self._gait.step(
                arrays, self.gait_state, inp.reading.present_ticks, inp.goal_ticks, None, fired
            )
            self.gait_goal = np.asarray(q_goal, dtype=float)
            seg = self.gait_state.segment
            swing = (
                (seg == self._gait.RISE) | (seg == self._gait.TRAVEL) | (seg == self._gait.DESCEND)
            )
            gait = (self.gait_state.feet - arrays.footprints, swing.astype(float))
        return self.observations.build(
            inp.reading.present_ticks, inp.goal_ticks, self.last_action, inp.command, gait
        )

    def _gait_arrays(self, command: np.ndarray) -> Any:
        """The gait set to walk at ``command`` (:func:`hantr_rl.contract.gait_command`).

        A pure function of the command, which rarely changes: kept until the command does (a
        tenth of the gait's period otherwise).
        """
        key = tuple(float(c) for c in command)
        if self._walking is None or self._walking[0] != key:
            arrays = self._gait.command_arrays(self._gait_base, command, self._table6)
            self._walking = (key, arrays)
        return self._walking[1]

    def goal_from_action(self, action: np.ndarray) -> np.ndarray:
        """Joint goals (24,) [rad] of an action, decoded by the contract as in the simulator.

        Foottip offsets are added to the home feet (``foottip``; a leg the IKT does not solve
        keeps the previous goal) or to the targets of the gait's period run in :meth:`observe`
        (``residual``; it keeps the gait's goal); see :func:`hantr_rl.contract.decode_action`.
        """
        base = fallback = None
        if self.contract.action_mode == "residual":
            base, fallback = np.asarray(self.gait_state.feet, dtype=float), self.gait_goal
        elif self.contract.action_mode == "foottip":
            base, fallback = self.home_feet, self.goal
        action = np.asarray(action, dtype=np.float64)
        return sim2real.decode_action(np, self.contract, action, base_feet=base, fallback=fallback)

    def act(self, inp: ControlInput) -> np.ndarray:
        """Observe, evaluate the policy, map the action to joint goals (24,) [rad]."""
        obs = self.observe(inp)
        action = np.asarray(self.bundle.policy(obs), dtype=np.float64)
        # A non-finite action must not poison the next observation; the safety filter holds
        # the goal of any non-finite entry.
        action = np.where(np.isfinite(action), action, 0.0)
        self.goal = self.goal_from_action(action)
        self.last_action = action
        return self.goal.copy()
