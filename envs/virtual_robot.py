"""A virtual HAntR on a pseudo-terminal: the virtual servo bus driven by the MuJoCo model.

:class:`MujocoBackend` implements :class:`deploy.virtual_bus.ServoBackend` over the MJCF model
of :mod:`envs.hantr_model`: goals written on the bus become the goals of the AX-12A torque law
(:func:`envs.servo.servo_torque`), applied before every physics step; Present Position, Speed,
Load and Temperature come from the simulation. Time is the wall clock: the bus calls
:meth:`MujocoBackend.step` with the wall time elapsed before each instruction it serves, and the
backend integrates that many physics steps (falling behind, and counting it, only when the CPU
cannot keep up). :class:`deploy.virtual_bus.VirtualBus` does the rest: the control table, the
instructions, fault injection and the wire time (10 bits a byte at the bus baud, each servo's
Return Delay Time, the USB adapter latency).

With ``imu=True`` the robot also carries a virtual Xsens MTi-30 (``deploy.virtual_imu``'s
``VirtualMti``) on a second pty: :class:`MujocoAttitude` samples the torso's orientation, angular
velocity and acceleration (the ``imu`` site's ``framequat``, ``gyro`` and ``accelerometer``
sensors, torso frame) whenever the MTi's rate says a sample is due, and the MTi sends them in
its own sensor frame (:data:`deploy.imu.MTI_TO_TORSO`), so the runtime reads the simulated torso
through the real protocol's bytes.

``python -m envs.virtual_robot`` prints the pty's device path as the first line of stdout (with
``--imu`` the MTi's as the second), serves until SIGINT or SIGTERM, then prints the torso's final
pose as one JSON line on stderr; ``--pose-log FILE`` also records the torso pose as CSV while it
runs. The fault options are those of ``python -m deploy.virtual_bus``.

Lives in ``envs/`` because it imports mujoco; nothing in ``deploy/`` imports it.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import mujoco
import numpy as np

from deploy import protocol as p
from deploy import virtual_bus as vb
from deploy import virtual_imu as vi
from deploy import xbus
from deploy.imu import quaternion_to_matrix
from envs import hantr_model, terrain
from envs.servo import (
    DEFAULT_SERVO,
    ServoCalibration,
    ServoParams,
    read_calibration,
    servo_torque,
    torque_across_write,
)
from hantr_rl import spec

MAX_LAG: Final = 0.25
"""Most wall time one :meth:`MujocoBackend.step` simulates [s]; beyond it the simulation falls
behind (counted in :attr:`MujocoBackend.lag`) rather than stalling the bus for seconds."""
POSE_LOG_PERIOD: Final = 0.05
"""Interval of ``--pose-log`` rows, and at which the CLI advances an idle simulation [s]."""


class MujocoBackend(vb.ServoBackend):
    """HAntR's 24 servos as the AX-12A torque law on the MuJoCo model, in real time.

    Args:
        initial: keyframe to start in: ``"sit"`` (the robot as it is powered on, torso down) or
            ``"home"``.
        servo: AX-12A torque-law parameters (its ``voltage`` is also the reported supply).
        ambient: temperature of a cold servo [deg C].
        idle_heating: temperature rise of a powered servo holding no load [deg C].
        load_heating: extra rise at stall torque, proportional to the load [deg C].
        thermal_time_constant: first-order time constant of the temperature [s].
        **model_options: :class:`envs.hantr_model.ModelOptions` fields (terrain, payload, ...).
    """

    def __init__(
        self,
        *,
        initial: str = "sit",
        servo: ServoParams = DEFAULT_SERVO,
        ambient: float = 25.0,
        idle_heating: float = 10.0,
        load_heating: float = 40.0,
        thermal_time_constant: float = 600.0,
        **model_options: Any,
    ) -> None:
        if model_options.get("actuator", "motor") != "motor":
            raise ValueError("the virtual robot needs actuator='motor': it applies the servo law")
        self.model = hantr_model.make_mj_model(**model_options)
        self.data = mujoco.MjData(self.model)
        self.idx = hantr_model.model_indices(self.model)
        key = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, initial)
        if key < 0:
            raise ValueError(f"initial must name a keyframe ('sit' or 'home'), got {initial!r}")
        mujoco.mj_resetDataKeyframe(self.model, self.data, key)
        mujoco.mj_forward(self.model, self.data)
        self.servo = servo
        self.timestep = float(self.model.opt.timestep)
        q = self.data.qpos[self.idx.qpos_adr].copy()
        self._target = q.copy()  # the goal written on the bus [rad]
        self._goal = q.copy()  # the servo's internal goal, slewed at the moving speed [rad]
        # A goal written inside the physics step not yet integrated: the goal before it, and
        # the share of that step it still acts for (1: no write inside).
        self._before = q.copy()
        self._share = np.ones(spec.NUM_JOINTS)
        self._speed = np.full(spec.NUM_JOINTS, math.inf)  # Moving Speed 0: no speed control
        self._torque_on = np.zeros(spec.NUM_JOINTS, dtype=bool)
        self._tau = np.zeros(spec.NUM_JOINTS)
        self._temp = np.full(spec.NUM_JOINTS, float(ambient))
        self.ambient = ambient
        self.idle_heating = idle_heating
        self.load_heating = load_heating
        self.thermal_time_constant = thermal_time_constant
        self._carry = 0.0
        self.lag = 0.0
        """Wall time not simulated because the CPU could not keep up [s]."""
        self.sim_time = 0.0
        """Simulated time since construction [s]."""
        self.max_steps = int(math.ceil(MAX_LAG / self.timestep))

    # -- ServoBackend ------------------------------------------------------------------------------
    @property
    def num_servos(self) -> int:
        """24."""
        return spec.NUM_JOINTS

    def step(self, dt: float) -> None:
        """Integrate ``dt`` seconds of wall time in physics steps of the model's timestep."""
        if dt <= 0:
            return
        total = dt + self._carry
        n = int(total / self.timestep)
        self._carry = total - n * self.timestep
        if n > self.max_steps:
            self.lag += (n - self.max_steps) * self.timestep
            n = self.max_steps
        if n == 0:  # less than a physics step: carried (the bus asks once per servo it reads)
            return
        m, d, idx = self.model, self.data, self.idx
        reach = self._speed * self.timestep
        stall = self.servo.stall_torque * self.servo.voltage_scale
        for k in range(n):
            self._goal += np.clip(self._target - self._goal, -reach, reach)
            q = d.qpos[idx.qpos_adr]
            qd = d.qvel[idx.dof_adr]
            if k == 0:  # the step a goal may have been written inside: split as the write did
                before = np.where(self._share < 1.0, self._before, self._goal)
                tau = torque_across_write(before, self._goal, self._share, q, qd, self.servo)
                self._share[:] = 1.0
            else:
                tau = servo_torque(self._goal, q, qd, self.servo)
            self._tau = np.where(self._torque_on, tau, 0.0)
            d.ctrl[idx.actuator_id] = self._tau
            mujoco.mj_step(m, d)
        elapsed = n * self.timestep
        self.sim_time += elapsed
        load = np.abs(self._tau) / stall
        target = self.ambient + self._torque_on * (self.idle_heating + self.load_heating * load)
        self._temp += (target - self._temp) * (
            1.0 - math.exp(-elapsed / self.thermal_time_constant)
        )

    def set_goal(self, index: int, position: float, speed: float) -> None:
        """Goal [rad] at up to ``speed`` [rad/s], as written to Goal Position / Moving Speed.

        A ``speed`` at or above the no-load speed is no speed control: Moving Speed 0, the
        factory value the runtime keeps ("0 means no speed control", ``spec.AX12_SPEED_UNIT``),
        which the virtual bus passes on as the no-load speed. The torque law then acts on the
        new goal at once, as in the simulator (:mod:`envs.servo`); slewing it at the no-load
        speed made the regulating errors of a leg swinging at 3.9 rad/s 9 to 13 % larger than
        the simulator's (``tests/test_sim_vs_runtime.py``).

        It acts from the write's instant: the physics step it falls in holds the old goal for
        the share of the step before it (:func:`envs.servo.torque_across_write`). Acting from
        that step's start made every goal act up to a step (2 ms) early, by the same amount for
        stretches of a run, which the servo identification read as read delay (docs/sysid.md).
        """
        if self._share[index] >= 1.0:  # the first write inside the step not yet integrated
            self._before[index] = self._goal[index]
            self._share[index] = self._carry / self.timestep
        self._target[index] = position
        self._speed[index] = speed if speed < spec.AX12_NO_LOAD_SPEED else math.inf

    def goal(self, index: int) -> float:
        """The goal written on the bus [rad]."""
        return float(self._target[index])

    def set_torque_enable(self, index: int, enabled: bool) -> None:
        """Motor on (the torque law acts) or off (no torque: the joint is free)."""
        if enabled and not self._torque_on[index]:
            # The firmware starts tracking from the goal register, without a slew from afar.
            self._goal[index] = self._target[index]
        self._torque_on[index] = enabled

    def torque_enabled(self, index: int) -> bool:
        """Whether the motor is on."""
        return bool(self._torque_on[index])

    def present(self, index: int) -> vb.PresentState:
        """Simulated angle, velocity, load fraction, temperature and supply of servo ``index``.

        The angle is the one at the asking instant: the last physics step's, carried forward by
        its velocity over the wall time not yet integrated (up to one timestep), as the
        simulator interpolates its readings to the bus schedule's instants
        (:func:`deploy.schedule.read_weights`). The last step's angle alone is on average half
        a timestep (1 ms) old: with it, the residual policy's torso z std through the runtime
        was 8 % above the simulator's, with the carried angle 1 % (docs/robot.md).
        """
        d, idx = self.data, self.idx
        stall = self.servo.stall_torque * self.servo.voltage_scale
        qd = float(d.qvel[idx.dof_adr[index]])
        return vb.PresentState(
            position=float(d.qpos[idx.qpos_adr[index]]) + qd * self._carry,
            velocity=qd,
            load=float(np.clip(self._tau[index] / stall, -1.0, 1.0)),
            temperature=float(self._temp[index]),
            voltage=float(self.servo.voltage),
        )

    def set_present_position(self, index: int, position: float) -> None:
        """Put joint ``index`` at ``position`` [rad] at rest."""
        self.data.qpos[self.idx.qpos_adr[index]] = position
        self.data.qvel[self.idx.dof_adr[index]] = 0.0
        mujoco.mj_forward(self.model, self.data)

    # -- for tests -------------------------------------------------------------------------------
    def torso_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Torso position in the world (3,) [m] and orientation quaternion (w, x, y, z) (4,)."""
        a = self.idx.free_qpos_adr
        return self.data.qpos[a : a + 3].copy(), self.data.qpos[a + 3 : a + 7].copy()

    def torso_up(self) -> float:
        """Vertical component of the torso's z axis: 1 when level, below 0 upside down."""
        _, q = self.torso_pose()
        w, x, y, _z = q / np.linalg.norm(q)
        return float(1.0 - 2.0 * (x * x + y * y))


