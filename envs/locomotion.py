"""HAntR velocity-command locomotion: the task logic shared by both physics backends.

The task is written as pure JAX functions of one environment; the backends vmap and jit them:

- :mod:`envs.mjx_env` runs them around ``mjx.step`` (pure JAX: jit, vmap, grad; accelerators),
- :mod:`envs.batch_env` runs them around MuJoCo's thread-pooled C stepper ``mujoco.batch``.

One control step of ``ctrl_dt`` is ``n_substeps`` physics steps of ``sim_dt``:

1. :meth:`Locomotion.control` maps the action to 24 servo goals (joint targets, or foottip targets
   through the JAX inverse kinematics), clipped to the joint limits and the Coxa cable limit.
2. Before every physics step the AX-12A torque law :func:`envs.servo.servo_torque` turns goal,
   angle and velocity into joint torques (:meth:`Locomotion.servo`).
   Each servo follows its new goal from the instant the bus schedule writes it
   (:mod:`deploy.schedule`, ``bus_schedule``: the runtime's SYNC_WRITE, or the thesis's WRITE
   of each servo in turn), the previous goal before that.
3. Each joint is "read" at the instant the schedule samples it (plus the episode's
   ``read_delay``), interpolated between physics steps and quantised to AX-12A ticks, as the
   real bus returns it; :meth:`Locomotion.observe` builds observations, the reward terms,
   termination and metrics from that reading and the physics state.

Observations (a dict, as MuJoCo Playground and Brax use): ``"state"`` holds only what the robot
has (joint ticks, regulating errors in ticks, previous action, command, gait phase, optionally
the IMU); ``"privileged_state"`` adds the simulator's truth for a critic. The actor observation
and the action's decoding are :attr:`Locomotion.contract`'s (:mod:`hantr_rl.contract`): the
contract the exported bundle carries to the robot, encoded and decoded there by the same code.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from deploy import safety
from deploy import schedule as bus
from envs import hantr_model, terrain
from envs.curriculum import TerrainCurriculum
from envs.servo import DEFAULT_SERVO, ServoCalibration, ServoParams, read_calibration, servo_torque
from hantr_rl import _gait_core, gait, kinematics, spec
from hantr_rl import contract as sim2real
from hantr_rl.contract import Segment as ObsSegment
from hantr_rl.gait import GaitParams

# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RewardScales:
    """Weights of the named reward terms; the reward is ``ctrl_dt * sum(scale * term)``."""

    tracking_lin_vel: float = 2.0
    tracking_ang_vel: float = 1.0
    lin_vel_z: float = -2.0
    ang_vel_xy: float = -0.3
    """The torso's roll and pitch rates, ``|omega_xy|^2`` [(rad/s)^2]. legged_gym's -0.05 let the
    residual policy rock the torso: 0.48 (rad/s)^2 on flat ground at 0.15 m/s against its gait's
    0.037 alone (measured, 2026-12-24). With -0.3 the default run is steadier on every terrain
    and tracks as well or better on all but the steps at 0.15 m/s; -1.0 was steadier still but
    slowed the policy to 0.111 m/s at a 0.15 m/s command (docs/training.md)."""
    orientation: float = -5.0
    height: float = -50.0
    torques: float = -0.02
    action: float = -0.1
    """The action's size, ``sum(action^2)`` [per unit action squared]: how far the goals are
    from the home pose (``joint``), from the home feet (``foottip``), from the gait's targets
    (``residual``); for ``joint_absolute`` (scripted, never trained) the goal angles. By
    measurement (2026-12-23, docs/training.md): with -0.1 the residual policy tracks best on
    flat and rough ground in the benchmark and never falls; without it, it tracked worse than
    its own gait alone."""
    action_rate: float = -0.01
    """legged_gym's weight. With -0.5 (and termination -20) an exploring policy's per-step
    penalties (about -0.25) outweighed a fall (-0.4 once): PPO learned to fall at once (mean
    episode length 300 -> 17 control steps within 100 iterations, measured)."""
    joint_limits: float = -2.0
    feet_slip: float = -0.5
    termination: float = -200.0
    """A fall must cost more than the penalties it saves (see ``action_rate``)."""


@dataclass(frozen=True)
class RewardConfig:
    """Reward shaping: term weights and the width of the tracking kernels."""

    scales: RewardScales = field(default_factory=RewardScales)
    tracking_sigma: float = 0.02
    """Width of ``exp(-err^2 / sigma)`` for velocity tracking [(m/s)^2 and (rad/s)^2]."""
    soft_joint_limit: float = 0.9
    """Fraction of each joint's range beyond which ``joint_limits`` penalises [-]."""


