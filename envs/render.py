"""Offscreen rendering of HAntR rollouts to an animated GIF (or MP4), and open-loop demo motions.

    python -m envs.render --out out/rollout.gif [--terrain rough] [--seconds 6]
        [--command 0.2,0,0] [--policy tripod|tripod-non-adaptive|standing|sine|tripod-sine]
        [--bundle deploy/pretrained/default] [--width 480 --height 360]
        [--fps 25] [--camera free|track] [--seed 0] [--set key=value ...]

runs one environment of the CPU backend (:class:`envs.batch_env.BatchLocomotion`) under a policy,
renders the rollout with :class:`mujoco.Renderer` and writes the animation atomically (a temporary
file in the target folder, renamed when complete: a reader never sees half a file). It prints the
path and how far the torso travelled.

Pieces reusable for any policy's rollout, on either backend:

- :func:`record_rollout` runs a :class:`~envs.batch_env.BatchLocomotion` under a :data:`Policy`
  and returns a :class:`Trajectory` (one simulation's ``qpos`` per control step and its model);
- :func:`render_frames` renders ``qpos`` rows of a HAntR model, e.g. an MJX rollout's
  ``state.pipeline_state.qpos`` stacked over time;
- :func:`render_rollout` does both (or only the second, given a trajectory or a ``qpos`` array)
  and writes the file with :func:`write_animation`.

``--bundle DIR`` renders an exported policy bundle instead (:class:`BundlePolicy`: the robot's
own numpy network, on the task its contract describes, :func:`envs.contract_task.task_config`),
e.g. the pre-trained ``deploy/pretrained/default``.

Policies (:func:`demo_policy`): ``tripod`` (the default) and ``tripod-non-adaptive`` run the
thesis's seamless tripod gait (:mod:`envs.gait_policy`) in the command's direction; the demo
motions below show something simpler. They are open-loop foot trajectories around the home
pose, turned into actions through the numpy inverse kinematics
(:func:`hantr_rl.kinematics_np.body_ikt`; ideal orientation straight down, so Coxa stays at 0
and the Trochanter yaw swings the foot while Femur and Tibia lift it):

- ``standing``: zero action, the home pose;
- ``sine``: all six feet move down and up together, so the torso bobs in place;
- ``tripod-sine``: an alternating-tripod stepping *visual demo* (legs 0, 2, 4 in antiphase with
  1, 3, 5; sinusoidal swing, half-sine lift) whose stride follows the velocity command. It is not
  the thesis's tripod gait (no foot-strike detection, no body trajectory, no duty factor) and is
  not meant to be one.

Offscreen OpenGL: MuJoCo picks its GL backend from ``MUJOCO_GL`` when ``mujoco`` is first
imported. Imported before ``mujoco``, this module sets ``MUJOCO_GL=osmesa`` (Debian package
``libosmesa6``) when it is unset and there is no display, or ``egl`` if only libEGL is installed.
If ``mujoco`` was imported earlier without a usable backend, creating the renderer raises
:class:`OffscreenGLError` saying what to set.
"""

from __future__ import annotations

import ctypes.util
import os
import sys


def _select_offscreen_gl() -> str | None:
    """Set ``MUJOCO_GL`` for headless rendering if it is unset and still takes effect.

    Returns:
        The backend chosen, or ``None`` if left to MuJoCo (set already, a display exists, not
        Linux, or ``mujoco`` already imported, when a change would be silently ignored).
    """
    if os.environ.get("MUJOCO_GL") or not sys.platform.startswith("linux"):
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None  # MuJoCo's default (GLFW) renders offscreen through the display
    if "mujoco" in sys.modules:
        return None
    has_osmesa = ctypes.util.find_library("OSMesa") is not None
    backend = "egl" if not has_osmesa and ctypes.util.find_library("EGL") else "osmesa"
    os.environ["MUJOCO_GL"] = backend
    return backend


_select_offscreen_gl()

# The imports below must follow the GL selection: mujoco reads MUJOCO_GL when first imported.
import abc  # noqa: E402
import argparse  # noqa: E402
import copy  # noqa: E402
import math  # noqa: E402
from collections.abc import Callable, Mapping, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Final  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from deploy.cli import parse_command  # noqa: E402
from envs import hantr_model, terrain  # noqa: E402
from envs.batch_env import BatchLocomotion  # noqa: E402
from envs.contract_task import check_contract, policy_action, task_config  # noqa: E402
from envs.locomotion import Locomotion, LocomotionConfig, default_config  # noqa: E402
from hantr_rl import kinematics_np, metrics, spec  # noqa: E402
from hantr_rl.atomic import atomic_path  # noqa: E402
from hantr_rl.config import override, parse_overrides  # noqa: E402