class VirtualRobot:
    """A :class:`deploy.virtual_bus.VirtualBus` over a :class:`MujocoBackend`, and maybe an MTi.

    Args:
        backend: the simulated robot; a default :class:`MujocoBackend` if None.
        imu: also serve a virtual MTi-30 reading the simulated torso (:attr:`imu`).
        imu_baud: the virtual MTi's serial speed [bit/s].
        **bus_options: :class:`deploy.virtual_bus.VirtualBus` arguments (baud, usb_latency,
            faults, bulk_read, angle_limits, seed, read_latency, record_timing).
    """

    def __init__(
        self,
        backend: MujocoBackend | None = None,
        *,
        imu: bool = False,
        imu_baud: float = xbus.DEFAULT_BAUD,
        **bus_options: Any,
    ) -> None:
        self.backend = backend if backend is not None else MujocoBackend()
        self.bus = vb.VirtualBus(backend=self.backend, **bus_options)
        self.imu = vi.VirtualMti(MujocoAttitude(self), baud=imu_baud) if imu else None
        """The virtual MTi, or None."""

    def start(self) -> str:
        """Serve from threads (the MTi's too); return the servo bus's device path."""
        if self.imu is not None:
            self.imu.start()
        return self.bus.start()

    @property
    def imu_path(self) -> str | None:
        """The virtual MTi's device path while it serves, else None."""
        return None if self.imu is None else self.imu.path

    def stop(self) -> None:
        """Stop serving."""
        if self.imu is not None:
            self.imu.stop()
        self.bus.stop()

    def __enter__(self) -> VirtualRobot:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def torso_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Torso position (3,) [m] and quaternion (4,), consistent with the bus's last step."""
        with self.bus.lock:
            # Any peek advances the simulation to now, as an instruction arriving would.
            self.bus.peek(spec.SERVO_IDS[0], p.PRESENT_POSITION)
            return self.backend.torso_pose()


