"""HAntR as a MuJoCo model, generated from :mod:`hantr_rl.spec` and the numpy kinematics.

Nothing about the robot's geometry is typed here a second time: every body frame is a D-H frame
of :func:`hantr_rl.kinematics_np.leg_frames` at ``q = 0``, every joint limit comes from Table 4,
every mass from Table 2. Numbers the thesis does not give (the torso's box size, the AX-12A case
size, gearbox friction, ...) are named, documented fields of :class:`ModelOptions`.

Frames and bodies
    ``torso`` (free joint ``root``) has the thesis's R0 as its body frame: origin at the torso
    centre, z up, leg ``l`` at azimuth ``l * 60 deg``. Leg ``l`` is the chain of bodies
    ``coxa_l -> trochanter_l -> femur_l -> tibia_l``; body ``coxa_l`` sits at D-H frame J0,
    ``trochanter_l`` at J1, ``femur_l`` at J2 and ``tibia_l`` at J3 (all at ``q = 0``), and each
    body's hinge joint (same name as the body) turns about that frame's z axis through its
    origin, which is the D-H convention of eq. 3 (``DH_j(q) = Rz(q) DH_j(0)``). Site ``foot_l``
    sits at the kinematic foottip E in ``tibia_l``. Hence for any joint angles the model's
    ``foot_l`` site equals :func:`hantr_rl.kinematics_np.leg_dkt` in the torso frame.

Where the masses sit (thesis 3.1.1, Table 2)
    * The **Coxa servo** is screwed to the torso through the *Servo Facing* ("from the kinematic
      point of view, Coxa servomotor with Servo Facing is part of the torso"): its mass is a
      box geom in ``torso``, standing upright behind J0 on the leg's radial axis.
    * The **Coxa link** is the *Coxa Bracket* alone ("containing no servomotor"); it turns with
      the Coxa horn. Its mass is a small sphere at J0.
    * The **Trochanter link** is the compound of the Trochanter servo and the Femur servo held
      together by the *Trochanter Hoof*, *Hoops* and *Knob* ("compound Trochanter link
      containing actuation for both Trochanter (yaw) and Femur (pitch) joint"); the compound is
      screwed to one side of the Coxa Bracket (the Trochanter servo's horn) and runs in the
      bracket's opening on the other (the Knob). So **both** servos' cases move with the
      Trochanter joint: ``trochanter_l`` carries two servo boxes, the Trochanter servo's on the
      Trochanter axis and the Femur servo's on the Femur axis, and the three small parts.
    * The **Femur link** is the *Femur Clamp*, "attached to the Femur servomotor rotor and Tibia
      servomotor": the Femur servo's horn drives it and the **Tibia servo's case** rides on it,
      with its horn on the Tibia axis (J3).
    * The **Tibia link** is the *Bioloid FP04-F2 Bracket* on the Tibia servo's horn, two *Tibia
      Mounts*, the carbon *Tibia Tube* and the rubber *Tibia Foottip*.

    Each leg servo's case is a box of the AX-12A's outer size (:attr:`ModelOptions.servo_size`)
    centred on its output axis's D-H origin, shifted ``servo_axis_offset`` away from the axis
    towards the link that carries the case (the horn sits near one end of the case). The CAD is
    not published, so these placements are estimates good to about a centimetre. The torso's
    own geom (``torso_geom``) carries what is left of the robot's total mass: body and battery
    pack plates, cells, cabling, hubs, electronics and payload (3.1.2), so that the whole robot
    weighs ``spec.MASS_AS_BUILT`` or ``spec.MASS_AUTONOMOUS`` plus ``extra_payload_kg``. (Table 2
    summed without the optional electronics exceeds the 2.2 kg the thesis weighed by about 40 g;
    the residual absorbs that, the leg parts keep their Table 2 masses.)

Contacts
    Each foot is a sphere of radius ``spec.FOOTTIP_RADIUS`` centred **on E**: the kinematics'
    foottip point is the centre of the rubber half-sphere, so the sole is one radius below E and
    the standing height on flat ground is ``-leg_dkt(q)_z + FOOTTIP_RADIUS``. Feet have priority
    over the terrain, so their friction, ``condim`` and ``solref`` govern every foot contact. The
    default sliding friction is ``tan`` of the thesis's mean 4-DoF slope-balancing angle (Table
    8): those runs ended by slipping, which puts the rubber-floor friction coefficient there.
    ``condim = 3`` (sliding friction only) is the default: the 10 mm rubber sphere has a tiny
    contact patch, so torsional and rolling resistance (``condim`` 4 or 6) are small, and 3 is the
    cheapest in MJX. The Tibia tubes (capsules of the tube's diameter, ``shin_collision``) and the
    hexagonal torso (``torso_geom``, ``torso_collision``) also collide with the terrain, so shin
    strikes on steps and a torso touching down are detected; robot parts do not collide with
    each other (the thesis's gaits never cross legs, and it keeps the contact count small).

Actuators
    ``actuator="motor"`` (default): one torque ``motor`` per joint, ``ctrlrange`` +-stall torque;
    the environment computes the torque with :func:`envs.servo.servo_torque` before each step
    (the AX-12A's torque falls with speed, which MuJoCo's position actuator cannot express).
    ``actuator="position"``: MuJoCo ``position`` actuators (ctrl = goal angle [rad]) with
    ``position_kp``/``position_kv`` and ``forcerange`` +-stall torque, a pure-MuJoCo servo. Both
    are named ``{joint}_{l}_motor``. The joints carry the gearbox: reflected rotor inertia
    (``armature = rotor_inertia * spec.AX12_GEAR_RATIO**2``), Coulomb friction (``frictionloss``)
    and viscous friction (``damping``).

Sensors
    Site ``imu`` at the torso centre carries ``imu_gyro``, ``imu_accel``, ``imu_quat``
    (``framequat``, torso orientation in the world) and ``imu_zaxis`` (``framezaxis``, the
    torso's z axis in the world: ``(0, 0, 1)`` when level); ``torso_vel`` (``velocimeter``) is a
    privileged reading with no counterpart on the robot. ``foot_l_touch`` (``touch``) sums the
    normal force of contacts inside the ``foot_l`` site, a sphere ``touch_margin`` larger than
    the foot.

Terrains
    ``flat``: a plane. ``rough``: a heightfield of smooth value noise, deterministic in
    ``rough_seed``, with a flat pad at the origin so that the ``home`` keyframe stands on it.
    ``slope``: a plane inclined by ``slope_angle`` about the world y axis (rising towards +x).
    ``steps``: a plane and a staircase of boxes rising towards +x, starting ``steps_start`` from
    the origin. ``mixed``: all of them at every curriculum level, only the floor colliding; a
    simulation's ground is chosen by its collision bits. :mod:`envs.terrain` builds them all.

Keyframes
    ``home``: ``q = 0``, torso level at the height at which the feet touch the ground (on the
    slope: tilted with it, at that height along its normal). ``sit``: torso resting on the ground,
    feet on the ground in the Femur-Tibia plane at the smallest radius at which the inverse
    kinematics keeps every joint :data:`SIT_LIMIT_CLEARANCE` inside its Table 4 limits; it is left
    out if no such pose exists (it exists for the defaults).

MJX (``mujoco.mjx``, JAX implementation, as installed with mujoco 4.0.1)
    ``mjx.put_model`` accepts every terrain: MJX collides heightfields with spheres, capsules,
    boxes and meshes (not cylinders, so the torso is a hexagonal-prism *mesh*, which MJX handles
    as a convex hull), and implements ``touch``, ``gyro``, ``accelerometer``, ``framequat``,
    ``framezaxis`` and ``velocimeter`` sensors, joint ``frictionloss``, geom ``priority``, the
    Newton and CG solvers, both friction cones and the ``implicitfast`` integrator. MJX refuses
    geom margins on meshes and heightfields, so no geom has a margin. Heightfield collisions are
    costly in MJX (each one tests a sub-grid of prisms the size of the geom's bounding radius,
    the torso's is large): switch off ``torso_collision`` or ``shin_collision`` for fast MJX
    training on rough terrain. Measured on a 2-core CPU with jax 0.10.2: one jitted
    ``mjx.step`` takes about 1.1 ms on ``flat``, 9.6 ms on ``rough`` with all collisions and
    2.5 ms on ``rough`` without torso and shin collisions.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, NamedTuple

import mujoco
import numpy as np

from envs.servo import DEFAULT_SERVO
from envs.terrain import (
    FLOOR_GEOM,
    GROUP_TERRAIN,
    HFIELD_MAX_SAMPLES,
    ROBOT_BIT,
    STEP_GEOM_PREFIX,
    TERRAIN_BIT,
    TERRAIN_HFIELD,
    TERRAINS,
    add_terrain,
    floor_only,
    rough_terrain_heights,
    slope_quat,
    step_geom_names,
)
from hantr_rl import kinematics_np, poses, spec

__all__ = [
    "ACTUATORS",
    "ACTUATOR_NAMES",
    "CONDIMS",
    "CONES",
    "FLOOR_GEOM",
    "FOOT_GEOM_NAMES",
    "FOOT_SITE_NAMES",
    "FREE_JOINT",
    "GROUP_COLLISION",
    "GROUP_TERRAIN",
    "GROUP_VISUAL",
    "IMU_ACCEL",
    "IMU_GYRO",
    "IMU_QUAT",
    "IMU_SITE",
    "IMU_ZAXIS",
    "INTEGRATORS",
    "JOINT_NAMES",
    "KEY_HOME",
    "KEY_SIT",
    "LEGS",
    "LINK_BODY_NAMES",
    "ModelIndices",
    "ModelOptions",
    "PAYLOADS",
    "SIT_LIMIT_CLEARANCE",
    "SOLVERS",
    "STEP_GEOM_PREFIX",
    "TERRAINS",
    "TERRAIN_HFIELD",
    "TIBIA_TUBE_GEOM_NAMES",
    "TORSO_BODY",
    "TORSO_GEOM",
    "TORSO_MESH",
    "TORSO_VELOCIMETER",
    "TOUCH_SENSOR_NAMES",
    "TRACKING_CAMERA",
    "home_torso_height",
    "make_mj_model",
    "make_mj_spec",
    "mass_budget",
    "model_indices",
    "rough_terrain_heights",
    "sit_joint_angles",
    "step_geom_names",
]

# --------------------------------------------------------------------------------------------
# Names: import these instead of spelling names or indices out
# --------------------------------------------------------------------------------------------
LEGS: Final = tuple(range(spec.NUM_LEGS))
TORSO_BODY: Final = "torso"
FREE_JOINT: Final = "root"
TORSO_GEOM: Final = "torso_geom"
TORSO_MESH: Final = "torso_hexagon"
IMU_SITE: Final = "imu"
IMU_GYRO: Final = "imu_gyro"
IMU_ACCEL: Final = "imu_accel"
IMU_QUAT: Final = "imu_quat"
IMU_ZAXIS: Final = "imu_zaxis"
TORSO_VELOCIMETER: Final = "torso_vel"
TRACKING_CAMERA: Final = "track"

LINK_BODY_NAMES: Final = tuple(tuple(f"{j}_{leg}" for j in spec.JOINT_NAMES) for leg in LEGS)
"""Body names ``[leg][joint]``, e.g. ``LINK_BODY_NAMES[2][1] == "trochanter_2"``."""
JOINT_NAMES: Final = tuple(name for leg in LINK_BODY_NAMES for name in leg)
"""The 24 hinge joints in the canonical leg-major order (index ``4 l + j`` = servo ID, eq. 1)."""
ACTUATOR_NAMES: Final = tuple(f"{name}_motor" for name in JOINT_NAMES)
"""Actuator of each joint, canonical order (both ``motor`` and ``position`` modes)."""
FOOT_SITE_NAMES: Final = tuple(f"foot_{leg}" for leg in LEGS)
"""Site at foottip E of each leg (the foot sphere's centre), also the touch sensor's zone."""
FOOT_GEOM_NAMES: Final = tuple(f"foot_{leg}_geom" for leg in LEGS)
TIBIA_TUBE_GEOM_NAMES: Final = tuple(f"tibia_tube_{leg}" for leg in LEGS)
TOUCH_SENSOR_NAMES: Final = tuple(f"foot_{leg}_touch" for leg in LEGS)
KEY_HOME: Final = "home"
KEY_SIT: Final = "sit"
STAND_HEIGHT: Final = 0.5
"""Torso height of ``stand=True`` [m]: a stretched leg reaches about 0.31 m, so no foot touches."""

PAYLOADS: Final = ("as_built", "autonomous")
ACTUATORS: Final = ("motor", "position")
SOLVERS: Final = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
CONES: Final = {
    "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL,
    "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC,
}
INTEGRATORS: Final = {
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
}
CONDIMS: Final = (1, 3, 4, 6)
"""Contact dimensionalities MuJoCo and MJX both support."""

GROUP_VISUAL: Final = 2
"""Geom group of the robot's mass-carrying, non-colliding geoms."""
GROUP_COLLISION: Final = 1
"""Geom group of the robot's colliding geoms (feet, Tibia tubes, torso)."""


SIT_LIMIT_CLEARANCE: Final = poses.SIT_LIMIT_CLEARANCE
"""Every joint of the ``sit`` pose stays this far inside Table 4's limits [rad]: room for the
servo's regulating error without pressing on a limit."""

# --------------------------------------------------------------------------------------------
# Where Table 2's parts sit: geom kind -> ((part, pieces per leg), ...)
# --------------------------------------------------------------------------------------------
_HALF = 0.5  # the Trochanter's frame parts are shared between its two servo boxes
_GEOM_PARTS: Final[dict[str, tuple[tuple[str, float], ...]]] = {
    # torso
    "coxa_servo": (("servo_ax12a", 1), ("servo_facing", 1)),
    # coxa link
    "coxa_bracket": (("coxa_bracket", 1),),
    # trochanter link: both servos' cases and the parts holding them together
    "trochanter_servo": (
        ("servo_ax12a", 1),
        ("trochanter_hoof", _HALF),
        ("trochanter_hoop", _HALF),
        ("trochanter_knob", _HALF),
    ),
    "femur_servo": (
        ("servo_ax12a", 1),
        ("trochanter_hoof", _HALF),
        ("trochanter_hoop", _HALF),
        ("trochanter_knob", _HALF),
    ),
    # femur link
    "femur_clamp": (("femur_clamp", 1),),
    "tibia_servo": (("servo_ax12a", 1),),
    # tibia link
    "tibia_bracket": (("bioloid_f2_bracket", 1), ("tibia_mount", 2)),
    "tibia_tube": (("tibia_tube", 1),),
    "foot": (("tibia_foottip", 1),),
}
_GEOM_BODY: Final = {
    "coxa_servo": "torso",
    "coxa_bracket": "coxa",
    "trochanter_servo": "trochanter",
    "femur_servo": "trochanter",
    "femur_clamp": "femur",
    "tibia_servo": "femur",
    "tibia_bracket": "tibia",
    "tibia_tube": "tibia",
    "foot": "tibia",
}


def _check_part_assignment() -> None:
    """Every leg part of Table 2 is placed exactly as often as the robot has it."""
    placed: dict[str, float] = {}
    for parts in _GEOM_PARTS.values():
        for part, pieces in parts:
            placed[part] = placed.get(part, 0.0) + pieces * spec.NUM_LEGS
    for part, count in placed.items():
        if not math.isclose(count, spec.PART_COUNT[part]):
            raise AssertionError(f"{part}: placed {count}, Table 2 has {spec.PART_COUNT[part]}")


_check_part_assignment()


def _geom_mass(kind: str) -> float:
    """Mass of one geom of ``kind`` [kg], the sum of its Table 2 parts."""
    return sum(spec.MASS[part] * pieces for part, pieces in _GEOM_PARTS[kind])


# --------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelOptions:
    """Everything :func:`make_mj_model` can vary; validated at construction.

    Attributes:
        payload: ``"as_built"`` (legs, cabling, battery pack: ``spec.MASS_AS_BUILT``) or
            ``"autonomous"`` (with Odroid-XU4 and Li-Poly: ``spec.MASS_AUTONOMOUS``).
        extra_payload_kg: mass added to the torso on top of the preset [kg]; may be negative
            as long as the torso keeps a positive mass.
        terrain: ``"flat"``, ``"rough"``, ``"slope"``, ``"steps"`` or ``"mixed"`` (every kind at
            every level of the ``mixed_*`` tuples; :mod:`envs.terrain`).
        rough_amplitude: peak-to-peak height of the rough terrain [m].
        rough_feature_scale: spacing of the random control points, about the bumps' width [m].
        rough_seed: seed of the rough terrain's numpy generator (same seed, same terrain).
        terrain_size: half extent of the heightfield, and half width of the steps [m].
        hfield_resolution: heightfield grid spacing [m].
        spawn_pad_radius: radius of the flat pad at the origin of the rough terrain [m]; the
            default holds the feet of both keyframes (about 0.2 m and 0.31 m out).
        slope_angle: inclination of the ``slope`` terrain about the world y axis [rad], rising
            towards +x; ``|slope_angle| < pi / 2``.
        step_height: rise of each step [m].
        step_length: run (depth) of each step [m].
        step_count: number of steps.
        steps_start: distance from the origin to the first step's edge [m].
        mixed_slope_angles: ``mixed``: the slope of each level [rad] (as ``slope_angle``).
        mixed_step_heights: ``mixed``: the steps' rise at each level [m].
        mixed_rough_amplitudes: ``mixed``: the rough ground's peak-to-peak height at each
            level [m]; level ``l`` uses seed ``rough_seed + l``. The three have one entry per
            level (:meth:`envs.curriculum.TerrainCurriculum.model_options` gives them).
        actuator: ``"motor"`` (torque, the servo law runs in the environment) or
            ``"position"`` (MuJoCo position actuators).
        position_kp: stiffness of the ``position`` actuators [N m / rad]; default: the
            AX-12A's compliance-slope stiffness :attr:`envs.servo.ServoParams.kp`.
        position_kv: damping of the ``position`` actuators [N m s / rad]; default: the motor's
            back-EMF damping :attr:`envs.servo.ServoParams.back_emf_damping`.
        rotor_inertia: AX-12A rotor inertia at the motor shaft [kg m^2]; the joint's armature
            is this times ``spec.AX12_GEAR_RATIO ** 2`` (about 1e-3 kg m^2). An estimate for
            a motor of the AX-12A's size, not a datasheet value.
        joint_frictionloss: Coulomb friction of the gearbox at the output [N m]; an estimate
            (a few percent of the stall torque) to identify on the robot.
        joint_damping: viscous friction of the gearbox at the output [N m s / rad], on top of
            the servo law's back-EMF damping; an estimate.
        servo_size: AX-12A case width, height, depth [m] (datasheet 32 x 50 x 40 mm); the
            depth runs along the output axis.
        servo_axis_offset: distance from the output axis to the case's centre [m] (the horn
            sits near one end of the case); an estimate, the thesis publishes no CAD.
        tibia_tube_length: length of the carbon Tibia tube, ending at the foottip [m] (thesis
            3.1.1: 160 mm, "approximately twice as long as Femur").
        torso_clearance: gap between the hexagonal torso's side faces and J0 [m]: room for
            the Coxa horn and the Coxa Bracket's base; an estimate.
        torso_half_height: half height of the hexagonal torso [m]; ``None``: its top flush
            with the top of the upright Coxa servos, its bottom mirrored about R0's origin.
        shin_collision: whether the Tibia tubes collide with the terrain.
        torso_collision: whether ``torso_geom`` collides with the terrain.
        foot_friction: sliding, torsional, rolling friction of the feet; the default sliding
            coefficient is ``tan`` of the thesis's 4-DoF slope-balancing angle (it slipped
            there), the others small values for a 10 mm rubber sphere.
        foot_condim: contact dimensionality of the feet, one of 1, 3, 4, 6.
        foot_solref: contact time constant [s] and damping ratio of the feet; MuJoCo's
            default; the time constant must be at least two timesteps.
        terrain_friction: friction of the terrain, used for Tibia and torso contacts.
        touch_margin: how far the ``foot_l`` touch site reaches beyond the foot sphere [m].
        timestep: physics timestep [s].
        integrator: ``"implicitfast"`` (implicit in the joint damping; MJX supports it),
            ``"euler"`` or ``"rk4"``.
        solver: ``"newton"`` or ``"cg"`` (MJX has both, not PGS).
        iterations: constraint solver iterations; 10 is ample for Newton here and keeps MJX
            (whose solver runs a fixed maximum) fast.
        ls_iterations: line-search iterations of the solver.
        cone: friction cone, ``"pyramidal"`` (cheaper in MJX) or ``"elliptic"``.
        impratio: ratio of frictional to normal constraint impedance. MuJoCo's soft contacts
            let a loaded foot creep; above 1, friction is stiffer than the normal force and
            the creep shrinks (measured on the default 0.2 rad slope, feet held at q = 0 by the
            servo law: about 7.7 mm/s at 1, 1.6 mm/s at 10, 0.6 mm/s at 30, pyramidal cone).
        stand: the torso on a stand: welded to the world :data:`STAND_HEIGHT` above the
            ground (both keyframes too), the legs in the air, as for servo identification
            (``hantr-deploy --sysid``, :mod:`envs.replay`).
    """

    payload: str = "as_built"
    extra_payload_kg: float = 0.0
    terrain: str = "flat"
    rough_amplitude: float = 0.04
    rough_feature_scale: float = 0.2
    rough_seed: int = 0
    terrain_size: float = 4.0
    hfield_resolution: float = 0.025
    spawn_pad_radius: float = 0.35
    slope_angle: float = 0.2
    step_height: float = 0.03
    step_length: float = 0.3
    step_count: int = 8
    steps_start: float = 0.5
    mixed_slope_angles: tuple[float, ...] = ()
    mixed_step_heights: tuple[float, ...] = ()
    mixed_rough_amplitudes: tuple[float, ...] = ()
    actuator: str = "motor"
    position_kp: float = float(DEFAULT_SERVO.kp)
    position_kv: float = float(DEFAULT_SERVO.back_emf_damping)
    rotor_inertia: float = 1.5e-8
    joint_frictionloss: float = 0.05
    joint_damping: float = 0.02
    servo_size: tuple[float, float, float] = (0.032, 0.050, 0.040)
    servo_axis_offset: float = 0.0125
    tibia_tube_length: float = 0.160
    torso_clearance: float = 0.010
    torso_half_height: float | None = None
    shin_collision: bool = True
    torso_collision: bool = True
    foot_friction: tuple[float, float, float] = (
        math.tan(spec.THESIS_SLOPE_4DOF[0]),
        0.005,
        0.0001,
    )
    foot_condim: int = 3
    foot_solref: tuple[float, float] = (0.02, 1.0)
    terrain_friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    touch_margin: float = 0.003
    timestep: float = 0.002
    integrator: str = "implicitfast"
    solver: str = "newton"
    iterations: int = 10
    ls_iterations: int = 20
    cone: str = "pyramidal"
    impratio: float = 10.0
    stand: bool = False

    def __post_init__(self) -> None:
        """Validate every option; raise ``ValueError`` naming the option and what is valid."""
        _choice("payload", self.payload, PAYLOADS)
        _choice("terrain", self.terrain, TERRAINS)
        _choice("actuator", self.actuator, ACTUATORS)
        _choice("integrator", self.integrator, tuple(INTEGRATORS))
        _choice("solver", self.solver, tuple(SOLVERS))
        _choice("cone", self.cone, tuple(CONES))
        if self.foot_condim not in CONDIMS or isinstance(self.foot_condim, bool):
            raise ValueError(f"foot_condim must be one of {CONDIMS}, got {self.foot_condim!r}")
        for name in (
            "rough_amplitude",
            "rough_feature_scale",
            "terrain_size",
            "hfield_resolution",
            "step_height",
            "step_length",
            "steps_start",
            "position_kp",
            "tibia_tube_length",
            "touch_margin",
            "timestep",
            "impratio",
        ):
            _number(name, getattr(self, name), low=0.0, low_open=True)
        for name in (
            "spawn_pad_radius",
            "position_kv",
            "rotor_inertia",
            "joint_frictionloss",
            "joint_damping",
            "servo_axis_offset",
            "torso_clearance",
        ):
            _number(name, getattr(self, name), low=0.0)
        _number("extra_payload_kg", self.extra_payload_kg)
        _number("slope_angle", self.slope_angle, low=-math.pi / 2, high=math.pi / 2, open_=True)
        for name in ("rough_seed", "step_count", "iterations", "ls_iterations"):
            _integer(name, getattr(self, name), low=0 if name == "rough_seed" else 1)
        for name in ("shin_collision", "torso_collision", "stand"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        _vector("servo_size", self.servo_size, 3, positive=True)
        _vector("foot_friction", self.foot_friction, 3, positive=True)
        _vector("terrain_friction", self.terrain_friction, 3, positive=True)
        _vector("foot_solref", self.foot_solref, 2, positive=True)
        if self.foot_solref[0] < 2.0 * self.timestep:
            raise ValueError(
                f"foot_solref time constant must be at least 2 * timestep = "
                f"{2.0 * self.timestep} s (MuJoCo would silently clamp it), "
                f"got {self.foot_solref[0]}"
            )
        if self.torso_half_height is not None:
            _number("torso_half_height", self.torso_half_height, low=0.0, low_open=True)
        if self.torso_clearance >= spec.MOUNT_RADIUS:
            raise ValueError(
                f"torso_clearance must be below spec.MOUNT_RADIUS = {spec.MOUNT_RADIUS} m, "
                f"got {self.torso_clearance}"
            )
        if self.tibia_tube_length >= spec.TIBIA_LENGTH:
            raise ValueError(
                f"tibia_tube_length must be below the Tibia length {spec.TIBIA_LENGTH} m, "
                f"got {self.tibia_tube_length}"
            )
        if self.terrain == "mixed":
            self._check_mixed()
        if self.terrain in ("rough", "mixed"):
            if self.hfield_nrow > HFIELD_MAX_SAMPLES:
                raise ValueError(
                    f"hfield_resolution {self.hfield_resolution} m over terrain_size "
                    f"{self.terrain_size} m gives {self.hfield_nrow} samples a side; at most "
                    f"{HFIELD_MAX_SAMPLES} are allowed: coarsen hfield_resolution"
                )
            if self.rough_feature_scale < 2.0 * self.hfield_resolution:
                raise ValueError(
                    f"rough_feature_scale must be at least 2 * hfield_resolution = "
                    f"{2.0 * self.hfield_resolution} m to be resolved, "
                    f"got {self.rough_feature_scale}"
                )
        residual = self.total_mass - _leg_and_coxa_servo_mass()
        if residual <= 0.0:
            raise ValueError(
                f"extra_payload_kg = {self.extra_payload_kg} kg leaves the torso with "
                f"{residual:.4f} kg; it must stay positive"
            )

    def _check_mixed(self) -> None:
        levels = {
            name: getattr(self, name)
            for name in ("mixed_slope_angles", "mixed_step_heights", "mixed_rough_amplitudes")
        }
        sizes = {len(v) for v in levels.values()}
        if sizes == {0} or len(sizes) != 1:
            raise ValueError(
                "terrain='mixed' needs mixed_slope_angles, mixed_step_heights and "
                "mixed_rough_amplitudes with one entry per level each (as "
                f"envs.curriculum.TerrainCurriculum.model_options() gives), got {levels}"
            )
        for name, values in levels.items():
            for v in values:
                if name == "mixed_slope_angles":
                    _number(name, v, low=-math.pi / 2, high=math.pi / 2, open_=True)
                else:
                    _number(name, v, low=0.0, low_open=True)

    @property
    def total_mass(self) -> float:
        """Mass of the whole robot [kg]: the payload preset plus ``extra_payload_kg``."""
        preset = spec.MASS_AS_BUILT if self.payload == "as_built" else spec.MASS_AUTONOMOUS
        return preset + self.extra_payload_kg

    @property
    def armature(self) -> float:
        """Reflected rotor inertia at each joint [kg m^2]."""
        return self.rotor_inertia * spec.AX12_GEAR_RATIO**2

    @property
    def resolved_torso_half_height(self) -> float:
        """Half height of the hexagonal torso [m] (:attr:`torso_half_height` or derived)."""
        if self.torso_half_height is not None:
            return self.torso_half_height
        height = self.servo_size[1]
        return spec.MOUNT_HEIGHT + height / 2.0 - self.servo_axis_offset

    @property
    def hfield_nrow(self) -> int:
        """Heightfield samples a side (rows = columns) for ``terrain="rough"``."""
        return int(round(2.0 * self.terrain_size / self.hfield_resolution)) + 1


def _choice(name: str, value: Any, valid: tuple[str, ...]) -> None:
    if value not in valid:
        raise ValueError(f"{name} must be one of {valid}, got {value!r}")


def _number(
    name: str,
    value: Any,
    *,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
    open_: bool = False,
) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > low if (low_open or open_) else value >= low) and (
            value < high if open_ else value <= high
        )
    if not ok:
        lo = "(" if (low_open or open_) else "["
        hi = ")" if open_ else "]"
        raise ValueError(f"{name} must be a finite number in {lo}{low}, {high}{hi}, got {value!r}")


def _integer(name: str, value: Any, *, low: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def _vector(name: str, value: Any, size: int, *, positive: bool) -> None:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (size,) or not np.all(np.isfinite(arr)) or (positive and np.any(arr <= 0)):
        kind = "positive finite numbers" if positive else "finite numbers"
        raise ValueError(f"{name} must be {size} {kind}, got {value!r}")


def _leg_and_coxa_servo_mass() -> float:
    """Mass of everything but the torso's residual geom: six legs and six Coxa servos [kg]."""
    return spec.NUM_LEGS * sum(_geom_mass(kind) for kind in _GEOM_PARTS)


def _resolve(options: ModelOptions | None, overrides: Mapping[str, Any]) -> ModelOptions:
    valid = {f.name for f in dataclasses.fields(ModelOptions)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown model option(s) {unknown}; valid options: {sorted(valid)}")
    if options is None:
        return ModelOptions(**overrides)
    if not isinstance(options, ModelOptions):
        raise ValueError(f"options must be a ModelOptions, got {type(options).__name__}")
    return dataclasses.replace(options, **overrides)


# --------------------------------------------------------------------------------------------
# Derived figures other code may want
# --------------------------------------------------------------------------------------------
def mass_budget(options: ModelOptions | None = None, /, **overrides: Any) -> dict[str, float]:
    """Masses the model gets [kg]: per body kind (one leg's links), the torso and the total.

    Returns:
        ``{"torso": ..., "torso_residual": ..., "coxa": ..., "trochanter": ..., "femur": ...,
        "tibia": ..., "leg": ..., "total": ...}``; ``torso`` includes the six Coxa servos and
        facings, ``torso_residual`` is the mass of ``torso_geom`` alone, the link entries and
        ``leg`` are per leg.
    """
    opts = _resolve(options, overrides)
    per_body: dict[str, float] = {}
    for kind, body in _GEOM_BODY.items():
        per_body[body] = per_body.get(body, 0.0) + _geom_mass(kind)
    residual = opts.total_mass - _leg_and_coxa_servo_mass()
    links = {name: per_body[name] for name in spec.JOINT_NAMES}
    return {
        "torso": residual + spec.NUM_LEGS * per_body["torso"],
        "torso_residual": residual,
        **links,
        "leg": sum(links.values()),
        "total": opts.total_mass,
    }


def _home_leg_angles() -> np.ndarray:
    """``spec.HOME_JOINT_ANGLES`` as (6, 4) [rad], leg-major."""
    return np.asarray(spec.HOME_JOINT_ANGLES, float).reshape(spec.NUM_LEGS, spec.JOINTS_PER_LEG)


def home_torso_height() -> float:
    """Torso (R0) height above flat ground in the home pose, the feet just touching [m].

    The home pose is ``spec.HOME_JOINT_ANGLES`` (every joint at 0). The kinematic foottip E is
    the centre of the foot sphere, so the sole lies one ``spec.FOOTTIP_RADIUS`` below it:
    ``-leg_dkt(home)_z + FOOTTIP_RADIUS``.
    """
    feet = kinematics_np.body_dkt(_home_leg_angles())
    return float(-np.mean(feet[:, 2]) + spec.FOOTTIP_RADIUS)


def sit_joint_angles(options: ModelOptions | None = None, /, **overrides: Any) -> np.ndarray | None:
    """Joint angles of one leg in the ``sit`` pose, (4,) [rad], or ``None`` if unreachable.

    The torso rests on the ground (its bottom face at z = 0) and the foot sphere touches the
    ground in the leg's radial Femur-Tibia plane (``q0 = 0``, ideal orientation straight down),
    at the smallest radius at which every joint stays :data:`SIT_LIMIT_CLEARANCE` inside the
    Table 4 limits.
    """
    opts = _resolve(options, overrides)
    return poses.sit_leg_angles(-opts.resolved_torso_half_height)


# --------------------------------------------------------------------------------------------
# Geometry helpers (numpy, R0 at q = 0)
# --------------------------------------------------------------------------------------------
_UP: Final = np.array([0.0, 0.0, 1.0])


def _unit(v: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        raise ValueError("degenerate direction in the leg geometry")
    return v / norm


def _perp_unit(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Unit component of ``v`` perpendicular to the unit vector ``axis``."""
    return _unit(v - np.dot(v, axis) * axis)


def _quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> MuJoCo quaternion (w, x, y, z), with w >= 0.

    ``mju_mat2Quat`` picks the sign from the matrix's largest component; where two tie within
    rounding (a femur servo's frame: |x| and |z| equal to 1e-7), the last bits of the matrix, which
    differ between machines, flip the whole quaternion. q and -q are the same rotation, but the
    generated MJCF text (and its staleness test) would differ: the sign is fixed by w instead.
    """
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=float).ravel())
    return -q if q[0] < 0.0 else q


def _local(frame: np.ndarray, point: np.ndarray) -> np.ndarray:
    """``point`` in R0 expressed in the body ``frame`` (4, 4)."""
    return frame[:3, :3].T @ (point - frame[:3, 3])


def _servo_case(
    axis_origin: np.ndarray, axis: np.ndarray, toward: np.ndarray, opts: ModelOptions
) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) and axes (3, 3; columns along width, height, depth) of a servo case in R0.

    The case's depth runs along the output ``axis``; its centre is ``servo_axis_offset`` from
    the axis towards ``toward``, in the plane of the horn through ``axis_origin``.
    """
    height_dir = _perp_unit(toward - axis_origin, axis)
    centre = axis_origin + opts.servo_axis_offset * height_dir
    return centre, np.column_stack([np.cross(height_dir, axis), height_dir, axis])


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------
def make_mj_spec(options: ModelOptions | None = None, /, **overrides: Any) -> mujoco.MjSpec:
    """Build HAntR's :class:`mujoco.MjSpec` (uncompiled) from ``options`` and/or keywords.

    Args:
        options: a :class:`ModelOptions`; ``None`` for the defaults.
        **overrides: :class:`ModelOptions` fields replacing those of ``options``.

    Raises:
        ValueError: an unknown option or an invalid value, naming it and what is valid.
    """
    opts = _resolve(options, overrides)
    s = mujoco.MjSpec()
    s.modelname = "hantr"
    s.compiler.degree = False
    s.compiler.autolimits = True
    _set_simulation_options(s, opts)
    _add_visuals(s)
    add_terrain(s, opts)

    height = STAND_HEIGHT if opts.stand else home_torso_height()
    torso = s.worldbody.add_body(name=TORSO_BODY, pos=[0.0, 0.0, height])
    torso.add_freejoint(name=FREE_JOINT)
    if opts.stand:
        # A weld rather than no free joint: the model keeps its layout (qpos, indices). With
        # the stiffest stable reference (two timesteps) and an impedance near 1 the torso moves
        # by micrometres under swinging legs (MuJoCo's default impedance: millimetres).
        s.add_equality(
            type=mujoco.mjtEq.mjEQ_WELD,
            name1=TORSO_BODY,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            solref=[2.0 * opts.timestep, 1.0],
            solimp=[0.9999, 0.9999, 0.001, 0.5, 2.0],
        )
    _add_torso(s, torso, opts)
    for leg in LEGS:
        _add_leg(s, torso, leg, opts)
    _add_sensors(s)
    _add_keyframes(s, opts)
    return s


def make_mj_model(options: ModelOptions | None = None, /, **overrides: Any) -> mujoco.MjModel:
    """Compile HAntR's :class:`mujoco.MjModel`; arguments as for :func:`make_mj_spec`.

    On the ``mixed`` terrain only the floor collides in the compiled model (the spec has every
    terrain colliding: :func:`envs.terrain.floor_only`).
    """
    opts = _resolve(options, overrides)
    model = make_mj_spec(opts).compile()
    if opts.terrain == "mixed":
        floor_only(model, opts)
    return model


def _set_simulation_options(s: mujoco.MjSpec, opts: ModelOptions) -> None:
    s.option.timestep = opts.timestep
    s.option.integrator = INTEGRATORS[opts.integrator]
    s.option.solver = SOLVERS[opts.solver]
    s.option.cone = CONES[opts.cone]
    s.option.iterations = opts.iterations
    s.option.ls_iterations = opts.ls_iterations
    s.option.impratio = opts.impratio


def _add_visuals(s: mujoco.MjSpec) -> None:
    s.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        width=256,
        height=256,
        rgb1=[0.32, 0.36, 0.40],
        rgb2=[0.22, 0.25, 0.28],
    )
    grid = s.add_material(name="grid", texrepeat=[8.0, 8.0], texuniform=True, reflectance=0.1)
    grid.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    s.worldbody.add_light(name="sun", pos=[0.0, 0.0, 3.0], dir=[0.0, 0.0, -1.0], castshadow=True)


def _robot_collision_kwargs() -> dict[str, Any]:
    return {"contype": ROBOT_BIT, "conaffinity": TERRAIN_BIT, "group": GROUP_COLLISION}


_NO_COLLISION: Final = {"contype": 0, "conaffinity": 0, "group": GROUP_VISUAL}
_SERVO_RGBA: Final = [0.12, 0.12, 0.12, 1.0]
_PRINT_RGBA: Final = [0.85, 0.85, 0.80, 1.0]
_CARBON_RGBA: Final = [0.18, 0.18, 0.20, 1.0]
_RUBBER_RGBA: Final = [0.05, 0.05, 0.05, 1.0]


def _add_torso(s: mujoco.MjSpec, torso: mujoco.MjsBody, opts: ModelOptions) -> None:
    """Hexagonal plate stack (residual mass), six Coxa servos, the IMU site and a camera."""
    apothem = spec.MOUNT_RADIUS - opts.torso_clearance
    circum = apothem / math.cos(spec.LEG_SPACING / 2.0)
    half_h = opts.resolved_torso_half_height
    # Corners between the legs, so that each side face carries one Coxa servo, as the Servo
    # Facings sit on the Body Plates' sides (thesis Fig. 6).
    corners = (np.arange(spec.NUM_LEGS) + 0.5) * spec.LEG_SPACING
    ring = np.stack([circum * np.cos(corners), circum * np.sin(corners)], axis=-1)
    verts = np.concatenate(
        [np.column_stack([ring, np.full(6, -half_h)]), np.column_stack([ring, np.full(6, half_h)])]
    )
    s.add_mesh(name=TORSO_MESH, uservert=verts.ravel().tolist())
    residual = mass_budget(opts)["torso_residual"]
    collide = _robot_collision_kwargs() if opts.torso_collision else _NO_COLLISION
    torso.add_geom(
        name=TORSO_GEOM,
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=TORSO_MESH,
        mass=residual,
        rgba=_PRINT_RGBA,
        friction=list(opts.terrain_friction),
        **collide,
    )
    width, height, depth = opts.servo_size
    for leg in LEGS:
        j0 = kinematics_np.leg_frame(np.zeros(spec.JOINTS_PER_LEG), leg, 0)
        axis = j0[:3, 2]
        # Upright behind its horn: depth inward along the Coxa axis, horn near the case's top.
        centre = j0[:3, 3] - depth / 2.0 * axis - opts.servo_axis_offset * _UP
        rot = np.column_stack([np.cross(_UP, axis), _UP, axis])
        torso.add_geom(
            name=f"coxa_servo_{leg}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=centre,
            quat=_quat(rot),
            size=[width / 2.0, height / 2.0, depth / 2.0],
            mass=_geom_mass("coxa_servo"),
            rgba=_SERVO_RGBA,
            **_NO_COLLISION,
        )
    torso.add_site(name=IMU_SITE, pos=[0.0, 0.0, 0.0], size=[0.01, 0.0, 0.0])
    torso.add_camera(
        name=TRACKING_CAMERA,
        mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
        pos=[0.0, -1.2, 1.0],
        quat=_quat(_look_rotation(np.array([0.0, 1.2, -0.7]))),
    )


def _look_rotation(forward: np.ndarray) -> np.ndarray:
    """Camera axes (columns x, y, z) looking along ``forward`` with world z up in the image."""
    back = -_unit(forward)
    right = _unit(np.cross(_UP, back))
    return np.column_stack([right, np.cross(back, right), back])


def _add_leg(s: mujoco.MjSpec, torso: mujoco.MjsBody, leg: int, opts: ModelOptions) -> None:
    """Bodies at J0..J3, hinges about their z axes, mass geoms, foot, site and actuators."""
    frames = kinematics_np.leg_frames(np.zeros(spec.JOINTS_PER_LEG), leg)  # (5, 4, 4) in R0
    origin = frames[:, :3, 3]
    axis = frames[:, :3, 2]
    foot = origin[spec.JOINTS_PER_LEG]
    width, height, depth = opts.servo_size
    tube_r = spec.TIBIA_TUBE_DIAMETER / 2.0
    tube_top = foot + opts.tibia_tube_length * _unit(origin[spec.TIBIA] - foot)

    parent, parent_frame = torso, np.eye(4)
    bodies = []
    for j, name in enumerate(LINK_BODY_NAMES[leg]):
        rel = np.linalg.inv(parent_frame) @ frames[j]
        body = parent.add_body(name=name, pos=rel[:3, 3], quat=_quat(rel[:3, :3]))
        body.add_joint(
            name=name,
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0.0, 0.0, 1.0],
            range=[float(spec.JOINT_LOWER[j]), float(spec.JOINT_UPPER[j])],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            armature=opts.armature,
            damping=opts.joint_damping,
            frictionloss=opts.joint_frictionloss,
        )
        bodies.append(body)
        parent, parent_frame = body, frames[j]
    coxa, trochanter, femur, tibia = bodies

    def box(
        body: mujoco.MjsBody, frame: np.ndarray, kind: str, centre: np.ndarray, rot: np.ndarray
    ) -> None:
        body.add_geom(
            name=f"{kind}_{leg}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=_local(frame, centre),
            quat=_quat(frame[:3, :3].T @ rot),
            size=[width / 2.0, height / 2.0, depth / 2.0],
            mass=_geom_mass(kind),
            rgba=_SERVO_RGBA,
            **_NO_COLLISION,
        )

    def capsule(
        body: mujoco.MjsBody,
        frame: np.ndarray,
        kind: str,
        a: np.ndarray,
        b: np.ndarray,
        radius: float,
        rgba: list[float],
        collide: bool,
    ) -> None:
        body.add_geom(
            name=f"{kind}_{leg}",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=np.concatenate([_local(frame, a), _local(frame, b)]),
            size=[radius, 0.0, 0.0],
            mass=_geom_mass(kind),
            rgba=rgba,
            **(_robot_collision_kwargs() if collide else _NO_COLLISION),
        )

    coxa.add_geom(
        name=f"coxa_bracket_{leg}",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        pos=[0.0, 0.0, 0.0],
        size=[width / 2.0, 0.0, 0.0],
        mass=_geom_mass("coxa_bracket"),
        rgba=_PRINT_RGBA,
        **_NO_COLLISION,
    )
    tf, ff, bf = frames[spec.TROCHANTER], frames[spec.FEMUR], frames[spec.TIBIA]
    j1, j2, j3 = origin[spec.TROCHANTER], origin[spec.FEMUR], origin[spec.TIBIA]
    box(trochanter, tf, "trochanter_servo", *_servo_case(j1, axis[spec.TROCHANTER], j2, opts))
    box(trochanter, tf, "femur_servo", *_servo_case(j2, axis[spec.FEMUR], j1, opts))
    capsule(femur, ff, "femur_clamp", j2, j3, width / 2.0, _PRINT_RGBA, False)
    box(femur, ff, "tibia_servo", *_servo_case(j3, axis[spec.TIBIA], j2, opts))
    capsule(tibia, bf, "tibia_bracket", j3, tube_top, tube_r, _PRINT_RGBA, False)
    capsule(tibia, bf, "tibia_tube", tube_top, foot, tube_r, _CARBON_RGBA, opts.shin_collision)
    foot_local = _local(bf, foot)
    tibia.add_geom(
        name=FOOT_GEOM_NAMES[leg],
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        pos=foot_local,
        size=[spec.FOOTTIP_RADIUS, 0.0, 0.0],
        mass=_geom_mass("foot"),
        rgba=_RUBBER_RGBA,
        friction=list(opts.foot_friction),
        condim=opts.foot_condim,
        solref=list(opts.foot_solref),
        priority=1,  # the foot's friction, condim and solref govern its contacts
        **_robot_collision_kwargs(),
    )
    tibia.add_site(
        name=FOOT_SITE_NAMES[leg],
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        pos=foot_local,
        size=[spec.FOOTTIP_RADIUS + opts.touch_margin, 0.0, 0.0],
        rgba=[0.9, 0.3, 0.2, 0.3],
    )
    for j, joint in enumerate(LINK_BODY_NAMES[leg]):
        act = s.add_actuator(
            name=ACTUATOR_NAMES[spec.servo_id(leg, j)],
            target=joint,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
        )
        if opts.actuator == "motor":
            act.set_to_motor()
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = [-spec.AX12_STALL_TORQUE, spec.AX12_STALL_TORQUE]
        else:
            act.set_to_position(kp=opts.position_kp, kv=opts.position_kv)
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = [float(spec.JOINT_LOWER[j]), float(spec.JOINT_UPPER[j])]
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-spec.AX12_STALL_TORQUE, spec.AX12_STALL_TORQUE]


def _add_sensors(s: mujoco.MjSpec) -> None:
    site = mujoco.mjtObj.mjOBJ_SITE
    for name, kind in (
        (IMU_GYRO, mujoco.mjtSensor.mjSENS_GYRO),
        (IMU_ACCEL, mujoco.mjtSensor.mjSENS_ACCELEROMETER),
        (IMU_QUAT, mujoco.mjtSensor.mjSENS_FRAMEQUAT),
        (IMU_ZAXIS, mujoco.mjtSensor.mjSENS_FRAMEZAXIS),
        (TORSO_VELOCIMETER, mujoco.mjtSensor.mjSENS_VELOCIMETER),
    ):
        s.add_sensor(name=name, type=kind, objtype=site, objname=IMU_SITE)
    for leg in LEGS:
        s.add_sensor(
            name=TOUCH_SENSOR_NAMES[leg],
            type=mujoco.mjtSensor.mjSENS_TOUCH,
            objtype=site,
            objname=FOOT_SITE_NAMES[leg],
        )


def _add_keyframes(s: mujoco.MjSpec, opts: ModelOptions) -> None:
    """``home`` and (when reachable) ``sit``, on the slope tilted with it."""
    if opts.terrain == "slope":
        quat = slope_quat(opts.slope_angle)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        normal = rot.reshape(3, 3)[:, 2]
    else:
        quat, normal = np.array([1.0, 0.0, 0.0, 0.0]), _UP
    poses = {KEY_HOME: (home_torso_height(), np.asarray(spec.HOME_JOINT_ANGLES, float))}
    q_sit = sit_joint_angles(opts)
    if q_sit is not None:
        poses[KEY_SIT] = (opts.resolved_torso_half_height, np.tile(q_sit, spec.NUM_LEGS))
    for name, (height, q) in poses.items():
        if opts.stand:
            quat, normal, height = np.array([1.0, 0.0, 0.0, 0.0]), _UP, STAND_HEIGHT
        ctrl = q if opts.actuator == "position" else np.zeros_like(q)
        s.add_key(name=name, qpos=np.concatenate([height * normal, quat, q]), ctrl=ctrl)


# --------------------------------------------------------------------------------------------
# Indices
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelIndices:
    """Addresses of HAntR's named elements in a compiled model, canonical leg-major order.

    Attributes:
        joint_id: the 24 hinge joints' ids, (24,).
        qpos_adr: their ``qpos`` addresses, (24,).
        dof_adr: their ``qvel``/``qfrc`` addresses, (24,).
        actuator_id: the joints' actuators, (24,).
        link_body_id: body ids ``[leg, joint]``, (6, 4).
        foot_site_id: ``foot_l`` site ids, (6,).
        foot_geom_id: foot sphere geom ids, (6,).
        tibia_tube_geom_id: Tibia tube geom ids, (6,).
        touch_adr: ``sensordata`` addresses of ``foot_l_touch``, (6,).
        gyro_adr: ``sensordata`` slice addresses of ``imu_gyro``, (3,).
        accel_adr: ``imu_accel`` addresses, (3,).
        quat_adr: ``imu_quat`` addresses (w, x, y, z), (4,).
        zaxis_adr: ``imu_zaxis`` addresses, (3,).
        velocimeter_adr: ``torso_vel`` addresses, (3,).
        torso_body_id: id of ``torso``.
        torso_geom_id: id of ``torso_geom``.
        imu_site_id: id of ``imu``.
        free_qpos_adr: first ``qpos`` address of the free joint (position 3, quaternion 4).
        free_dof_adr: first ``qvel`` address of the free joint (linear 3, angular 3).
    """

    joint_id: np.ndarray
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    actuator_id: np.ndarray
    link_body_id: np.ndarray
    foot_site_id: np.ndarray
    foot_geom_id: np.ndarray
    tibia_tube_geom_id: np.ndarray
    touch_adr: np.ndarray
    gyro_adr: np.ndarray
    accel_adr: np.ndarray
    quat_adr: np.ndarray
    zaxis_adr: np.ndarray
    velocimeter_adr: np.ndarray
    torso_body_id: int
    torso_geom_id: int
    imu_site_id: int
    free_qpos_adr: int
    free_dof_adr: int


class TibiaEnds(NamedTuple):
    """What a change of each Tibia's length moves, in the Tibia bodies' frames.

    The foot (its site and sphere) and the tube that ends at it move together along the
    knee-to-foot direction (a tube left behind pokes past a shortened foot and touches the
    floor). The environment's domain randomisation and the slope experiment both use it: add
    :meth:`geom_shift` to the ``geom_rows`` of ``geom_pos`` and :meth:`site_shift` to the
    ``site_rows`` of ``site_pos``.

    Attributes:
        geom_rows: foot sphere geom ids, then tube geom ids, (12,).
        site_rows: foot site ids, (6,).
        direction: unit knee-to-foot direction of each leg in its Tibia frame, (6, 3).
    """

    geom_rows: np.ndarray
    site_rows: np.ndarray
    direction: np.ndarray

    def site_shift(self, xp: Any, delta: Any) -> Any:
        """Offsets (6, 3) [m] of the foot sites for Tibias longer by ``delta`` (6,) [m]."""
        return xp.asarray(self.direction) * delta[:, None]

    def geom_shift(self, xp: Any, delta: Any) -> Any:
        """Offsets (12, 3) [m] of the foot spheres and tubes for Tibias longer by ``delta``."""
        shift = self.site_shift(xp, delta)
        return xp.concatenate([shift, shift], axis=0)


def tibia_ends(model: mujoco.MjModel, idx: ModelIndices) -> TibiaEnds:
    """The :class:`TibiaEnds` of a compiled HAntR model."""
    pos = np.asarray(model.site_pos[idx.foot_site_id], dtype=float)
    return TibiaEnds(
        geom_rows=np.concatenate([idx.foot_geom_id, idx.tibia_tube_geom_id]),
        site_rows=np.asarray(idx.foot_site_id),
        direction=pos / np.linalg.norm(pos, axis=-1, keepdims=True),
    )


def _ids(model: mujoco.MjModel, obj: mujoco.mjtObj, names: tuple[str, ...]) -> np.ndarray:
    out = np.array([mujoco.mj_name2id(model, obj, n) for n in names], dtype=np.int64)
    missing = [n for n, i in zip(names, out, strict=True) if i < 0]
    if missing:
        raise ValueError(f"model has no {obj.name[6:].lower()} named {missing}")
    return out


def _sensor_span(model: mujoco.MjModel, name: str) -> np.ndarray:
    sid = int(_ids(model, mujoco.mjtObj.mjOBJ_SENSOR, (name,))[0])
    adr = int(model.sensor_adr[sid])
    return np.arange(adr, adr + int(model.sensor_dim[sid]))


def model_indices(model: mujoco.MjModel) -> ModelIndices:
    """Look up every named element of a HAntR model; raises ``ValueError`` if one is missing."""
    joint_id = _ids(model, mujoco.mjtObj.mjOBJ_JOINT, JOINT_NAMES)
    touch = _ids(model, mujoco.mjtObj.mjOBJ_SENSOR, TOUCH_SENSOR_NAMES)
    free = int(_ids(model, mujoco.mjtObj.mjOBJ_JOINT, (FREE_JOINT,))[0])
    flat_links = tuple(n for leg in LINK_BODY_NAMES for n in leg)
    return ModelIndices(
        joint_id=joint_id,
        qpos_adr=model.jnt_qposadr[joint_id].astype(np.int64),
        dof_adr=model.jnt_dofadr[joint_id].astype(np.int64),
        actuator_id=_ids(model, mujoco.mjtObj.mjOBJ_ACTUATOR, ACTUATOR_NAMES),
        link_body_id=_ids(model, mujoco.mjtObj.mjOBJ_BODY, flat_links).reshape(
            spec.NUM_LEGS, spec.JOINTS_PER_LEG
        ),
        foot_site_id=_ids(model, mujoco.mjtObj.mjOBJ_SITE, FOOT_SITE_NAMES),
        foot_geom_id=_ids(model, mujoco.mjtObj.mjOBJ_GEOM, FOOT_GEOM_NAMES),
        tibia_tube_geom_id=_ids(model, mujoco.mjtObj.mjOBJ_GEOM, TIBIA_TUBE_GEOM_NAMES),
        touch_adr=model.sensor_adr[touch].astype(np.int64),
        gyro_adr=_sensor_span(model, IMU_GYRO),
        accel_adr=_sensor_span(model, IMU_ACCEL),
        quat_adr=_sensor_span(model, IMU_QUAT),
        zaxis_adr=_sensor_span(model, IMU_ZAXIS),
        velocimeter_adr=_sensor_span(model, TORSO_VELOCIMETER),
        torso_body_id=int(_ids(model, mujoco.mjtObj.mjOBJ_BODY, (TORSO_BODY,))[0]),
        torso_geom_id=int(_ids(model, mujoco.mjtObj.mjOBJ_GEOM, (TORSO_GEOM,))[0]),
        imu_site_id=int(_ids(model, mujoco.mjtObj.mjOBJ_SITE, (IMU_SITE,))[0]),
        free_qpos_adr=int(model.jnt_qposadr[free]),
        free_dof_adr=int(model.jnt_dofadr[free]),
    )