__all__ = [
    "CAMERA_FREE",
    "DEMO_POLICIES",
    "BodyBobDemo",
    "BundlePolicy",
    "OffscreenGLError",
    "Policy",
    "RenderResult",
    "StandingDemo",
    "Trajectory",
    "TripodSineDemo",
    "demo_policy",
    "main",
    "record_rollout",
    "render_frames",
    "render_rollout",
    "torso_displacement",
    "write_animation",
]

Policy = Callable[[Mapping[str, np.ndarray], float], np.ndarray]
"""A policy for :func:`record_rollout`: ``(obs, t) -> actions``.

``obs`` is the environment's observation dict (``state`` (N, S), ``privileged_state`` (N, P)),
``t`` the time since the reset [s]; it returns (N, A) actions in [-1, 1]. A trained policy
ignores ``t``; the open-loop demos use only ``t``."""

DEMO_POLICIES: Final = ("standing", "sine", "tripod-sine")
GAIT_POLICIES: Final = {"tripod": "adaptive", "tripod-non-adaptive": "non_adaptive"}
"""The thesis's seamless tripod gait (:mod:`hantr_rl.gait`), with Table 6 strike detection or
without; they send absolute servo goals, so the task runs with ``action_mode="joint_absolute"``."""
"""Names :func:`demo_policy` accepts."""

CAMERA_FREE: Final = "free"
"""Camera name of :func:`render_frames`'s own camera that follows the torso."""

_OK: Final = int(kinematics_np.IKStatus.OK)
_DOWN: Final = np.array([0.0, 0.0, -1.0])
_RAMP_SECONDS: Final = 0.5
"""Demo motions fade in over this time [s]: no jump of the goals at t = 0 while the robot
settles from its reset height onto its feet."""
_CYCLE_SAMPLES: Final = 64
"""Phases per cycle at which a demo checks that its motion fits the action range."""


class OffscreenGLError(RuntimeError):
    """No offscreen OpenGL context could be created; the message says what to install or set."""