@dataclass(frozen=True)
class CommandConfig:
    """Velocity commands: a mixture that covers slow, fast, lateral and turning walking.

    The direction of travel is uniform on the circle (the robot has none preferred, so lateral
    and backward walking are as common as forward). The speed is drawn from a mixture: with
    ``slow_probability`` uniform on ``[min_speed, slow_speed]``, otherwise uniform on
    ``[min_speed, max_speed]`` (the slow band ends at ``max_speed`` where that is lower), so slow
    walking (the benchmark's 0.15 m/s) is common rather
    than rare (a speed uniform on the disc, the former rule, put 18 % of commands below 0.15
    m/s; this mixture puts half there with the defaults). With ``turn_probability`` a command
    also turns, its yaw rate uniform on ``[-max_yaw_rate, max_yaw_rate]``; otherwise it walks
    straight (yaw rate 0), as the benchmark commands. With ``zero_probability`` the robot is
    told to stand.
    """

    max_speed: float = 0.35
    """Largest commanded planar speed [m/s]."""
    min_speed: float = 0.05
    """Smallest commanded planar speed of a walking command [m/s]."""
    slow_speed: float = 0.2
    """Upper end of the slow band [m/s]."""
    slow_probability: float = 0.5
    """Probability that a walking command's speed is drawn from the slow band [-]."""
    max_yaw_rate: float = 0.5
    """Largest commanded yaw rate [rad/s]."""
    turn_probability: float = 0.3
    """Probability that a command turns [-]."""
    zero_probability: float = 0.1
    """Probability of a standing-still command [-]."""
    resample_time: float = 5.0
    """Commands are resampled this often within an episode [s]."""

    def __post_init__(self) -> None:
        """Validate on the host, with messages that say what to fix."""
        if not 0.0 <= self.min_speed <= min(self.slow_speed, self.max_speed):
            raise ValueError(
                "command speeds must satisfy 0 <= min_speed <= slow_speed and max_speed, got "
                f"min_speed={self.min_speed}, slow_speed={self.slow_speed}, "
                f"max_speed={self.max_speed} [m/s]"
            )
        if self.max_yaw_rate < 0.0:
            raise ValueError(f"command.max_yaw_rate must be >= 0, got {self.max_yaw_rate}")
        for name in ("slow_probability", "turn_probability", "zero_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"command.{name} must be in [0, 1], got {getattr(self, name)}")
        if not self.resample_time > 0.0:
            raise ValueError(f"command.resample_time must be > 0, got {self.resample_time}")


@dataclass(frozen=True)
class NoiseConfig:
    """Observation noise beyond the AX-12A's tick quantisation."""

    joint_ticks: float = 1.0
    """Standard deviation of joint reading noise [ticks]."""
    gyro: float = 0.05
    """Standard deviation of gyro noise [rad/s]."""
    gravity: float = 0.02
    """Standard deviation of noise on the gravity direction [-]."""


@dataclass(frozen=True)
class RandomizationConfig:
    """Domain randomisation ranges, sampled per episode (uniform on each interval)."""

    enabled: bool = True
    friction: tuple[float, float] = (0.5, 1.2)
    """Sliding friction of the foottips [-]."""
    link_mass_scale: tuple[float, float] = (0.9, 1.1)
    """Scale on every link's mass (and inertia) [-]."""
    payload: tuple[float, float] = (0.0, 0.45)
    """Mass added to the torso [kg]: 0.45 kg brings the as-built robot to the autonomous one."""
    tibia_length_delta: tuple[float, float] = (
        -spec.TIBIA_LENGTH_TOLERANCE,
        spec.TIBIA_LENGTH_TOLERANCE,
    )
    """Per-leg change of Tibia length [m] (the built robot's tubes were cut unevenly)."""
    servo_gain_scale: tuple[float, float] = (0.8, 1.25)
    """Per-joint scale on the servo stiffness (its compliance slope) [-]."""
    servo_torque_scale: tuple[float, float] = (0.9, 1.0)
    """Per-joint scale on the stall torque: wear and the spread between servos [-] (the supply
    is ``supply_voltage``)."""
    supply_voltage: tuple[float, float] = spec.PACK_VOLTAGE_RANGE
    """The servos' supply [V], one draw per episode for all 24 (one pack): a charged 3-cell pack
    down to 3.33 V a cell. Scales stall torque and no-load speed; nominal 11.1 V."""
    read_delay: tuple[float, float] = (0.0, 0.002)
    """Extra delay of every position sample behind the bus schedule's wire model [s] (adapter
    and operating-system jitter); 0 when randomisation is off."""


ACTION_MODES = sim2real.ACTION_MODES
"""The task's action modes; see :attr:`LocomotionConfig.action_mode`."""


@dataclass(frozen=True)
class LocomotionConfig:
    """Everything the locomotion task can vary; see :func:`default_config`."""

    ctrl_dt: float = 0.02
    """Control period [s]: the runtime's default 50 Hz."""
    sim_dt: float = 0.002
    """Physics step [s]."""
    episode_length: int = 1000
    """Control steps per episode (20 s at 50 Hz)."""
    bus_schedule: Literal["runtime", "thesis"] = "runtime"
    """When each servo's goal is written and its position read within a control step
    (:mod:`deploy.schedule`): ``runtime``, hantr-deploy's BULK_READ, decide, SYNC_WRITE at
    50 Hz; ``thesis``, the thesis's WRITE then READ of each servo in turn, Femurs first, 2 ms a
    servo, which needs ``ctrl_dt`` of at least 48 ms (the thesis ran 50 ms)."""
    action_mode: Literal["joint", "foottip", "residual", "joint_absolute"] = "joint"
    """``joint``: goals = home pose + scale * action, action in [-1, 1];
    ``foottip``: foot targets = home feet + scale * action through the IKT;
    ``residual``: foot targets = the tripod gait's (``gait``, walking at the command) + scale *
    action through the IKT: a residual policy over the thesis's gait;
    ``joint_absolute``: the action is the 24 servo goals in radians (for scripted gaits such as
    the thesis's tripod, and for replaying the robot's own commands)."""
    joint_action_scale: float = 0.35
    """Joint-space action scale [rad per unit action]."""
    foottip_action_scale: float = 0.05
    """Foottip-space action scale [m per unit action] (``foottip`` and ``residual``)."""
    gait: GaitParams = field(default_factory=GaitParams)
    """The tripod gait under a ``residual`` policy. Its direction of travel and foottip speed
    follow the velocity command (:func:`hantr_rl.gait.command_arrays`) and its control period
    is the task's ``ctrl_dt``; strike detection reads the same bus readings the actor does."""
    gait_turns: bool = False
    """``residual``: the gait under the policy also turns at the command's yaw rate
    (``GaitParams.yaw_rate``, :func:`hantr_rl.contract.gait_command`); off, it walks straight and
    turning is the policy's. Off by default, by measurement: the one default run trained with it
    on (2026-12-23) was less steady on the benchmark's straight commands than the same recipe
    with it off (flat, 0.3 m/s: height std 3.75 mm and 11.4 body lifts in 10 s, against 1.16 mm
    and 1.25; it was steadier on the steps; docs/training.md). One run each: seed variance is not
    yet separated."""
    cable_safe: bool = True
    """Clip Coxa goals to +-90 deg (the real robot's cable limit)."""
    goal_rate_limit: bool = True
    """Pass a policy's goals (``joint``, ``foottip``, ``residual``) through the runtime's safety
    gate (:func:`deploy.safety.gate_goal`) every control step: each servo's goal moves at most
    the AX-12A's no-load speed times ``ctrl_dt`` from the last one, as ``hantr-deploy``'s safety
    filter lets a policy's. Off, the simulator sends goals the robot would not (before
    2026-12-23 it did: a residual policy then walked 5.8 % faster through the runtime than here,
    docs/robot.md). ``joint_absolute`` goals (the thesis's gaits, replayed logs) are never
    rate-limited, as the runtime spares the thesis's gaits
    (:attr:`deploy.controllers.TripodGaitController.rate_limited`)."""
    use_imu: bool = True
    """Give the actor the IMU (gyro and gravity direction)."""
    gait_frequency: float = 1.5
    """Frequency of the phase clock in the observation [Hz]."""
    nominal_height: float = 0.0
    """Torso height above the mean foot height to hold [m]; 0 means the home pose's."""
    min_torso_clearance: float = 0.03
    """Episode ends when the torso centre comes this close to the lowest foot [m]."""
    max_tilt: float = math.radians(60.0)
    """Episode ends when the torso tilts more than this [rad]."""
    init_joint_noise: float = 0.05
    """Uniform noise on the initial joint angles [rad]."""
    init_clearance: float = 0.002
    """Height of the lowest foot above the ground at reset [m]; the robot drops onto its feet."""
    init_yaw: float = math.pi
    """Initial heading is uniform in [-init_yaw, init_yaw] [rad]; 0 faces +x (up a slope or the
    steps), as an evaluation on those terrains needs."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    command: CommandConfig = field(default_factory=CommandConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    terrain: Literal["flat", "rough", "slope", "steps", "mixed"] = "flat"
    """The ground (:mod:`envs.terrain`); ``mixed``: every kind at every level of
    ``curriculum``, one kind per environment slot, the level following the curriculum's rule
    (the CPU backend only)."""
    curriculum: TerrainCurriculum = field(default_factory=TerrainCurriculum)
    """Levels and rule of the ``mixed`` terrain (unused on the others)."""
    rough_amplitude: float = 0.04
    """Peak-to-peak height of the rough terrain [m]."""
    rough_seed: int = 0
    slope_angle: float = math.radians(10.0)
    payload: Literal["as_built", "autonomous"] = "as_built"
    servo_params: str | None = None
    """A servo calibration file (``python -m training.sysid``'s ``servo.json``) replacing the
    datasheet's servo, gearbox friction and damping; the randomisation's servo scales apply to
    it, and its supply voltage and read delay ranges are moved to centre on the fitted ones
    (same widths). ``None``: the datasheet's."""

    def __post_init__(self) -> None:
        """Validate on the host, with messages that say what to fix."""
        if not self.sim_dt > 0 or not self.ctrl_dt > 0:
            raise ValueError(
                f"ctrl_dt and sim_dt must be positive, got {self.ctrl_dt}, {self.sim_dt}"
            )
        ratio = self.ctrl_dt / self.sim_dt
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(
                f"ctrl_dt ({self.ctrl_dt}) must be a whole multiple of sim_dt ({self.sim_dt})"
            )
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if self.terrain not in hantr_model.TERRAINS:
            raise ValueError(f"terrain must be one of {hantr_model.TERRAINS}, got {self.terrain!r}")
        lat = self.randomization.read_delay
        if not 0.0 <= lat[0] <= lat[1] < self.ctrl_dt:
            raise ValueError(
                f"randomization.read_delay {lat} must satisfy 0 <= low <= high < ctrl_dt"
            )
        volts = self.randomization.supply_voltage
        if not 0.0 < volts[0] <= volts[1]:
            raise ValueError(
                f"randomization.supply_voltage {volts} must satisfy 0 < low <= high [V]"
            )
        try:
            bus.sim_timing(self.schedule, self.sim_dt)
        except ValueError as exc:
            raise ValueError(f"bus_schedule={self.bus_schedule!r}: {exc}") from None
        if self.servo_params is not None:
            lo, hi = centred(lat, self.calibration.read_delay, floor=0.0)
            if hi >= self.ctrl_dt:
                raise ValueError(
                    f"servo_params {self.servo_params}: read delay {hi:.4f} s reaches ctrl_dt"
                )

    @property
    def calibration(self) -> ServoCalibration:
        """The servo calibration of ``servo_params`` (the datasheet's if None); read each call."""
        if self.servo_params is None:
            return ServoCalibration()
        return read_calibration(self.servo_params)

    @property
    def n_substeps(self) -> int:
        """Physics steps per control step."""
        return int(round(self.ctrl_dt / self.sim_dt))

    @property
    def schedule(self) -> bus.BusSchedule:
        """The bus schedule ``bus_schedule`` at ``ctrl_dt``."""
        return bus.named(self.bus_schedule, self.ctrl_dt)


def _terrain_params(opts: hantr_model.ModelOptions) -> np.ndarray:
    """(3,) :data:`envs.terrain.PARAMS` of a single-kind terrain (zeros for flat and mixed)."""
    values = {
        "slope": (opts.slope_angle, 0.0, 0.0),
        "steps": (0.0, opts.step_height, 0.0),
        "rough": (0.0, 0.0, opts.rough_amplitude),
    }
    return np.array(values.get(opts.terrain, (0.0, 0.0, 0.0)))


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product ``a b`` of quaternions (w, x, y, z): rotation ``b``, then ``a``."""
    w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
    return jnp.concatenate(
        [jnp.array([w1 * w2 - jnp.dot(v1, v2)]), w1 * v2 + w2 * v1 + jnp.cross(v1, v2)]
    )


def centred(span: tuple[float, float], centre: float, floor: float) -> tuple[float, float]:
    """``span`` moved to centre on ``centre``, its width kept, not below ``floor``."""
    half = 0.5 * (span[1] - span[0])
    lo = max(floor, centre - half)
    return lo, lo + 2.0 * half


def default_config() -> LocomotionConfig:
    """The default HAntR locomotion task: flat ground, joint actions, 50 Hz, 20 s episodes."""
    return LocomotionConfig()


# --------------------------------------------------------------------------------------------
# The task
# --------------------------------------------------------------------------------------------


def _conj(q: jax.Array) -> jax.Array:
    """Conjugate of a unit quaternion (w, x, y, z): the inverse rotation."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def _quat_rotate_inv(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate ``v`` from the world into the frame of unit quaternion ``q`` (w, x, y, z)."""
    w, u = q[0], q[1:]
    return v * (2.0 * w * w - 1.0) - 2.0 * w * jnp.cross(u, v) + 2.0 * u * jnp.dot(u, v)


class Locomotion:
    """The HAntR locomotion task on a MuJoCo model generated from the robot spec.

    Args:
        config: the task configuration (never mutated).
        **model_options: extra :class:`envs.hantr_model.ModelOptions` for the MJCF.
    """

    def __init__(self, config: LocomotionConfig | None = None, **model_options: Any) -> None:
        self.config = config if config is not None else default_config()
        cfg = self.config
        cal = cfg.calibration
        self.servo_base: ServoParams = cal.servo_params() if cfg.servo_params else DEFAULT_SERVO
        """The servo the randomisation scales: the calibration's, or the datasheet's."""
        r = cfg.randomization
        # Supply and read delay: their values without randomisation, and the ranges drawn
        # from; a calibration moves the ranges to centre on its fit.
        self._voltage, self._voltage_range = spec.PACK_NOMINAL_VOLTAGE, r.supply_voltage
        self._read_delay, self._read_delay_range = 0.0, r.read_delay
        if cfg.servo_params is not None:
            self._voltage = float(self.servo_base.voltage)
            self._voltage_range = centred(r.supply_voltage, self._voltage, floor=1.0)
            self._read_delay = max(cal.read_delay, 0.0)
            self._read_delay_range = centred(r.read_delay, self._read_delay, floor=0.0)
        options = dict(
            terrain=cfg.terrain,
            payload=cfg.payload,
            rough_amplitude=cfg.rough_amplitude,
            rough_seed=cfg.rough_seed,
            slope_angle=cfg.slope_angle,
            timestep=cfg.sim_dt,
        )
        if cfg.servo_params is not None:
            options.update(
                joint_frictionloss=cal.joint_frictionloss, joint_damping=cal.joint_damping
            )
        if cfg.terrain == "mixed":
            options.update(cfg.curriculum.model_options())
        options.update(model_options)
        self.model_options = hantr_model.ModelOptions(**options)
        """The options the model was compiled from."""
        self.mj_model: mujoco.MjModel = hantr_model.make_mj_model(self.model_options)
        self.mixed: terrain.MixedTerrain | None = (
            terrain.MixedTerrain.of(self.mj_model, self.model_options)
            if cfg.terrain == "mixed"
            else None
        )
        """``mixed``: which geoms collide on each kind and level."""
        self.terrain_params = _terrain_params(self.model_options)
        """(3,) the ground's :data:`envs.terrain.PARAMS` (the floor's zeros for ``mixed``,
        whose backend gives each episode its slot's)."""
        self.idx = hantr_model.model_indices(self.mj_model)
        m, idx = self.mj_model, self.idx
        key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, hantr_model.KEY_HOME)
        self.home_qpos = np.array(m.key_qpos[key])
        self.home_q = self.home_qpos[idx.qpos_adr].reshape(spec.NUM_LEGS, spec.JOINTS_PER_LEG)
        self.home_feet = kinematics.body_dkt(jnp.asarray(self.home_q))  # R0 [m], (6, 3)
        self.nominal_height = (
            cfg.nominal_height
            if cfg.nominal_height > 0
            else float(-np.asarray(self.home_feet)[0, 2])
        )
        lo = spec.JOINT_LOWER_CABLE_SAFE if cfg.cable_safe else spec.JOINT_LOWER
        hi = spec.JOINT_UPPER_CABLE_SAFE if cfg.cable_safe else spec.JOINT_UPPER
        self.goal_lo = np.tile(lo, spec.NUM_LEGS)
        self.goal_hi = np.tile(hi, spec.NUM_LEGS)
        # The runtime's default rate limit, read from its owner (deploy.safety.SafetyLimits).
        self.goal_step = safety.SafetyLimits().max_rate * cfg.ctrl_dt
        """Largest goal change per control step (24,) [rad] (``goal_rate_limit``)."""
        self.schedule = cfg.schedule
        self.sim_timing = bus.sim_timing(self.schedule, cfg.sim_dt)
        self._foot_friction = float(m.geom_friction[idx.foot_geom_id[0], 0])
        # The gait under a residual policy, at the task's period (validated on the host here).
        self.gait_params = dataclasses.replace(cfg.gait, control_period=cfg.ctrl_dt)
        self.gait_base = gait.arrays(self.gait_params)
        self._gait_table6 = _gait_core.follows_table6(self.gait_params)
        joint = cfg.action_mode == "joint"  # the others export the foottip scale (unused)
        self.contract = sim2real.Contract(
            control_period=cfg.ctrl_dt,
            default_pose=self.home_qpos[idx.qpos_adr],
            joint_lower=self.goal_lo,
            joint_upper=self.goal_hi,
            segments=sim2real.observation_layout(cfg.action_mode, use_imu=cfg.use_imu),
            action_mode=cfg.action_mode,
            action_scale=cfg.joint_action_scale if joint else cfg.foottip_action_scale,
            max_speed=cfg.command.max_speed,
            max_yaw_rate=cfg.command.max_yaw_rate,
            gait_frequency=cfg.gait_frequency,
            gait=self.gait_params if self.residual else None,
            gait_turns=self.residual and cfg.gait_turns,
            bus_schedule=self.schedule,
        )
        """What the actor observes and how actions become goals: the sim-to-real contract that
        an exported bundle carries to the robot (:mod:`hantr_rl.contract`)."""
        self.home_ticks = self.contract.home_ticks
        # Link bodies (everything but the world and the torso) for mass randomisation.
        self._link_bodies = np.asarray(idx.link_body_id).reshape(-1)
        # What Tibia length changes move (foot site, sphere and tube).
        self._tibia_ends = hantr_model.tibia_ends(m, idx)

    # ---------------------------------------------------------------- sizes and layout
    @property
    def residual(self) -> bool:
        """Whether actions are residuals over the tripod gait (``action_mode="residual"``)."""
        return self.config.action_mode == "residual"

    @property
    def action_size(self) -> int:
        """24 joint goals, or 18 foottip coordinates (``foottip`` and ``residual``)."""
        return sim2real.action_size(self.config.action_mode)

    @property
    def n_substeps(self) -> int:
        """Physics steps per control step."""
        return self.config.n_substeps

    def observation_layout(self) -> tuple[ObsSegment, ...]:
        """The actor observation's segments, in order: the contract's."""
        return self.contract.segments

    def observation_size(self) -> dict[str, int]:
        """Sizes of the ``state`` and ``privileged_state`` observations."""
        actor = sum(s.size for s in self.observation_layout())
        extra = sum(s.size for s in self.privileged_layout())
        return {"state": actor, "privileged_state": actor + extra}

    @staticmethod
    def privileged_layout() -> tuple[ObsSegment, ...]:
        """What the critic sees after the actor's observation: the simulator's truth."""
        return (
            ObsSegment("joint_pos", spec.NUM_JOINTS, 1.0, "true joint angles [rad]"),
            ObsSegment("joint_vel", spec.NUM_JOINTS, 0.1, "true joint velocities [rad/s]"),
            ObsSegment("lin_vel", 3, 1.0, "torso linear velocity [m/s], torso frame"),
            ObsSegment("ang_vel", 3, 1.0, "torso angular velocity [rad/s], torso frame"),
            ObsSegment("gravity", 3, 1.0, "true gravity direction, torso frame"),
            ObsSegment("height", 1, 1.0, "torso height in the world [m]"),
            ObsSegment("contact", spec.NUM_LEGS, 1.0, "true foot contacts (0 or 1)"),
            ObsSegment("feet", 3 * spec.NUM_LEGS, 1.0, "foot positions [m], torso frame"),
            ObsSegment(
                "randomization", 4, 1.0, "friction, mass scale, payload [kg], read delay [10 ms]"
            ),
            ObsSegment("terrain", 3, 1.0, "slope [rad], step rise [10 cm], rough height [10 cm]"),
        )

    # ---------------------------------------------------------------- randomisation
    def sample_randomization(self, rng: jax.Array) -> dict[str, jax.Array]:
        """Draw one episode's physical parameters (pure); the nominal ones when disabled.

        Returns foottip ``friction`` [-], ``link_mass_scale`` [-], torso ``payload`` [kg],
        per-leg ``tibia_delta`` (6,) [m], per-joint ``servo_gain`` and ``servo_torque`` scales
        (24,) [-], the ``supply_voltage`` [V] and the ``read_delay`` of the position samples [s].
        """
        r = self.config.randomization
        if not r.enabled:
            return {
                "friction": jnp.asarray(self._foot_friction),
                "link_mass_scale": jnp.asarray(1.0),
                "payload": jnp.asarray(0.0),
                "tibia_delta": jnp.zeros(spec.NUM_LEGS),
                "servo_gain": jnp.ones(spec.NUM_JOINTS),
                "servo_torque": jnp.ones(spec.NUM_JOINTS),
                "supply_voltage": jnp.asarray(self._voltage),
                "read_delay": jnp.asarray(self._read_delay),
            }
        ks = jax.random.split(rng, 8)

        def u(k: jax.Array, lo_hi: tuple[float, float], shape: tuple[int, ...] = ()) -> jax.Array:
            return jax.random.uniform(k, shape, minval=lo_hi[0], maxval=lo_hi[1])

        return {
            "friction": u(ks[0], r.friction),
            "link_mass_scale": u(ks[1], r.link_mass_scale),
            "payload": u(ks[2], r.payload),
            "tibia_delta": u(ks[3], r.tibia_length_delta, (spec.NUM_LEGS,)),
            "servo_gain": u(ks[4], r.servo_gain_scale, (spec.NUM_JOINTS,)),
            "servo_torque": u(ks[5], r.servo_torque_scale, (spec.NUM_JOINTS,)),
            "supply_voltage": u(ks[6], self._voltage_range),
            "read_delay": u(ks[7], self._read_delay_range),
        }

    def model_fields(self, xp: Any = np) -> dict[str, Any]:
        """The nominal values of the model fields :meth:`randomize_fields` changes."""
        m = self.mj_model
        return {
            "geom_friction": xp.asarray(m.geom_friction),
            "body_mass": xp.asarray(m.body_mass),
            "body_inertia": xp.asarray(m.body_inertia),
            "geom_pos": xp.asarray(m.geom_pos),
            "site_pos": xp.asarray(m.site_pos),
        }

    def randomize_fields(
        self, fields: dict[str, Any], sample: dict[str, Any], xp: Any = jnp
    ) -> dict[str, Any]:
        """Apply one draw of :meth:`sample_randomization` to nominal model fields (pure).

        Written over ``xp`` so that MJX (``jax.numpy``, vmapped) and the CPU batch (``numpy``,
        per simulation) change the model identically.
        """
        idx = self.idx
        foot_g, torso = idx.foot_geom_id, idx.torso_body_id
        out = dict(fields)
        fr = fields["geom_friction"]
        out["geom_friction"] = _set_rows(
            xp, fr, foot_g, 0, xp.full(len(foot_g), 1.0) * sample["friction"]
        )
        scale = xp.ones(fields["body_mass"].shape[0])
        scale = _set(xp, scale, self._link_bodies, sample["link_mass_scale"])
        mass = fields["body_mass"] * scale
        mass = _set(xp, mass, np.array([torso]), mass[torso] + sample["payload"])
        out["body_mass"] = mass
        out["body_inertia"] = fields["body_inertia"] * scale[:, None]
        ends, delta = self._tibia_ends, sample["tibia_delta"]
        out["geom_pos"] = _add_rows(
            xp, fields["geom_pos"], ends.geom_rows, ends.geom_shift(xp, delta)
        )
        out["site_pos"] = _add_rows(
            xp, fields["site_pos"], ends.site_rows, ends.site_shift(xp, delta)
        )
        return out

    # ---------------------------------------------------------------- episode start
    def reset(
        self, rng: jax.Array, terrain_params: jax.Array | None = None
    ) -> tuple[dict[str, Any], jax.Array, jax.Array]:
        """Start an episode (pure): ``(info, qpos, qvel)``.

        ``info`` holds the task state (command, phase, previous action, goals, latency, servo
        randomisation, the ground, the RNG); the backend puts ``qpos`` and ``qvel`` into the
        simulator.

        Args:
            rng: the episode's key.
            terrain_params: (3,) the ground's :data:`envs.terrain.PARAMS`; ``None``: this
                task's (:attr:`terrain_params`). On a slope the robot starts tilted with it.
        """
        cfg = self.config
        ground = jnp.asarray(self.terrain_params if terrain_params is None else terrain_params)
        k_cmd, k_q, k_yaw, k_rand, k_next = jax.random.split(rng, 5)
        qpos = jnp.asarray(self.home_qpos)
        adr = jnp.asarray(self.idx.qpos_adr)
        q = qpos[adr] + jax.random.uniform(
            k_q, (spec.NUM_JOINTS,), minval=-cfg.init_joint_noise, maxval=cfg.init_joint_noise
        )
        q = jnp.clip(q, self.goal_lo, self.goal_hi)
        qpos = qpos.at[adr].set(q)
        # Heading about the ground's normal, then the ground's tilt: the robot stands on the
        # slope, not level in it.
        yaw = jax.random.uniform(k_yaw, (), minval=-cfg.init_yaw, maxval=cfg.init_yaw)
        tilt = terrain.slope_quat(ground[0], jnp)
        heading = jnp.array([jnp.cos(0.5 * yaw), 0.0, 0.0, jnp.sin(0.5 * yaw)])
        quat = _quat_mul(tilt, heading)
        # Torso above the origin, where every ground passes through z = 0, so high that the
        # lowest sole of the perturbed pose is init_clearance from the plane along its normal:
        # no foot starts inside the terrain, and none exactly at contact distance zero, where
        # collision codes (C MuJoCo, MJX) may disagree on whether the contact exists. The torso
        # frame is R0, so the feet there are the kinematics' and each sole is a radius below E.
        normal = _quat_rotate_inv(_conj(tilt), jnp.array([0.0, 0.0, 1.0]))
        feet = jax.vmap(lambda f: _quat_rotate_inv(_conj(quat), f))(kinematics.body_dkt(q))
        lowest = jnp.min(feet @ normal)
        fq = self.idx.free_qpos_adr
        z = (spec.FOOTTIP_RADIUS + cfg.init_clearance - lowest) / normal[2]
        qpos = qpos.at[fq : fq + 3].set(jnp.array([0.0, 0.0, 1.0]) * z)
        qpos = qpos.at[fq + 3 : fq + 7].set(quat)
        qvel = jnp.zeros(self.mj_model.nv)
        sample = self.sample_randomization(k_rand)
        read_position = jnp.asarray(self.sim_timing.read_position)
        read_position = read_position + sample["read_delay"] / cfg.sim_dt
        ticks = jnp.round(q / spec.AX12_RAD_PER_TICK) + spec.AX12_CENTER_TICK
        info = {
            "rng": k_next,
            "command": self.sample_command(k_cmd),
            "step": jnp.zeros((), jnp.int32),
            "phase": jnp.zeros(()),
            "last_action": q
            if cfg.action_mode == "joint_absolute"
            else jnp.zeros(self.action_size),
            "goal": q,
            "present_ticks": ticks,
            "read_position": jnp.clip(read_position, 0.0, float(cfg.n_substeps)),
            "servo_gain": sample["servo_gain"],
            "servo_torque": sample["servo_torque"],
            "supply_voltage": sample["supply_voltage"],
            "randomization": sample,
            "feet_prev": jnp.zeros((spec.NUM_LEGS, 3)),
            "torque_sq": jnp.zeros(()),
            "terrain": ground,
        }
        if self.residual:
            info["gait"] = gait.init_state(self.gait_base)
        return info, qpos, qvel

    def sample_command(self, rng: jax.Array) -> jax.Array:
        """A velocity command (vx, vy, yaw rate) in the torso frame [m/s, m/s, rad/s].

        Drawn from :class:`CommandConfig`'s mixture (pure; one key, one command).
        """
        c = self.config.command
        k_dir, k_band, k_speed, k_turn, k_yaw, k_zero = jax.random.split(rng, 6)
        heading = jax.random.uniform(k_dir, (), minval=-math.pi, maxval=math.pi)
        slow = min(c.slow_speed, c.max_speed)
        top = jnp.where(jax.random.uniform(k_band, ()) < c.slow_probability, slow, c.max_speed)
        speed = c.min_speed + (top - c.min_speed) * jax.random.uniform(k_speed, ())
        yaw = jax.random.uniform(k_yaw, (), minval=-c.max_yaw_rate, maxval=c.max_yaw_rate)
        yaw = jnp.where(jax.random.uniform(k_turn, ()) < c.turn_probability, yaw, 0.0)
        cmd = jnp.array([speed * jnp.cos(heading), speed * jnp.sin(heading), yaw])
        return jnp.where(jax.random.uniform(k_zero, ()) < c.zero_probability, 0.0, cmd)

    # ---------------------------------------------------------------- one control step
    def control(self, info: dict[str, Any], action: jax.Array) -> jax.Array:
        """Servo goals for ``action`` (pure): (24,) [rad] in servo ID order, within the limits.

        Decoded by the contract (:func:`hantr_rl.contract.decode_action`), as on the robot:
        foottip offsets from the home feet (``foottip``, a leg without an IKT solution keeping
        the previous goal) or from the gait's targets (``residual``, keeping the gait's goal).
        Then, with ``goal_rate_limit`` and a policy's action mode, through the runtime's safety
        gate from the last goal (:func:`deploy.safety.gate_goal`), as ``hantr-deploy`` sends them.
        """
        mode = self.config.action_mode
        base = fallback = None
        if mode == "residual":
            base, fallback = info["gait"].feet, info["gait"].q_goal
        elif mode == "foottip":
            base, fallback = self.home_feet, info["goal"]
        goal = sim2real.decode_action(jnp, self.contract, action, base_feet=base, fallback=fallback)
        if not self.config.goal_rate_limit or mode == "joint_absolute":
            return goal
        return safety.gate_goal(jnp, goal, info["goal"], self.goal_lo, self.goal_hi, self.goal_step)

    def servo(self, info: dict[str, Any], goal: Any, q: Any, qd: Any, xp: Any = jnp) -> Any:
        """Joint torques of the 24 AX-12A servos [N m] (pure, over ``xp``).

        ``info`` needs ``servo_gain``, ``servo_torque`` (24,) and ``supply_voltage`` (a scalar,
        or (N, 1) for a batch).
        """
        base = self.servo_base
        params = dataclasses.replace(
            base,
            compliance_slope=base.compliance_slope / info["servo_gain"],
            stall_torque=base.stall_torque * info["servo_torque"],
            voltage=info["supply_voltage"],
        )
        return servo_torque(goal, q, qd, params, xp=xp)

    def substep_goal(self, info: dict[str, Any], goal: Any, k: Any, xp: Any = jnp) -> Any:
        """The goal each servo follows in physics step ``k`` (pure, over ``xp``).

        The new ``goal`` from the step the bus schedule writes it, ``info["goal"]`` (the
        previous control step's) before.
        """
        write = xp.asarray(self.sim_timing.write_substep)
        return bus.goals_in_substep(xp, write, k, goal, info["goal"])

    def read_weights(self, info: dict[str, Any], xp: Any = jnp) -> Any:
        """Weights of the physics states that give each joint's bus reading (pure, over ``xp``).

        (n_substeps + 1, ..., 24); see :func:`deploy.schedule.read_weights`.
        """
        return bus.read_weights(xp, info["read_position"], self.n_substeps)

    def read_joints(self, info: dict[str, Any], q: jax.Array, rng: jax.Array) -> jax.Array:
        """A bus reading of the joint angles: AX-12A ticks with noise, quantised (24,)."""
        noise = self.config.noise.joint_ticks * jax.random.normal(rng, q.shape)
        ticks = jnp.round(q / spec.AX12_RAD_PER_TICK + noise) + spec.AX12_CENTER_TICK
        return jnp.clip(ticks, 0, spec.AX12_TICKS - 1)

    def observe(
        self,
        info: dict[str, Any],
        action: jax.Array,
        goal: jax.Array,
        phys: dict[str, jax.Array],
    ) -> tuple[dict[str, jax.Array], jax.Array, jax.Array, dict[str, jax.Array], dict[str, Any]]:
        """Observations, reward, termination and metrics after one control step (pure).

        Args:
            info: the task state before this step.
            action: the action applied, (A,).
            goal: the servo goals applied, (24,) [rad].
            phys: the simulator's state after the step: ``qpos``, ``qvel``, ``sensordata``,
                ``feet`` (foot site positions in the world, (6, 3) [m]), ``read_q`` (joint
                angles at the reading instant, (24,) [rad]) and ``torque_sq`` (sum over the
                substeps of the squared joint torques, mean over substeps [N^2 m^2]).

        Returns:
            ``(obs, reward, done, metrics, info)``.
        """
        cfg, idx = self.config, self.idx
        rng, k_read, k_gyro, k_grav, k_cmd = jax.random.split(info["rng"], 5)
        qpos, qvel, sd = phys["qpos"], phys["qvel"], phys["sensordata"]
        fq, fd = idx.free_qpos_adr, idx.free_dof_adr
        pos, quat = qpos[fq : fq + 3], qpos[fq + 3 : fq + 7]
        quat = quat / jnp.linalg.norm(quat)
        lin_vel = _quat_rotate_inv(quat, qvel[fd : fd + 3])  # torso frame [m/s]
        ang_vel = qvel[fd + 3 : fd + 6]  # torso frame (free joint convention) [rad/s]
        gravity = _quat_rotate_inv(quat, jnp.array([0.0, 0.0, -1.0]))
        q = qpos[jnp.asarray(idx.qpos_adr)]
        qd = qvel[jnp.asarray(idx.dof_adr)]
        touch = sd[jnp.asarray(idx.touch_adr)]
        contact = touch > 1e-3
        feet = phys["feet"]

        ticks = self.read_joints(info, phys["read_q"], k_read)
        goal_ticks = jnp.round(goal / spec.AX12_RAD_PER_TICK) + spec.AX12_CENTER_TICK
        phase = sim2real.advance_phase(jnp, self.contract, info["phase"])
        cmd = info["command"]
        inputs = {}
        if self.residual:
            # The gait's period runs on this reading, as the robot's runtime runs it; the
            # actor sees the targets its residual will be added to in the next control().
            g_arrays = _gait_core.command_arrays(
                jnp, self.gait_base, sim2real.gait_command(self.contract, cmd), self._gait_table6
            )
            gait_state, _, _ = gait.step(g_arrays, info["gait"], ticks, goal_ticks)
            seg = gait_state.segment
            swing = (seg == gait.RISE) | (seg == gait.TRAVEL) | (seg == gait.DESCEND)
            offsets = gait_state.feet - g_arrays.footprints
            inputs.update(gait_feet=offsets, gait_swing=swing.astype(ticks.dtype))
        if cfg.use_imu:
            gyro = sd[jnp.asarray(idx.gyro_adr)] + cfg.noise.gyro * jax.random.normal(k_gyro, (3,))
            g_noisy = gravity + cfg.noise.gravity * jax.random.normal(k_grav, (3,))
            inputs.update(gyro=gyro, gravity=g_noisy / jnp.linalg.norm(g_noisy))
        actor = sim2real.encode_observation(
            jnp,
            self.contract,
            sim2real.ObservationInputs(
                present_ticks=ticks,
                goal_ticks=goal_ticks,
                last_action=action,
                command=cmd,
                phase=phase,
                **inputs,
            ),
        )
        feet_rel = jax.vmap(lambda f: _quat_rotate_inv(quat, f - pos))(feet)
        rnd = info["randomization"]
        privileged = jnp.concatenate(
            [
                actor,
                q,
                qd * 0.1,
                lin_vel,
                ang_vel,
                gravity,
                pos[2:3],
                contact.astype(actor.dtype),
                feet_rel.reshape(-1),
                jnp.stack(
                    [
                        rnd["friction"],
                        rnd["link_mass_scale"],
                        rnd["payload"],
                        rnd["read_delay"] * 100.0,
                    ]
                ),
                info["terrain"] * jnp.array([1.0, 10.0, 10.0]),
            ]
        )

        # Reward terms.
        rc = cfg.reward
        sig = rc.tracking_sigma
        mean_foot_z = jnp.mean(feet[:, 2])
        height = pos[2] - mean_foot_z
        ref = 0.5 * (self.goal_hi + self.goal_lo)
        half = 0.5 * (self.goal_hi - self.goal_lo) * rc.soft_joint_limit
        foot_vel = (feet - info["feet_prev"]) / cfg.ctrl_dt
        first = info["step"] == 0
        terms = {
            "tracking_lin_vel": jnp.exp(-jnp.sum(jnp.square(cmd[:2] - lin_vel[:2])) / sig),
            "tracking_ang_vel": jnp.exp(-jnp.square(cmd[2] - ang_vel[2]) / sig),
            "lin_vel_z": jnp.square(lin_vel[2]),
            "ang_vel_xy": jnp.sum(jnp.square(ang_vel[:2])),
            "orientation": jnp.sum(jnp.square(gravity[:2])),
            "height": jnp.square(height - self.nominal_height),
            "torques": phys["torque_sq"],
            "action": jnp.sum(jnp.square(action)),
            "action_rate": jnp.sum(jnp.square(action - info["last_action"])),
            "joint_limits": jnp.sum(jnp.maximum(jnp.abs(q - ref) - half, 0.0)),
            "feet_slip": jnp.where(
                first, 0.0, jnp.sum(contact * jnp.sum(jnp.square(foot_vel[:, :2]), axis=-1))
            ),
        }
        finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
        tilted = -gravity[2] < math.cos(cfg.max_tilt)
        low = pos[2] - jnp.min(feet[:, 2]) < cfg.min_torso_clearance
        done = tilted | low | ~finite
        terms["termination"] = done.astype(actor.dtype)
        scales = dataclasses.asdict(rc.scales)
        terms = {k: jnp.where(finite, v, 0.0) for k, v in terms.items()}
        reward = cfg.ctrl_dt * sum(scales[k] * v for k, v in terms.items())
        reward = jnp.where(finite, reward, 0.0)

        step = info["step"] + 1
        resample = jnp.mod(step, max(1, int(round(cfg.command.resample_time / cfg.ctrl_dt)))) == 0
        new_info = dict(info)
        new_info.update(
            rng=rng,
            step=step,
            phase=phase,
            last_action=action,
            goal=goal,
            present_ticks=ticks,
            feet_prev=feet,
            command=jnp.where(resample, self.sample_command(k_cmd), cmd),
        )
        if self.residual:
            new_info["gait"] = gait_state
        obs = {
            "state": jnp.where(finite, actor, 0.0),
            "privileged_state": jnp.where(finite, privileged, 0.0),
        }
        metrics = {f"reward/{k}": v for k, v in terms.items()}
        metrics.update(
            {
                "speed_error": jnp.linalg.norm(cmd[:2] - lin_vel[:2]),
                "forward_speed": lin_vel[0],
                "torso_height": height,
                "nan": (~finite).astype(actor.dtype),
                "fall": (tilted | low).astype(actor.dtype),
            }
        )
        return obs, reward, done.astype(actor.dtype), metrics, new_info

    def first_observation(
        self, info: dict[str, Any], phys: dict[str, jax.Array]
    ) -> tuple[dict[str, jax.Array], dict[str, Any], dict[str, jax.Array]]:
        """Observation at the start of an episode (pure): ``(obs, info, zeroed metrics)``.

        ``phys`` is the simulator's state at reset (``read_q`` its joint angles, ``torque_sq``
        zero); only the RNG and the phase clock of ``info`` advance (and, in ``residual`` mode,
        the gait, whose first period ran on this reading).
        """
        obs, _, _, metrics, after = self.observe(
            info, jnp.zeros(self.action_size), info["goal"], phys
        )
        info = dict(info)
        info["rng"] = after["rng"]
        # The observation showed the clock one period on, as the robot's runtime advances it
        # before every observation; the next one must show it two periods on.
        info["phase"] = after["phase"]
        if self.residual:  # the gait's first period ran on this reading, as on the robot
            info["gait"] = after["gait"]
        return obs, info, jax.tree.map(jnp.zeros_like, metrics)


def _set(xp: Any, a: Any, index: np.ndarray, value: Any) -> Any:
    if xp is np:
        a = np.array(a, dtype=float)
        a[index] = value
        return a
    return a.at[index].set(value)


def _set_rows(xp: Any, a: Any, rows: np.ndarray, col: int, value: Any) -> Any:
    if xp is np:
        a = np.array(a, dtype=float)
        a[rows, col] = value
        return a
    return a.at[rows, col].set(value)


def _add_rows(xp: Any, a: Any, rows: np.ndarray, value: Any) -> Any:
    if xp is np:
        a = np.array(a, dtype=float)
        a[rows] += value
        return a
    return a.at[rows].add(value)
