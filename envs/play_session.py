"""The loop body of ``python -m envs.play``: one environment under a benchmark controller, steered.

:class:`PlaySession` runs one environment of the benchmark's CPU backend
(:class:`envs.batch_env.BatchLocomotion`) under one of the benchmark's controllers
(:mod:`experiments.compare`), one control period per :meth:`PlaySession.step`, with the
velocity command set by keys (:func:`apply_key`) and forces from the viewer's perturbation. It
reports what the strike detector does per leg (:class:`PlayStatus`) and writes the state into
the viewer's ``MjData``; it needs no display, so it runs, and is tested, headless.
:mod:`envs.play` puts it in ``mujoco.viewer``.

:class:`SteeredGait` is the benchmark's :class:`~envs.batch_controllers.GaitController` walking at
the live command: the gait's direction, foottip speed and yaw rate follow (vx, vy, yaw rate)
through :func:`hantr_rl.gait.command_arrays`, the function the residual action mode and the
robot's runtime use.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final, NamedTuple

import jax
import mujoco
import numpy as np

from envs.batch_controllers import Controller, GaitController, StepOut
from envs.batch_env import BatchLocomotion
from envs.gait_policy import layout_slices, privileged_slices
from envs.locomotion import CommandConfig, LocomotionConfig
from hantr_rl import gait, gait_np, spec

__all__ = [
    "DEFAULT_COMMAND",
    "KEYS",
    "LegState",
    "Marker",
    "PlaySession",
    "PlayStatus",
    "SteeredGait",
    "apply_key",
]

# GLFW key codes: what mujoco.viewer's key_callback receives (MuJoCo's mjKEY_* are the same).
KEY_SPACE: Final = 32
KEY_BACKSPACE: Final = 259
KEY_RIGHT: Final = 262
KEY_LEFT: Final = 263
KEY_DOWN: Final = 264
KEY_UP: Final = 265
KEY_HOME: Final = 268
KEY_END: Final = 269

SPEED_STEP: Final = 0.05
"""Change of vx or vy per key press [m/s]."""
YAW_STEP: Final = 0.1
"""Change of the yaw rate per key press [rad/s]."""
KEYS: Final = {
    KEY_UP: (0, SPEED_STEP),
    KEY_DOWN: (0, -SPEED_STEP),
    KEY_LEFT: (1, SPEED_STEP),
    KEY_RIGHT: (1, -SPEED_STEP),
    KEY_HOME: (2, YAW_STEP),
    KEY_END: (2, -YAW_STEP),
}
"""Key -> (command component, change). The viewer leaves these keys alone in passive mode."""
DEFAULT_COMMAND: Final = (0.1, 0.0, 0.0)
"""The command play starts with [m/s, m/s, rad/s]: walk forward slowly."""
START_SPEED: Final = 0.1
"""Body speed of the gait's parameters at start [m/s], before the command sets its direction and
foottip speed (any speed every gait controller walks; the slowest of the benchmark's)."""
STRIKE_HOLD: Final = 0.3
"""How long a detected strike stays shown [s]: a strike is one control period, 20 ms."""

_RGBA: Final = {
    "support": (0.2, 0.8, 0.2, 0.6),
    "swing": (0.2, 0.4, 1.0, 0.6),
    "descent": (1.0, 0.85, 0.1, 0.8),
    "strike": (1.0, 0.1, 0.1, 0.9),
    "air": (0.6, 0.6, 0.6, 0.4),
}


def apply_key(command: Sequence[float], key: int, limits: CommandConfig) -> tuple[np.ndarray, bool]:
    """The command after ``key`` and whether the key asks for a restart.

    Planar speed is capped at ``limits.max_speed`` and the yaw rate at ``limits.max_yaw_rate``
    (the task's command range: what a policy was trained on); steps stay on the key grid.
    """
    cmd = np.asarray(command, np.float64).copy()
    if key == KEY_SPACE:
        return np.zeros(3), False
    if key == KEY_BACKSPACE:
        return cmd, True
    if key not in KEYS:
        return cmd, False
    axis, step = KEYS[key]
    cmd[axis] = round((cmd[axis] + step) / abs(step)) * abs(step)  # no drift off the grid
    speed = math.hypot(cmd[0], cmd[1])
    if speed > limits.max_speed:
        cmd[:2] *= limits.max_speed / speed
    cmd[2] = float(np.clip(cmd[2], -limits.max_yaw_rate, limits.max_yaw_rate))
    return cmd, False


class SteeredGait(GaitController):
    """The benchmark's :class:`~envs.batch_controllers.GaitController`, walking at a live command.

    Each period :meth:`steer` sets the gait's direction of travel, foottip speed and yaw rate
    from (vx, vy, yaw rate) with :func:`hantr_rl.gait.command_arrays`, the function through
    which the residual action mode and the robot's runtime derive a gait from a command;
    everything else is the parent's.
    """

    def start(self, env: BatchLocomotion, speeds: np.ndarray) -> None:
        """The parent's start; the parameters it made are the base :meth:`steer` adjusts."""
        super().start(env, speeds)
        self._base = self.policy.arrays
        table6 = gait.follows_table6(self.policy.params[0])
        self._command = jax.jit(jax.vmap(functools.partial(gait.command_arrays, table6=table6)))

    def steer(self, command: np.ndarray) -> None:
        """Walk at (vx, vy, yaw rate) [m/s, m/s, rad/s], (N, 3), from the next :meth:`act` on."""
        self.policy.arrays = self._command(self._base, jax.numpy.asarray(command))

    @property
    def threshold_ticks(self) -> np.ndarray:
        """The strike thresholds now in force (N,) [ticks]."""
        return np.asarray(self.policy.arrays.threshold_ticks)


@dataclass(frozen=True)
class LegState:
    """What one leg's strike detection is doing.

    Attributes:
        segment: the gait's segment letter (:data:`hantr_rl.gait.SEGMENT_NAMES`), ``None``
            without a gait.
        error: the detector's input, the leg's mean absolute regulating error [ticks].
        threshold: the strike threshold [ticks]; ``None`` without a detector.
        strike: a strike was detected within the last :data:`STRIKE_HOLD` seconds.
        strikes: strikes detected since the start.
        contact: the foot's true contact (the simulator's, not the robot's).
    """

    segment: str | None
    error: float
    threshold: float | None
    strike: bool
    strikes: int
    contact: bool


class Marker(NamedTuple):
    """A sphere the viewer draws on a foot: position [m] in the world, colour, text."""

    pos: np.ndarray
    rgba: tuple[float, float, float, float]
    label: str


@dataclass(frozen=True)
class PlayStatus:
    """One control period of play: time, command, measured speed, legs, falls."""

    time: float
    command: np.ndarray
    velocity: np.ndarray
    """Torso velocity in the torso frame, (3,) [m/s] (the simulator's)."""
    legs: tuple[LegState, ...]
    falls: int


class PlaySession:
    """One environment of the benchmark's backend under a controller, stepped one period a call.

    Args:
        controller: a :class:`~envs.batch_controllers.Controller`; a :class:`SteeredGait` follows
            the command's direction and speed.
        base: the task before the controller adapts it (terrain, overrides).
        command: the initial (vx, vy, yaw rate) [m/s, m/s, rad/s].
        seed: seed of the environment's randomness.
    """

    def __init__(
        self,
        controller: Controller,
        base: LocomotionConfig,
        command: Sequence[float] = DEFAULT_COMMAND,
        seed: int = 0,
    ) -> None:
        self.controller = controller
        self.env = BatchLocomotion(1, controller.config(base), nthread=1, seed=seed)
        task = self.env.task
        self.dt = task.config.ctrl_dt
        self.limits = task.config.command
        self.command = np.asarray(command, np.float64)
        self.model = self.env.batch.get_model(0)
        """The simulated robot's model (with its randomised fields): the viewer's."""
        b = self.env.batch
        self._qpos, self._qvel, self._push = b.bind("qpos"), b.bind("qvel"), b.bind("xfrc_applied")
        self._error = layout_slices(task.observation_layout())["regulating_error"]
        priv = privileged_slices(task)
        self._contact, self._lin_vel = priv["contact"], priv["lin_vel"]
        self.falls = 0
        self._strikes = np.zeros(spec.NUM_LEGS, np.int64)
        self._last_strike = np.full(spec.NUM_LEGS, -np.inf)
        self.env.reset()
        self.obs = self.env.set_command(self.command)
        controller.start(self.env, np.array([START_SPEED]))
        if isinstance(controller, SteeredGait):
            controller.steer(self.command[None])
        self.time = 0.0
        self.last = self._status(StepOut(np.zeros((1, task.action_size))), self.obs)

    # ------------------------------------------------------------------ input
    def key(self, key: int) -> None:
        """Apply a key of :data:`KEYS` (and Space, Backspace); other keys do nothing."""
        self.command, restart = apply_key(self.command, key, self.limits)
        if restart:
            self.reset()

    def reset(self) -> None:
        """Restart the episode (the robot on its feet at the origin), keeping the command."""
        self.env.reset()
        self.controller.restart(np.ones(1, bool))
        self.obs = self.env.set_command(self.command)
        self.time = 0.0
        self._last_strike[:] = -np.inf  # the clock restarts: old strikes are not recent

    # ------------------------------------------------------------------ one period
    def step(self, push: np.ndarray | None = None) -> PlayStatus:
        """Run one control period and return what the legs did.

        Args:
            push: forces and torques on the bodies for this period, (nbody, 6) in the world
                frame [N, N m] (the viewer's perturbation, ``MjData.xfrc_applied``); ``None``
                for none.
        """
        self._push[0] = 0.0 if push is None else push
        if isinstance(self.controller, SteeredGait):
            self.controller.steer(self.command[None])
        obs = self.obs
        out = self.controller.act(obs)
        res = self.env.step(out.action)
        if res.done.any():  # a fall: the backend restarted the episode
            self.falls += int(np.sum(res.metrics["fall"] > 0))
            self.controller.restart(res.done > 0)
        self.obs = self.env.set_command(self.command)
        self.time += self.dt
        self.last = self._status(out, obs)
        return self.last

    def _status(self, out: StepOut, obs: dict[str, np.ndarray]) -> PlayStatus:
        """Legs after a period whose controller saw ``obs`` and returned ``out``."""
        sl, scale = self._error
        error_ticks = np.asarray(obs["state"])[0, sl] / scale
        errors = gait_np.leg_errors(np.zeros(spec.NUM_JOINTS), error_ticks)
        segments: np.ndarray | None = None
        thresholds: np.ndarray | None = None
        ctrl = self.controller
        if isinstance(ctrl, SteeredGait):
            segments = np.asarray(ctrl.state.segment)[0]
            if ctrl.mode == "adaptive":
                thresholds = np.full(spec.NUM_LEGS, ctrl.threshold_ticks[0])
        elif "gait" in self.env.info:  # a residual policy: the gait inside the environment
            segments = np.asarray(self.env.info["gait"].segment)[0]
        if out.detected is not None:
            hit = np.asarray(out.detected)[0]
            self._strikes += hit
            self._last_strike[hit] = self.time
        priv = np.asarray(self.obs["privileged_state"])[0]
        csl, cscale = self._contact
        vsl, vscale = self._lin_vel
        legs = tuple(
            LegState(
                segment=None if segments is None else gait.SEGMENT_NAMES[int(segments[leg])],
                error=float(errors[leg]),
                threshold=None if thresholds is None else float(thresholds[leg]),
                strike=bool(self.time - self._last_strike[leg] < STRIKE_HOLD),
                strikes=int(self._strikes[leg]),
                contact=bool(priv[csl][leg] / cscale > 0.5),
            )
            for leg in range(spec.NUM_LEGS)
        )
        return PlayStatus(self.time, self.command.copy(), priv[vsl] / vscale, legs, self.falls)

    # ------------------------------------------------------------------ to the viewer
    def write_state(self, data: mujoco.MjData) -> None:
        """Put the simulation's state into the viewer's ``data`` (of :attr:`model`)."""
        data.qpos[:] = self._qpos[0]
        data.qvel[:] = self._qvel[0]
        data.time = self.time
        mujoco.mj_forward(self.model, data)

    def overlay(self, realtime: float | None = None) -> list[tuple[str, str]]:
        """The viewer's text: (left, right) columns of the command block and of the leg table.

        Args:
            realtime: simulated over wall-clock time lately, shown when given.
        """
        s = self.last
        rate = "" if realtime is None else f" ({realtime:.2f}x real time)"
        c, v = s.command, s.velocity
        head = (
            "controller\ncommand\nmeasured\ntime\nkeys",
            f"{self.controller.name}, {self.dt * 1e3:.0f} ms loop\n"
            f"vx {c[0]:+.2f}  vy {c[1]:+.2f} m/s  yaw {c[2]:+.2f} rad/s\n"
            f"vx {v[0]:+.2f}  vy {v[1]:+.2f} m/s\n"
            f"{s.time:.1f} s{rate}, falls {s.falls}\n"
            "arrows vx vy, Home/End yaw, Space stop, Backspace restart",
        )
        rows = []
        for leg in s.legs:
            seg = leg.segment or "-"
            thr = f" / {leg.threshold:.0f}" if leg.threshold is not None else ""
            mark = "  STRIKE" if leg.strike else ""
            rows.append(
                f"{seg}  err {leg.error:5.1f}{thr} ticks  strikes {leg.strikes}"
                f"  contact {'yes' if leg.contact else 'no'}{mark}"
            )
        table = ("\n".join(f"leg {k}" for k in range(spec.NUM_LEGS)), "\n".join(rows))
        return [head, table]

    def markers(self, data: mujoco.MjData) -> list[Marker]:
        """A marker on each foot, read off ``data`` after :meth:`write_state`.

        Its colour is the leg's state (red a strike within :data:`STRIKE_HOLD`, blue swinging
        in A or B, yellow descending in C where the detector listens, green supporting; grey a
        foot in the air under a policy without a gait), its label the leg, segment, detector
        input and threshold [ticks].
        """
        feet = data.site_xpos[np.asarray(self.env.task.idx.foot_site_id)]
        out = []
        for k, (pos, leg) in enumerate(zip(feet, self.last.legs, strict=True)):
            if leg.strike:
                kind = "strike"
            elif leg.segment in ("A", "B"):
                kind = "swing"
            elif leg.segment == "C":
                kind = "descent"
            elif leg.segment is None and not leg.contact:
                kind = "air"
            else:
                kind = "support"
            thr = f"/{leg.threshold:.0f}" if leg.threshold is not None else ""
            label = f"{k} {leg.segment or ''} {leg.error:.0f}{thr}{' STRIKE' if leg.strike else ''}"
            out.append(Marker(np.array(pos), _RGBA[kind], label))
        return out