# --------------------------------------------------------------------------------------------
# Demo motions
# --------------------------------------------------------------------------------------------
def _ramp(t: float) -> float:
    """Smoothstep from 0 at ``t = 0`` to 1 at ``t = _RAMP_SECONDS`` (C1, no jerk at either end)."""
    u = min(max(t / _RAMP_SECONDS, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


class GaitDemo:
    """The thesis's tripod gait (:class:`envs.gait_policy.GaitPolicy`) as a render policy.

    Its direction of travel is the command's and its foottip speed is set so that the nominal
    body speed is the command's planar speed (:meth:`hantr_rl.gait.GaitParams.for_body_speed`).

    Args:
        task: a task with ``action_mode="joint_absolute"``.
        num_envs: number of environments.
        command: (vx, vy, yaw rate) [m/s, m/s, rad/s]; the gait turns at the yaw rate
            (:attr:`hantr_rl.gait.GaitParams.yaw_rate`).
        mode: ``"adaptive"`` or ``"non_adaptive"``.
    """

    def __init__(
        self, task: Locomotion, num_envs: int, command: Sequence[float], mode: str
    ) -> None:
        from envs.gait_policy import GaitPolicy
        from hantr_rl.gait import GaitParams

        vx, vy = float(command[0]), float(command[1])
        if math.hypot(vx, vy) <= 0.0:
            raise ValueError("the tripod gait needs a non-zero planar command, e.g. 0.15,0,0")
        params = GaitParams.for_body_speed(
            math.hypot(vx, vy),
            mode=mode,
            direction=math.atan2(vy, vx),
            yaw_rate=float(command[2]) if len(command) > 2 else 0.0,
            control_period=task.config.ctrl_dt,
        )
        self.policy = GaitPolicy(task, params, num_envs)
        self.state = self.policy.init_state()

    def __call__(self, obs: Mapping[str, np.ndarray], t: float) -> np.ndarray:
        """The gait's (N, 24) servo goals [rad] for the current observations."""
        action, self.state, _ = self.policy.act(obs["state"], self.state)
        return action


class BundlePolicy:
    """An exported policy bundle as a render policy: its mean action, clipped as its contract says.

    Args:
        bundle: a loaded bundle (:func:`deploy.bundle.load_bundle`); the environment must be
            configured by its contract (:func:`envs.contract_task.task_config`).
    """

    def __init__(self, bundle: Any) -> None:
        self.bundle = bundle

    def __call__(self, obs: Mapping[str, np.ndarray], t: float) -> np.ndarray:
        """The (N, A) actions of the bundle's network for the current observations."""
        return policy_action(self.bundle, obs["state"])


class StandingDemo:
    """Zero action: every servo holds the home pose.

    Args:
        task: the task whose action size to use.
        num_envs: number of environments the actions are for.
    """

    def __init__(self, task: Locomotion, num_envs: int) -> None:
        self._action = np.zeros((num_envs, task.action_size), np.float32)

    def __call__(self, obs: Mapping[str, np.ndarray], t: float) -> np.ndarray:
        """The same (N, A) zero actions at every ``t`` [s]."""
        return self._action


class _FootOffsetDemo(abc.ABC):
    """An open-loop motion given as foot offsets from the home pose, mapped to actions.

    Subclasses implement :meth:`offsets`. In ``joint`` action mode the offset feet go through
    the numpy IKT (ideal orientation straight down, so ``q0 = 0``) and the action is the joint
    change over ``joint_action_scale``; in ``foottip`` mode the action is the offset over
    ``foottip_action_scale`` (the environment runs the same IKT).
    """

    def __init__(self, task: Locomotion, num_envs: int) -> None:
        self.task = task
        self.num_envs = num_envs
        self.home_q = np.asarray(task.home_q, np.float64).reshape(-1)  # (24,) [rad]
        # float64 DKT (the task's home_feet come from the float32 JAX kinematics): zero offsets
        # then give the home pose to rounding, not to float32's 1e-7.
        self.home_feet = kinematics_np.body_dkt(self.home_q)  # (6, 3) R0 [m]

    @abc.abstractmethod
    def offsets(self, t: float) -> np.ndarray:
        """Foot offsets from the home foottips at time ``t`` [s], (6, 3) [m] in R0."""

    def action(self, t: float) -> np.ndarray:
        """One environment's action at time ``t`` [s], (A,), unclipped.

        Raises:
            ValueError: if a foot target is out of reach (the IKT fails).
        """
        cfg = self.task.config
        offsets = self.offsets(t)
        if cfg.action_mode == "foottip":
            return offsets.reshape(-1) / cfg.foottip_action_scale
        q, status = kinematics_np.body_ikt(self.home_feet + offsets, _DOWN)
        if np.any(status != _OK):
            legs = np.flatnonzero(status != _OK).tolist()
            raise ValueError(
                f"{type(self).__name__}: foot targets of legs {legs} at t = {t:.3f} s are out of "
                f"reach (IKT status {status[status != _OK].tolist()}); make the motion smaller"
            )
        return (q.reshape(-1) - self.home_q) / cfg.joint_action_scale

    def __call__(self, obs: Mapping[str, np.ndarray], t: float) -> np.ndarray:
        """The same action for all N environments, (N, A) float32, clipped to [-1, 1]."""
        a = np.clip(self.action(t), -1.0, 1.0).astype(np.float32)
        return np.broadcast_to(a, (self.num_envs, a.size))

    def _check_fits(self, period: float, remedy: str) -> None:
        """Raise ``ValueError`` (suggesting ``remedy``) if a full cycle leaves [-1, 1]."""
        times = _RAMP_SECONDS + period * np.arange(_CYCLE_SAMPLES) / _CYCLE_SAMPLES
        worst = max(float(np.max(np.abs(self.action(float(t))))) for t in times)
        if worst > 1.0 + 1e-6:
            raise ValueError(
                f"{type(self).__name__}: the motion needs |action| up to {worst:.2f}, beyond the "
                f"action range [-1, 1] (action_mode={self.task.config.action_mode!r}); {remedy}"
            )


class BodyBobDemo(_FootOffsetDemo):
    """``sine``: all six feet move down and up together, so the torso bobs in place.

    Args:
        task: the task (action mode and scales, home pose).
        num_envs: number of environments.
        amplitude: vertical foot excursion from the home pose [m]; the torso rises by this much
            at the sine's peak and sinks by as much at its trough.
        frequency: bobbing frequency [Hz]; ``None`` for the task's ``gait_frequency``.
    """

    def __init__(
        self,
        task: Locomotion,
        num_envs: int,
        amplitude: float = 0.015,
        frequency: float | None = None,
    ) -> None:
        super().__init__(task, num_envs)
        self.amplitude = float(amplitude)
        self.frequency = float(frequency if frequency is not None else task.config.gait_frequency)
        if not self.frequency > 0 or not self.amplitude >= 0:
            raise ValueError(
                f"frequency must be > 0 and amplitude >= 0, got {self.frequency}, {self.amplitude}"
            )
        self._check_fits(1.0 / self.frequency, "reduce the amplitude")

    def offsets(self, t: float) -> np.ndarray:
        """Feet ``amplitude * sin(2 pi f t)`` *below* home (torso up first), (6, 3) [m]."""
        out = np.zeros((spec.NUM_LEGS, 3))
        out[:, 2] = -self.amplitude * math.sin(2.0 * math.pi * self.frequency * t) * _ramp(t)
        return out


class TripodSineDemo(_FootOffsetDemo):
    """``tripod-sine``: an open-loop alternating-tripod stepping demo (not the thesis's gait).

    Legs ``spec.TRIPODS[0]`` (0, 2, 4) and ``spec.TRIPODS[1]`` (1, 3, 5) run the same foot cycle
    half a period apart. With phase ``phi = 2 pi f t`` (plus ``pi`` for the second tripod), each
    foot's offset from its home position is, in the torso frame R0,

        horizontal: -a_l cos(phi)        vertical: lift * max(0, sin(phi))

    so a foot swings forward through the air while ``sin(phi) > 0`` and pushes back along the
    ground during the other half, at ``dx/dt = a_l 2 pi f sin(phi)``. The half stride
    ``a_l = (v + omega x p_l) / (4 f)`` is the velocity the commanded body motion gives the foot's
    home point ``p_l``: a stance foot moves back by ``2 a_l`` in half a period, so the body would
    travel at the commanded velocity if the feet did not slip and the servos tracked perfectly
    (they lag, so it travels slower). A zero command steps in place.

    Args:
        task: the task (action mode and scales, home pose).
        num_envs: number of environments.
        command: (vx, vy, yaw rate) in the torso frame [m/s, m/s, rad/s].
        frequency: step frequency [Hz]; ``None`` for the task's ``gait_frequency``.
        lift: swing height of the feet [m].

    At the defaults (1.5 Hz, 2 cm lift) and the default joint action scale (0.35 rad), commands
    up to about 0.2 m/s fit the action range; faster ones need a higher ``frequency``.

    Raises:
        ValueError: if the motion needs actions beyond [-1, 1] or unreachable foot targets.
    """

    def __init__(
        self,
        task: Locomotion,
        num_envs: int,
        command: Sequence[float] = (0.0, 0.0, 0.0),
        frequency: float | None = None,
        lift: float = 0.02,
    ) -> None:
        super().__init__(task, num_envs)
        cmd = np.asarray(command, np.float64)
        if cmd.shape != (3,) or not np.all(np.isfinite(cmd)):
            raise ValueError(f"command must be 3 finite numbers (vx, vy, yaw rate), got {command}")
        self.command = cmd
        self.frequency = float(frequency if frequency is not None else task.config.gait_frequency)
        self.lift = float(lift)
        if not self.frequency > 0 or not self.lift >= 0:
            raise ValueError(f"frequency must be > 0 and lift >= 0, got {self.frequency}, {lift}")
        p = self.home_feet[:, :2]
        foot_vel = cmd[:2] + cmd[2] * np.stack([-p[:, 1], p[:, 0]], axis=-1)  # (6, 2) [m/s]
        self.half_stride = foot_vel / (4.0 * self.frequency)  # (6, 2) [m]
        self.phase_offset = np.zeros(spec.NUM_LEGS)
        self.phase_offset[list(spec.TRIPODS[1])] = math.pi
        self._check_fits(
            1.0 / self.frequency,
            "reduce the command or the lift, or raise the frequency (the half stride is "
            "speed / (4 frequency))",
        )

    def offsets(self, t: float) -> np.ndarray:
        """Foot offsets (6, 3) [m] in R0 at time ``t`` [s], faded in over the first 0.5 s."""
        phi = 2.0 * math.pi * self.frequency * t + self.phase_offset
        out = np.empty((spec.NUM_LEGS, 3))
        out[:, :2] = -self.half_stride * np.cos(phi)[:, None]
        out[:, 2] = self.lift * np.maximum(np.sin(phi), 0.0)
        return out * _ramp(t)


def demo_policy(
    name: str,
    task: Locomotion,
    num_envs: int = 1,
    command: Sequence[float] = (0.0, 0.0, 0.0),
    frequency: float | None = None,
) -> Policy:
    """The built-in open-loop motion ``name``, one of :data:`DEMO_POLICIES`.

    Args:
        name: ``standing``, ``sine`` (torso bob), ``tripod-sine`` (stepping visual demo), or
            a :data:`GAIT_POLICIES` name (the thesis's gait).
        task: the task the actions are for.
        num_envs: number of environments.
        command: (vx, vy, yaw rate) for ``tripod-sine`` and the gaits [m/s, m/s, rad/s];
            ignored otherwise.
        frequency: step or bob frequency [Hz]; ``None`` for the task's ``gait_frequency``.

    Raises:
        ValueError: for an unknown name, or a motion that does not fit the action range.
    """
    if name == "standing":
        return StandingDemo(task, num_envs)
    if name == "sine":
        return BodyBobDemo(task, num_envs, frequency=frequency)
    if name == "tripod-sine":
        return TripodSineDemo(task, num_envs, command, frequency=frequency)
    if name in GAIT_POLICIES:
        return GaitDemo(task, num_envs, command, GAIT_POLICIES[name])
    raise ValueError(f"unknown demo policy {name!r}; valid: {DEMO_POLICIES + tuple(GAIT_POLICIES)}")


# --------------------------------------------------------------------------------------------
# Rollouts
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trajectory:
    """One simulation's states over a rollout.

    Attributes:
        model: the model the simulation ran on (with its randomised fields).
        qpos: generalised positions, (T, nq): the reset state, then one row per control step.
        dt: time between rows [s] (the control period).
        done_at: time the episode ended [s] (a fall: the rollout stopped there, its terminal
            state replaced by the auto-reset and not recorded), or ``None``.
    """

    model: mujoco.MjModel
    qpos: np.ndarray
    dt: float
    done_at: float | None = None

    @property
    def duration(self) -> float:
        """Time from the first row to the last [s]."""
        return (len(self.qpos) - 1) * self.dt


def torso_displacement(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """Torso (R0 origin) position at each row relative to the first, (T, 3) [m] in the world."""
    adr = hantr_model.model_indices(model).free_qpos_adr
    pos = np.asarray(qpos)[:, adr : adr + 3]
    return pos - pos[0]


def record_rollout(
    env: BatchLocomotion,
    policy: Policy,
    seconds: float,
    *,
    command: Sequence[float] | None = None,
    env_index: int = 0,
    keys: Any = None,
) -> Trajectory:
    """Reset ``env`` and run ``policy`` for ``seconds``, recording simulation ``env_index``.

    Args:
        env: the CPU backend; all its environments step, one is recorded.
        policy: ``(obs, t) -> (N, A)`` actions, see :data:`Policy`.
        seconds: rollout length [s], rounded to whole control steps (at least one).
        command: (vx, vy, yaw rate) [m/s, m/s, rad/s] every environment gets for the whole
            rollout (in its observations too); ``None`` keeps the task's sampled commands.
        env_index: the environment to record.
        keys: optional (N, 2) PRNG keys for the reset (see :meth:`BatchLocomotion.reset`).

    Returns:
        The recorded :class:`Trajectory`; it stops at the step where the recorded environment's
        episode ends (a fall), since the environment then auto-resets.

    Raises:
        ValueError: for a bad ``seconds``, ``env_index`` or ``command``, or if the episode
            length is shorter than the rollout (the time-out would reset it midway).
    """
    ctrl_dt = env.task.config.ctrl_dt
    if not seconds > 0 or not math.isfinite(seconds):
        raise ValueError(f"seconds must be a positive number, got {seconds}")
    if not 0 <= env_index < env.num_envs:
        raise ValueError(f"env_index must be in 0..{env.num_envs - 1}, got {env_index}")
    n_steps = max(1, int(round(seconds / ctrl_dt)))
    if env.episode_length < n_steps:
        raise ValueError(
            f"the rollout needs {n_steps} control steps but episodes time out after "
            f"{env.episode_length}; build the environment with episode_length >= {n_steps}"
        )
    cmd = None
    if command is not None:
        cmd = np.asarray(command, np.float64)
        if cmd.shape != (3,) or not np.all(np.isfinite(cmd)):
            raise ValueError(f"command must be 3 finite numbers (vx, vy, yaw rate), got {command}")
    qpos_live = env.batch.bind("qpos")
    env.reset(keys)
    if cmd is not None:
        env.set_command(cmd)
    rows = [qpos_live[env_index].copy()]
    done_at = None
    for k in range(n_steps):
        result = env.step(policy(env.obs, k * ctrl_dt))
        if cmd is not None:  # also over a reset's freshly sampled command
            env.set_command(cmd)
        if result.done[env_index]:
            done_at = (k + 1) * ctrl_dt
            break
        rows.append(qpos_live[env_index].copy())
    return Trajectory(
        model=env.batch.get_model(env_index),
        qpos=np.stack(rows),
        dt=ctrl_dt,
        done_at=done_at,
    )


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------
def _make_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    """A :class:`mujoco.Renderer`, or :class:`OffscreenGLError` explaining what is missing."""
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # GLFW, EGL, OSMesa and PyOpenGL each raise their own kinds
        backend = os.environ.get("MUJOCO_GL", "")
        raise OffscreenGLError(
            f"cannot create an offscreen OpenGL context (MUJOCO_GL={backend!r}): {e}. Without a "
            "display, install OSMesa (Debian: apt-get install libosmesa6) and set "
            "MUJOCO_GL=osmesa (or MUJOCO_GL=egl with libegl1 and libegl-mesa0) before Python "
            "imports mujoco; importing envs.render first sets it"
        ) from e


def _frame_rows(n_rows: int, dt: float, fps: float) -> np.ndarray:
    """Row of a (n_rows,)-state trajectory sampled every ``dt`` shown in each frame at ``fps``."""
    duration = (n_rows - 1) * dt
    n_frames = int(math.floor(duration * fps + 1e-9)) + 1
    rows = np.round(np.arange(n_frames) / fps / dt).astype(np.int64)
    return np.minimum(rows, n_rows - 1)


def render_frames(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    *,
    dt: float,
    fps: float = 25.0,
    width: int = 480,
    height: int = 360,
    camera: str = CAMERA_FREE,
    distance: float = 1.0,
    elevation: float = -25.0,
    azimuth: float | None = None,
    follow_time_constant: float = 0.25,
) -> np.ndarray:
    """Render a HAntR trajectory's states at ``fps``.

    Args:
        model: the model the states belong to (not modified; the offscreen buffer of a copy is
            enlarged if the image is larger than the model's).
        qpos: states, (T, nq), one every ``dt``.
        dt: time between rows [s].
        fps: frames per second; at most ``1 / dt`` (a frame per state).
        width: image width [px].
        height: image height [px].
        camera: ``"free"`` for a camera that follows the torso (below), or the name of a model
            camera, e.g. :data:`envs.hantr_model.TRACKING_CAMERA` (it tracks the robot's centre
            of mass with a fixed world orientation).
        distance: free camera: distance from the torso [m].
        elevation: free camera: elevation [deg], negative looks down.
        azimuth: free camera: azimuth [deg] about world z; ``None`` looks from the left of the
            torso's net motion (the robot walks left to right), or of its initial heading if it
            moved less than 5 cm.
        follow_time_constant: free camera: its look-at point follows the torso through a
            first-order lag of this time constant [s], so the torso's bob at every step does
            not shake the whole picture; 0 follows exactly.

    Returns:
        Frames, (F, height, width, 3) uint8, ``F = floor(duration * fps) + 1``.

    Raises:
        OffscreenGLError: if no OpenGL context can be made.
        ValueError: for bad sizes, rates, camera names or ``qpos`` shapes.
    """
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq or len(qpos) == 0:
        raise ValueError(f"qpos must be (T, {model.nq}) with T >= 1, got {qpos.shape}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if not 0 < fps <= 1.0 / dt + 1e-9:
        raise ValueError(f"fps must be in (0, {1.0 / dt:g}] (one frame per state), got {fps}")
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be >= 1 px, got {width} x {height}")
    cam_id = -1
    if camera != CAMERA_FREE:
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"unknown camera {camera!r}; valid: {[CAMERA_FREE, *names]}")
    rows = _frame_rows(len(qpos), dt, fps)
    adr = hantr_model.model_indices(model).free_qpos_adr
    torso = qpos[rows, adr : adr + 3]

    render_model = copy.copy(model)
    vis = render_model.vis.global_
    vis.offwidth, vis.offheight = max(vis.offwidth, width), max(vis.offheight, height)
    data = mujoco.MjData(render_model)

    free = mujoco.MjvCamera()
    free.type = mujoco.mjtCamera.mjCAMERA_FREE
    free.distance, free.elevation = distance, elevation
    if azimuth is None:
        moved = torso[-1, :2] - torso[0, :2]
        heading = (
            math.atan2(moved[1], moved[0])
            if np.hypot(*moved) > 0.05
            else float(metrics.heading(qpos[0, adr + 3 : adr + 7]))
        )
        azimuth = math.degrees(heading) + 90.0
    free.azimuth = azimuth
    gain = 1.0 - math.exp(-1.0 / (fps * follow_time_constant)) if follow_time_constant > 0 else 1.0
    lookat = torso[0].copy()

    frames = np.empty((len(rows), height, width, 3), np.uint8)
    with _make_renderer(render_model, width, height) as renderer:
        for i, row in enumerate(rows):
            data.qpos[:] = qpos[row]
            mujoco.mj_forward(render_model, data)
            if cam_id >= 0:
                renderer.update_scene(data, camera=cam_id)
            else:
                lookat += gain * (torso[i] - lookat)
                free.lookat[:] = lookat
                renderer.update_scene(data, camera=free)
            renderer.render(out=frames[i])
    return frames


def _write_gif(frames: np.ndarray, file: Any, fps: float) -> None:
    """Write (F, H, W, 3) uint8 frames as a looping GIF with one shared 256-colour palette.

    One palette for all frames (taken from a few frames spread over the animation) keeps
    colours from flickering between frames and lets unchanged areas compress. Pillow merges
    pixel-identical consecutive frames into one of their summed duration: the playback time is
    kept, the frame count may be smaller.
    """
    from PIL import Image

    picks = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), 8)).astype(int))
    palette = Image.fromarray(np.concatenate(frames[picks], axis=0)).quantize(
        256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE
    )
    images = [
        Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames
    ]
    images[0].save(
        file,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=int(round(1000.0 / fps)),
        loop=0,
    )


