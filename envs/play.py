"""Watch and steer HAntR live in MuJoCo's viewer: the tripod gait, the non-adaptive one, a policy.

    python -m envs.play                                   # the tripod gait, strike detection on
    python -m envs.play --gait non_adaptive               # the gait without strike detection
    python -m envs.play --bundle runs/<run>/bundle --terrain rough_low

opens ``mujoco.viewer`` on one environment of the benchmark's CPU backend
(:class:`envs.batch_env.BatchLocomotion`), driven by the benchmark's own controllers through the
same contract (:mod:`envs.batch_controllers`: :class:`~envs.batch_controllers.GaitController`,
:class:`~envs.batch_controllers.LearnedController`), and runs it in real time. Keys set the
velocity command (vx, vy in the torso frame, yaw rate):

    Up / Down       vx +- 0.05 m/s            Home / End    yaw rate +- 0.1 rad/s
    Left / Right    vy +- 0.05 m/s (left +)   Space         stop (zero command)
    Backspace       restart the episode

The gait walks in the commanded direction at the commanded speed
(:func:`hantr_rl.gait.command_arrays`, as the residual action mode derives its gait, in simulation
and on the robot); it does not
turn. A marker on each foot shows the strike detector's state at every control period: its
colour the leg's phase (blue swing, yellow descent C where the detector listens, red a strike,
green support), its label the gait's segment (S, A, B, C, J) and the detector's input (the
leg's mean regulating error) over its threshold [ticks]. The text overlay adds the command,
the measured speed, the real-time factor and, per leg, strike counts and the true contact.

The viewer's perturbation pushes the robot: double-click a body, then Ctrl + right-drag
(translate) or Ctrl + left-drag (rotate); its force acts on the simulation for the next control
period. The viewer's physics settings act on its own copy of the model only: the simulation is
the environment's.

On a machine without a display it says so and exits with :data:`EXIT_NO_DISPLAY`;
``python -m envs.render`` writes the same rollouts to a GIF offscreen.

:class:`envs.play_session.PlaySession` is the loop body without the viewer (keys, one control
period, the overlay and the markers), so it runs, and is tested, headless.
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Final

import mujoco
import numpy as np

from deploy.cli import parse_command
from envs.batch_controllers import GAIT_MODES, TERRAINS, Controller, LearnedController
from envs.locomotion import LocomotionConfig
from envs.play_session import DEFAULT_COMMAND, Marker, PlaySession, SteeredGait
from hantr_rl.config import override, parse_overrides

__all__ = [
    "EXIT_NO_DISPLAY",
    "EXIT_USAGE",
    "GAITS",
    "base_config",
    "display_problem",
    "main",
    "run_viewer",
]

HUD_PERIOD: Final = 0.5
"""Wall-clock time between updates of the text overlay [s], and at once after a key. Setting it
waits until the viewer has drawn the previous text (holding Python's lock): at most a frame,
which a software renderer may take 0.2 s to draw. The foot markers' labels carry the per-leg
state at every control period instead."""
MAX_LAG: Final = 0.1
"""Behind the wall clock by more than this [s], play stops catching up and drops the lag."""
MARKER_RADIUS: Final = 0.015
"""Radius of the foot markers [m], a little larger than the foot."""
PLAY_EPISODE_STEPS: Final = 10**8
"""Episode length of play [control steps], months at 50 Hz: only a fall restarts an episode."""
EXIT_USAGE: Final = 2
"""Exit status for a bad argument: a bundle, a ``--set`` override or a contract mismatch."""
EXIT_NO_DISPLAY: Final = 3
"""Exit status when there is no display to open the viewer on (as ``envs.render``'s no-GL)."""


# --------------------------------------------------------------------------------------------
# The viewer
# --------------------------------------------------------------------------------------------
def display_problem() -> str | None:
    """Why ``mujoco.viewer`` cannot open a window here, or ``None`` if it can."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return "no display: neither DISPLAY nor WAYLAND_DISPLAY is set"
    try:
        import glfw
        import mujoco.viewer  # noqa: F401  (needs the GLFW library)
    except (ImportError, RuntimeError) as exc:
        return f"mujoco.viewer cannot be loaded: {exc}"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # the glfw package reports its errors as warnings
        ok = glfw.init()
    if not ok:
        why = "; ".join(str(w.message) for w in caught) or "glfw.init() failed"
        return f"GLFW cannot open a window: {why}"
    return None


def _draw_markers(scene: mujoco.MjvScene, markers: list[Marker]) -> None:
    """The foot markers as the viewer's user geoms (labels are drawn beside them)."""
    scene.ngeom = 0
    for marker in markers[: scene.maxgeom]:
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(
            geom,
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[MARKER_RADIUS, 0.0, 0.0],
            pos=marker.pos,
            mat=np.eye(3).ravel(),
            rgba=np.asarray(marker.rgba, np.float32),
        )
        geom.label = marker.label
        scene.ngeom += 1


def run_viewer(session: PlaySession) -> None:
    """Run ``session`` in ``mujoco.viewer`` in real time until the window closes."""
    import mujoco.viewer

    data = mujoco.MjData(session.model)
    session.write_state(data)
    keys: queue.SimpleQueue[int] = queue.SimpleQueue()  # from the viewer's thread to this one
    with mujoco.viewer.launch_passive(session.model, data, key_callback=keys.put) as viewer:
        with viewer.lock():
            viewer.cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            viewer.cam.trackbodyid = session.env.task.idx.torso_body_id
            viewer.cam.distance, viewer.cam.elevation, viewer.cam.azimuth = 1.2, -25.0, 135.0
        next_tick = last_hud = time.perf_counter()
        steps_since_hud = 0
        while viewer.is_running():
            pressed = not keys.empty()
            while not keys.empty():
                session.key(keys.get())
            with viewer.lock():
                push = np.array(data.xfrc_applied)  # the perturbation of the last sync
            session.step(push)
            steps_since_hud += 1
            with viewer.lock():
                session.write_state(data)
                _draw_markers(viewer.user_scn, session.markers(data))
            now = time.perf_counter()
            if pressed or now - last_hud >= HUD_PERIOD:  # not under the lock (see HUD_PERIOD)
                head, table = session.overlay(steps_since_hud * session.dt / (now - last_hud))
                viewer.set_texts(
                    [
                        (None, mujoco.mjtGridPos.mjGRID_TOPLEFT, *head),
                        (None, mujoco.mjtGridPos.mjGRID_BOTTOMLEFT, *table),
                    ]
                )
                last_hud, steps_since_hud = now, 0
            viewer.sync()
            next_tick += session.dt
            lag = time.perf_counter() - next_tick
            if lag > MAX_LAG:
                next_tick = time.perf_counter()
            elif lag < 0:
                time.sleep(-lag)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
GAITS: Final = tuple(GAIT_MODES)
"""The benchmark's gait controllers: ``tripod``, ``tripod_thesis``, ``non_adaptive``."""
_RENDER_POLICY: Final = {"non_adaptive": "tripod-non-adaptive"}
"""``envs.render``'s name of a gait, where it is not ``tripod``."""


def base_config(terrain: str | None = None, overrides: Sequence[str] = ()) -> LocomotionConfig:
    """The task of play before the controller adapts it.

    The benchmark's ``terrain`` preset (``None``: the task's default terrain), the nominal robot
    (no randomisation), facing +x, episodes that end only at a fall, then ``key=value``
    ``overrides`` of :class:`envs.locomotion.LocomotionConfig`.
    """
    preset = TERRAINS[terrain] if terrain is not None else {}
    cfg = LocomotionConfig(init_yaw=0.0, episode_length=PLAY_EPISODE_STEPS, **preset)
    cfg = replace(cfg, randomization=replace(cfg.randomization, enabled=False))
    return override(cfg, parse_overrides(list(overrides)))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m envs.play", description=__doc__.split("\n")[0])
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--gait", choices=GAITS, default="tripod", help="a gait of the benchmark")
    what.add_argument("--bundle", type=Path, help="an exported policy bundle instead of a gait")
    parser.add_argument(
        "--terrain", choices=list(TERRAINS), help="a benchmark terrain (default: the task's)"
    )
    parser.add_argument(
        "--command",
        type=parse_command,
        default=DEFAULT_COMMAND,
        help="initial vx,vy,yaw_rate in the torso frame [m/s, m/s, rad/s]",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the environment")
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="task config overrides, e.g. randomization.enabled=true",
    )
    args = parser.parse_args(argv)
    problem = display_problem()
    if problem is not None:
        render = _RENDER_POLICY.get(args.gait, "tripod")
        also = " (envs.render.render_rollout renders any policy)" if args.bundle else ""
        print(
            f"error: python -m envs.play opens MuJoCo's viewer, which needs a display ({problem})."
            f"\nWithout one, render a rollout offscreen to a file instead{also}:\n"
            f"  python -m envs.render --policy {render} --out out/rollout.gif",
            file=sys.stderr,
        )
        return EXIT_NO_DISPLAY
    print("building the environment and compiling the controller (a few seconds) ...")
    try:
        controller: Controller = (
            LearnedController(args.bundle) if args.bundle else SteeredGait(args.gait)
        )
        base = base_config(args.terrain, args.set)
        session = PlaySession(controller, base, args.command, args.seed)
    except (ValueError, OSError) as exc:  # a bad bundle, override or contract: says what
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        run_viewer(session)
    except RuntimeError as exc:  # macOS: launch_passive needs the mjpython launcher
        print(f"error: {exc} (on macOS run: mjpython -m envs.play)", file=sys.stderr)
        return EXIT_NO_DISPLAY
    return 0


if __name__ == "__main__":
    sys.exit(main())