class MujocoAttitude:
    """The simulated torso as a virtual MTi's attitude source (``deploy.virtual_imu``).

    Reads the ``imu`` site's sensors, whose frame is the torso's: ``imu_quat`` (the torso in the
    world, which stands for the ENU frame: z up), ``imu_gyro`` and ``imu_accel`` (specific force,
    +g up at rest, as the MTi's accelerometer). Sampling first advances the simulation to now
    under the bus lock, as an instruction on the servo bus would.
    """

    def __init__(self, robot: VirtualRobot) -> None:
        self.robot = robot

    def attitude(self, t: float) -> vi.Attitude:
        """The torso now (``t`` is not needed: the simulation runs on the wall clock)."""
        robot, idx = self.robot, self.robot.backend.idx
        with robot.bus.lock:
            robot.bus.peek(spec.SERVO_IDS[0], p.PRESENT_POSITION)  # advance to now
            sd = robot.backend.data.sensordata
            q = sd[np.asarray(idx.quat_adr)].copy()
            gyro = sd[np.asarray(idx.gyro_adr)].copy()
            acc = sd[np.asarray(idx.accel_adr)].copy()
        return vi.Attitude(quaternion_to_matrix(q / np.linalg.norm(q)), gyro, acc)


def calibrated_servos(cal: ServoCalibration) -> tuple[dict[str, Any], float]:
    """What a servo calibration sets on the virtual robot.

    Returns:
        :class:`MujocoBackend`'s servo keywords (``servo``, ``joint_frictionloss``,
        ``joint_damping``) and the servos' extra read latency [s]: the calibration's read
        delay, which the simulator applies too, so the virtual robot is the same robot on both
        counts (its jitter is not modelled).

    Raises:
        ValueError: a negative read delay (a virtual servo cannot sample before the read
            arrives).
    """
    if cal.read_delay < 0:
        raise ValueError(
            f"read_delay {cal.read_delay * 1e3:.2f} ms is negative, and a virtual servo cannot"
            " sample before the read arrives; set it to 0 or more"
        )
    servo = dict(
        servo=cal.servo_params(),
        joint_frictionloss=cal.joint_frictionloss,
        joint_damping=cal.joint_damping,
    )
    return servo, cal.read_delay