def _write_mp4(frames: np.ndarray, file: Any, fps: float) -> None:
    """Write frames as H.264 MP4 through imageio's ffmpeg plugin."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the plugin's ffmpeg binary)
    except ImportError as e:
        raise RuntimeError(
            "writing MP4 needs imageio with ffmpeg (pip install 'imageio[ffmpeg]'); "
            "write a .gif instead"
        ) from e
    # H.264 needs even sizes; yuv420p is what browsers and players decode.
    h, w = frames.shape[1] - frames.shape[1] % 2, frames.shape[2] - frames.shape[2] % 2
    with imageio.get_writer(
        file, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p"
    ) as writer:
        for f in frames:
            writer.append_data(np.ascontiguousarray(f[:h, :w]))


_WRITERS: Final = {".gif": _write_gif, ".mp4": _write_mp4}


def write_animation(frames: np.ndarray, path: str | os.PathLike[str], fps: float) -> Path:
    """Write frames to ``path`` (``.gif`` or ``.mp4``) atomically; returns the path.

    The file is written to a temporary file in the same folder and renamed over ``path`` once
    complete, so ``path`` is either its old content or the whole new animation, never partial.

    Args:
        frames: (F, H, W, 3) uint8 RGB frames, F >= 1.
        path: output file; its folder is created if missing.
        fps: frames per second (GIF stores frame durations in 10 ms steps).

    Raises:
        ValueError: for an unsupported suffix or bad frames.
    """
    path = Path(path)
    writer = _WRITERS.get(path.suffix.lower())
    if writer is None:
        raise ValueError(f"unsupported animation format {path.suffix!r}; use one of {[*_WRITERS]}")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(f"frames must be (F, H, W, 3) uint8 with F >= 1, got {frames.shape}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    with atomic_path(path) as tmp:  # the writers pick the format from the suffix, kept
        writer(frames, str(tmp), fps)
    return path


@dataclass(frozen=True)
class RenderResult:
    """What :func:`render_rollout` produced.

    Attributes:
        path: the file written, or ``None`` if none was asked for.
        frames: the rendered frames, (F, H, W, 3) uint8.
        fps: their rate [1/s].
        trajectory: the rendered states.
    """

    path: Path | None
    frames: np.ndarray
    fps: float
    trajectory: Trajectory

    @property
    def displacement(self) -> np.ndarray:
        """Torso position at the end relative to the start, (3,) [m] in the world."""
        return torso_displacement(self.trajectory.model, self.trajectory.qpos)[-1]

    @property
    def distance(self) -> float:
        """Planar (x, y) distance the torso travelled from start to end [m]."""
        return float(np.hypot(*self.displacement[:2]))


def render_rollout(
    source: Trajectory | BatchLocomotion | np.ndarray,
    out: str | os.PathLike[str] | None = None,
    *,
    model: mujoco.MjModel | None = None,
    dt: float | None = None,
    policy: Policy | str = "standing",
    seconds: float = 6.0,
    command: Sequence[float] | None = None,
    fps: float = 25.0,
    width: int = 480,
    height: int = 360,
    camera: str = CAMERA_FREE,
    **camera_options: Any,
) -> RenderResult:
    """Render a rollout and optionally write it as an animation.

    Args:
        source: what to render:

            - a :class:`BatchLocomotion`: reset it and run ``policy`` for ``seconds`` with
              ``command`` (:func:`record_rollout`), then render environment 0;
            - a :class:`Trajectory`;
            - a (T, nq) ``qpos`` array, e.g. an MJX rollout's ``pipeline_state.qpos`` over time
              for one environment; needs ``model`` and ``dt``.
        out: ``.gif`` or ``.mp4`` file to write (see :func:`write_animation`), or ``None``.
        model: the model of a ``qpos`` source.
        dt: time between the rows of a ``qpos`` source [s].
        policy: for an environment source: a :data:`Policy` or a :data:`DEMO_POLICIES` name.
        seconds: for an environment source: rollout length [s].
        command: for an environment source: (vx, vy, yaw rate) [m/s, m/s, rad/s] held for the
            whole rollout and given to a demo policy; ``None`` keeps the task's commands (and
            gives the demos a zero command).
        fps: frames per second, at most the control rate.
        width: image width [px].
        height: image height [px].
        camera: ``"free"`` (follows the torso) or a model camera's name.
        **camera_options: ``distance``, ``elevation``, ``azimuth``, ``follow_time_constant`` of
            :func:`render_frames`.

    Returns:
        The :class:`RenderResult`.
    """
    if isinstance(source, BatchLocomotion):
        if isinstance(policy, str):
            policy = demo_policy(
                policy, source.task, source.num_envs, command if command is not None else (0, 0, 0)
            )
        traj = record_rollout(source, policy, seconds, command=command)
    elif isinstance(source, Trajectory):
        traj = source
    else:
        if model is None or dt is None:
            raise ValueError("rendering a qpos array needs its model and dt")
        traj = Trajectory(model=model, qpos=np.asarray(source, np.float64), dt=float(dt))
    frames = render_frames(
        traj.model,
        traj.qpos,
        dt=traj.dt,
        fps=fps,
        width=width,
        height=height,
        camera=camera,
        **camera_options,
    )
    path = write_animation(frames, out, fps) if out is not None else None
    return RenderResult(path=path, frames=frames, fps=fps, trajectory=traj)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
EXIT_NO_GL: Final = 3
"""Exit status of the command line when no offscreen OpenGL context can be made."""


def _build_config(args: argparse.Namespace) -> LocomotionConfig:
    """The task for the CLI: the default, the nominal robot, episodes covering the rollout."""
    cfg = default_config()
    n_steps = max(1, int(round(args.seconds / cfg.ctrl_dt)))
    base = {
        "terrain": args.terrain,
        # The nominal robot: a demo shows the model, not one draw of the randomisation.
        "randomization.enabled": False,
        "episode_length": max(cfg.episode_length, n_steps),
    }
    if args.policy in GAIT_POLICIES and args.bundle is None:
        base["action_mode"] = "joint_absolute"
    cfg = override(cfg, {**base, **parse_overrides(args.set)})
    return cfg if args.bundle is None else task_config(cfg, args.bundle.contract)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m envs.render",
        description="Render a rollout of the CPU backend (one environment) to a GIF or MP4.",
    )
    parser.add_argument("--out", default="out/rollout.gif", help="output .gif or .mp4")
    parser.add_argument("--terrain", default="flat", choices=terrain.KINDS)
    parser.add_argument("--seconds", type=float, default=6.0, help="rollout length [s]")
    parser.add_argument(
        "--command",
        type=parse_command,
        default=(0.2, 0.0, 0.0),
        help="vx,vy,yaw_rate in the torso frame [m/s, m/s, rad/s]",
    )
    parser.add_argument("--policy", default="tripod", choices=DEMO_POLICIES + tuple(GAIT_POLICIES))
    parser.add_argument(
        "--bundle",
        type=Path,
        default=None,
        help="render an exported policy bundle instead of --policy, e.g. deploy/pretrained/default",
    )
    parser.add_argument("--width", type=int, default=480, help="[px]")
    parser.add_argument("--height", type=int, default=360, help="[px]")
    parser.add_argument("--fps", type=float, default=25.0, help="frames per second")
    parser.add_argument(
        "--camera",
        default=CAMERA_FREE,
        help=f"'{CAMERA_FREE}' (follows the torso) or a model camera, e.g. "
        f"'{hantr_model.TRACKING_CAMERA}'",
    )
    parser.add_argument(
        "--step-frequency",
        type=float,
        default=None,
        help="step (tripod-sine) or bob (sine) frequency [Hz]; default: the task's gait_frequency",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the reset's randomness")
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="task config overrides, e.g. ctrl_dt=0.04 randomization.enabled=true",
    )
    args = parser.parse_args(argv)
    if args.bundle is not None:
        from deploy.bundle import BundleError, load_bundle

        try:
            args.bundle = load_bundle(args.bundle, backend="numpy")
        except BundleError as e:
            parser.error(str(e))

    cfg = _build_config(args)
    env = BatchLocomotion(1, config=cfg, nthread=1, seed=args.seed)
    if args.bundle is not None:
        check_contract(args.bundle.contract, env.task)
        policy: Policy = BundlePolicy(args.bundle)
        name = f"bundle {args.bundle.path}"
    else:
        policy = demo_policy(args.policy, env.task, 1, args.command, args.step_frequency)
        name = f"policy {args.policy}"
    try:
        result = render_rollout(
            env,
            args.out,
            policy=policy,
            seconds=args.seconds,
            command=args.command,
            fps=args.fps,
            width=args.width,
            height=args.height,
            camera=args.camera,
        )
    except OffscreenGLError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_NO_GL
    traj = result.trajectory
    disp = result.displacement
    print(
        f"wrote {result.path} ({len(result.frames)} frames, {args.width}x{args.height}, "
        f"{args.fps:g} fps, {traj.duration:.2f} s, {name}, terrain {args.terrain}, "
        f"command {args.command})"
    )
    speed = result.distance / traj.duration if traj.duration > 0 else 0.0
    print(
        f"torso travelled {result.distance:.3f} m (planar, start to end; world dx {disp[0]:+.3f},"
        f" dy {disp[1]:+.3f}, dz {disp[2]:+.3f} m): {speed:.3f} m/s on average"
    )
    if traj.done_at is not None:
        print(
            f"note: the episode ended (fall) at t = {traj.done_at:.2f} s; the rollout stops there"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