def build_parser() -> Any:
    """The CLI's parser: the virtual bus's options plus the simulation's."""
    ap = vb.build_parser()
    ap.prog = "python -m envs.virtual_robot"
    ap.description = (
        "Serve a MuJoCo-simulated HAntR (24 AX-12A servos) on a pseudo-terminal; the first line"
        " of stdout is its device path, the torso's final pose goes to stderr as JSON."
    )
    ap.add_argument("--terrain", choices=terrain.KINDS, default="flat")
    ap.add_argument("--initial", choices=("sit", "home"), default="sit", help="starting keyframe")
    ap.add_argument("--pose-log", type=Path, default=None, help="CSV of the torso pose over time")
    ap.add_argument(
        "--stand", action="store_true", help="the torso on a stand, legs in the air (sysid)"
    )
    ap.add_argument(
        "--servo-json",
        type=Path,
        default=None,
        help="servos, joint friction and read delay from a calibration file (python -m"
        " training.sysid's format) instead of the datasheet's: e.g. the hidden truth of a sysid"
        " test; its read delay adds to --read-latency-ms (its jitter is not modelled)",
    )
    ap.add_argument(
        "--timing-log",
        type=Path,
        default=None,
        help="at exit, write when each servo really sampled and took its goals (.npz, the"
        " truth of a fitted read delay: envs.replay.measured_read_delay)",
    )
    ap.add_argument(
        "--read-latency-ms",
        type=float,
        default=0.0,
        help="the servos sample their position this long after a read arrives [ms]",
    )
    return ap  # --imu (from the virtual bus's parser) serves an MTi reading the simulated torso


def main(argv: Sequence[str] | None = None) -> int:
    """Run the virtual robot until SIGINT or SIGTERM."""
    ap = build_parser()
    args = ap.parse_args(argv)
    faults = vb.faults_from_args(ap, args)
    if args.imu_attitude is not None:
        ap.error("--imu-attitude is the kinematic bus's: this MTi reads the simulated torso")
    if not args.read_latency_ms >= 0:
        ap.error(f"--read-latency-ms must be >= 0, got {args.read_latency_ms}")
    servo: dict[str, Any] = {}
    read_latency = args.read_latency_ms * 1e-3
    if args.servo_json is not None:
        try:
            servo, delay = calibrated_servos(read_calibration(args.servo_json))
        except ValueError as exc:
            ap.error(f"--servo-json {args.servo_json}: {exc}")
        read_latency += delay
    robot = VirtualRobot(
        MujocoBackend(initial=args.initial, terrain=args.terrain, stand=args.stand, **servo),
        read_latency=read_latency,
        imu=args.imu,
        bulk_read=not args.no_bulk_read,
        baud=args.baud,
        usb_latency=args.usb_latency_ms * 1e-3,
        faults=faults,
        angle_limits=args.angle_limits,
        seed=args.seed,
        record_timing=args.timing_log is not None,
    )
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    path = robot.start()
    print(path, flush=True)
    if robot.imu_path is not None:
        print(robot.imu_path, flush=True)
    log = open(args.pose_log, "w", buffering=1) if args.pose_log else None  # noqa: SIM115
    t0 = time.monotonic()
    try:
        if log is not None:
            log.write("t,x,y,z,qw,qx,qy,qz\n")
        while not stop.wait(POSE_LOG_PERIOD):
            # Reading the pose advances the simulation, so it runs in real time while the bus
            # is idle too, and lag counts only what a starved CPU could not simulate.
            pos, quat = robot.torso_pose()
            if log is not None:
                log.write(",".join(f"{v:.5f}" for v in (time.monotonic() - t0, *pos, *quat)) + "\n")
    finally:
        pos, quat = robot.torso_pose()
        stats = robot.bus.stats
        robot.stop()
        if log is not None:
            log.close()
        if args.timing_log is not None:
            robot.bus.timing.save(args.timing_log)
        print(
            json.dumps(
                {
                    "torso_position": [round(float(v), 5) for v in pos],
                    "torso_quaternion": [round(float(v), 5) for v in quat],
                    "sim_time": round(robot.backend.sim_time, 3),
                    "lag": round(robot.backend.lag, 3),
                    "instructions": stats.instructions,
                    "replies": stats.replies,
                }
            ),
            file=sys.stderr,
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
