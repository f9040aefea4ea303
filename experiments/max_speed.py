"""Maximum speed of the fixed (non-adaptive) seamless tripod gait on flat ground.

Thesis 4.3.2: five launches of the fixed tripod gait, the speed pushed as high as it would go;
the torso path from Apriltags, velocity filtered by a 20-sample moving average: 0.424 +- 0.041
m/s (``spec.THESIS_MAX_SPEED``). The thesis does not give the gait parameters it used.

Simulation: the gait of :mod:`hantr_rl.gait` (``mode="non_adaptive"``) drives the CPU backend
:class:`envs.batch_env.BatchLocomotion` (``action_mode="joint_absolute"``, domain randomisation
on, so every seed is a differently built and loaded robot) through
:func:`envs.gait_policy.rollout`. Over a grid of swing foottip speeds and strides, each seed
walks in its own direction (spread over one leg spacing: the torso's six-fold symmetry); its
speed is the torso's displacement along the commanded heading over the run after a start-up
time, divided by the time. A grid point counts only if no seed fell. The maximum speed is the
best grid point's mean over seeds, with their standard deviation, next to the thesis's. The
grid runs at two control loops (:data:`LOOPS`): the environment's 20 ms and the thesis's 50 ms;
the gait requires one period's swing step to stay below the lift height, so the loop caps the
swing foottip speed.

Run ``python -m experiments.max_speed --out DIR --seeds N``.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from envs import gait_policy
from envs.batch_env import BatchLocomotion
from envs.locomotion import LocomotionConfig, default_config
from experiments import _report
from hantr_rl import metrics, spec
from hantr_rl.config import override
from hantr_rl.gait import GaitParams

__all__ = ["LOOPS", "GridPoint", "Loop", "gait_env", "main", "measure", "run", "walk_speeds"]

NAME = "max_speed"
DEFAULT_STRIDES = (0.06, 0.09, 0.12, 0.15)
"""Strides of the grid [m]."""


def gait_env(num_envs: int, seed: int = 0, nthread: int = 0, **config: Any) -> BatchLocomotion:
    """A CPU batch of HAntR environments that take the gait's servo goals (``joint_absolute``).

    Args:
        num_envs: environments (one per seed).
        seed: seed of the environments' randomness.
        nthread: threads of MuJoCo's batch stepper (0: all CPUs).
        **config: :class:`envs.locomotion.LocomotionConfig` overrides (e.g. ``terrain``).
    """
    cfg: LocomotionConfig = override(default_config(), {"action_mode": "joint_absolute", **config})
    return BatchLocomotion(num_envs, config=cfg, nthread=nthread, seed=seed)


def directions(n: int) -> np.ndarray:
    """``n`` directions of travel spread over one leg spacing [rad], (n,)."""
    return np.arange(n) * spec.LEG_SPACING / max(n, 1)


def walk_speeds(r: gait_policy.GaitRollout, warmup: int) -> tuple[np.ndarray, np.ndarray]:
    """Speed along the initial heading after ``warmup`` steps (N,) [m/s], and falls (N,) 0/1."""
    xy = r.torso_pos[warmup:, :, :2]
    speed = metrics.speed_along(xy, r.heading[0], r.dt)
    fell = metrics.falls(r.fell[warmup:]) + metrics.falls(r.done[warmup:])
    return speed, (fell > 0).astype(float)


@dataclass(frozen=True)
class GridPoint:
    """One gait setting measured over the seeds.

    Attributes:
        foottip_speed: swing foottip speed [m/s].
        stride: stride [m].
        nominal: the gait's nominal support speed [m/s] (:meth:`GaitParams.support_speed`).
        speeds: measured speed of each seed (N,) [m/s].
        falls: number of seeds that fell or ended their episode.
        error: why the setting could not run (e.g. unreachable), else empty.
    """

    foottip_speed: float
    stride: float
    nominal: float
    speeds: np.ndarray
    falls: int
    error: str = ""

    @property
    def mean(self) -> float:
        """Mean speed over seeds [m/s]."""
        return float(np.mean(self.speeds)) if self.speeds.size else math.nan

    @property
    def std(self) -> float:
        """Sample standard deviation over seeds [m/s]."""
        return float(np.std(self.speeds, ddof=1)) if self.speeds.size > 1 else math.nan


@dataclass(frozen=True)
class Loop:
    """A control loop to run the grid at.

    Attributes:
        name: label in the report.
        ctrl_dt: control period of the environment and the gait [s].
        bus_schedule: the environment's bus schedule (:mod:`deploy.schedule`).
        lift_height: swing lift [m]; one period's swing step must stay below it (the gait's
            rule), which caps the foottip speed at ``lift_height / ctrl_dt``.
        speeds: swing foottip speeds of the grid [m/s].
    """

    name: str
    ctrl_dt: float
    lift_height: float
    speeds: tuple[float, ...]
    bus_schedule: str = "runtime"


LOOPS = {
    "env": Loop("environment loop", default_config().ctrl_dt, 0.03, (0.5, 0.8, 1.1, 1.4)),
    "thesis": Loop("thesis loop", spec.CONTROL_PERIOD, 0.04, (0.4, 0.6, 0.78), "thesis"),
}
"""The environment's 20 ms loop, and the thesis's 50 ms one (with the 40 mm lift that lets the
swing reach 0.78 m/s under the gait's step rule; 50 mm is outside the workspace)."""


def measure(
    loop: Loop,
    strides: Sequence[float],
    seeds: int,
    steps: int,
    warmup: int,
    nthread: int = 0,
    speeds: Sequence[float] | None = None,
) -> list[GridPoint]:
    """Walk every (foottip speed, stride) setting of ``loop`` with ``seeds`` robots at once.

    One batch (and one compiled gait policy) holds every setting's seeds, so the grid costs one
    rollout. Settings the gait rejects (e.g. a stride outside the workspace) come back with
    their error and no speeds.
    """
    dirs = directions(seeds)
    settings = [(v, s) for s in strides for v in (speeds or loop.speeds)]
    points: list[GridPoint | None] = []
    params: list[GaitParams] = []
    for v, stride in settings:
        try:
            ps = [
                GaitParams(stride=stride, foottip_speed=v, direction=float(a),
                           lift_height=loop.lift_height, mode="non_adaptive",
                           control_period=loop.ctrl_dt)
                for a in dirs
            ]  # fmt: skip
        except ValueError as e:
            points.append(GridPoint(v, stride, math.nan, np.zeros(0), 0, str(e)))
            continue
        points.append(None)
        params += ps
    if params:
        env = gait_env(len(params), seed=0, nthread=nthread, ctrl_dt=loop.ctrl_dt,
                       bus_schedule=loop.bus_schedule)  # fmt: skip
        r = gait_policy.rollout(env, params, steps)
        speed, fell = walk_speeds(r, warmup)
    out, k = [], 0
    for (v, stride), p in zip(settings, points, strict=True):
        if p is None:
            sl = slice(k, k + seeds)
            p = GridPoint(v, stride, params[k].support_speed(), speed[sl], int(fell[sl].sum()))
            k += seeds
        out.append(p)
    return out


def _best(points: Sequence[GridPoint]) -> GridPoint | None:
    valid = [p for p in points if not p.error and p.falls == 0]
    return max(valid, key=lambda p: p.mean) if valid else None


def run(
    out: Path,
    seeds: int = 5,
    loops: Sequence[str] = tuple(LOOPS),
    strides: Sequence[float] = DEFAULT_STRIDES,
    seconds: float = 6.0,
    warmup_s: float = 1.0,
    nthread: int = 0,
    speeds: Sequence[float] | None = None,
) -> tuple[dict[str, list[GridPoint]], str]:
    """Measure the grid of every loop, write ``report.md`` and ``speed_grid.png``."""
    t0 = time.perf_counter()
    results: dict[str, list[GridPoint]] = {}
    for name in loops:
        loop = LOOPS[name]
        steps, warmup = int(round(seconds / loop.ctrl_dt)), int(round(warmup_s / loop.ctrl_dt))
        if not 0 < warmup < steps - 1:
            raise ValueError(f"need 0 < warmup_s < seconds, got {warmup_s} and {seconds}")
        results[name] = measure(loop, strides, seeds, steps, warmup, nthread, speeds)
    wall = time.perf_counter() - t0
    th_mean, th_std = spec.THESIS_MAX_SPEED
    head_rows, grids, verdicts = [], [], []
    for name, points in results.items():
        loop = LOOPS[name]
        label = f"{loop.name} ({loop.ctrl_dt * 1e3:.0f} ms, lift {loop.lift_height * 1e3:.0f} mm)"
        best = _best(points)
        if best is None:
            head_rows.append([f"simulation, {label}", math.nan, math.nan, seeds, "all fell"])
            verdicts.append(f"- {label}: no setting walked without a fall.")
        else:
            head_rows.append([
                f"simulation, {label}", best.mean, best.std, seeds,
                f"stride {best.stride * 1e3:.0f} mm, foottip {best.foottip_speed:g} m/s",
            ])  # fmt: skip
            verdicts.append(
                f"- {label}: best {best.mean:.3f} m/s vs the thesis's {th_mean:.3f} +- "
                f"{th_std:.3f} m/s ({best.mean - th_mean:+.3f} m/s, "
                f"{(best.mean - th_mean) / th_std:+.1f} thesis standard deviations); the "
                f"fastest settings reach {best.mean / best.nominal:.0%} of their nominal speed "
                "(the servos cannot follow the swing)."
            )
        rows = [
            [p.stride * 1e3, p.foottip_speed, p.nominal, p.mean, p.std, f"{p.falls}/{seeds}",
             p.error[:70] if p.error else ""]
            for p in points
        ]  # fmt: skip
        grids += [
            f"### {label}",
            "",
            _report.markdown_table(
                [
                    "stride [mm]",
                    "foottip speed [m/s]",
                    "nominal speed [m/s]",
                    "sim speed [m/s]",
                    "sim std [m/s]",
                    "falls",
                    "note",
                ],
                rows,
            ),  # fmt: skip
            "",
        ]
    head_rows.append(["thesis (4.3.2)", th_mean, th_std, 5, "not given"])
    head = _report.markdown_table(
        ["", "max speed [m/s]", "std [m/s]", "runs", "setting"], head_rows
    )
    _plot(results, out / "speed_grid.png")
    lines = [
        "# Maximum speed of the fixed tripod gait (thesis 4.3.2)",
        "",
        f"Non-adaptive tripod gait on flat ground, {seeds} seeds (randomised robots, directions "
        f"spread over {math.degrees(spec.LEG_SPACING):.0f} deg), {seconds:g} s each, speed "
        f"measured after {warmup_s:g} s; a setting counts only if no seed fell.",
        "",
        head,
        "",
        *grids,
        "![speed grid](speed_grid.png)",
        "",
        "## Differences from the thesis",
        "",
        *verdicts,
        "- The thesis gives neither the stride nor the foottip speed of its fastest walk; the "
        "grid's best point is the simulation's answer to 'as fast as it goes'.",
        "- Speed here is displacement over time; the thesis filtered Apriltag velocities with "
        "a 20-sample moving average and reported the result with its spread.",
        "",
        f"Simulation took {wall:.0f} s.",
    ]
    text = "\n".join(lines) + "\n"
    _report.atomic_write_text(out / "report.md", text)
    return results, text


def _plot(results: dict[str, list[GridPoint]], path: Path) -> Path:
    fig, axes = _report.new_figure(1, len(results), figsize=(6.0 * len(results), 4.0),
                                   squeeze=False)  # fmt: skip
    m, s = spec.THESIS_MAX_SPEED
    for ax, (name, points) in zip(axes[0], results.items(), strict=True):
        for stride in sorted({p.stride for p in points}):
            ps = [p for p in points if p.stride == stride and not p.error]
            if not ps:
                continue
            x = [p.foottip_speed for p in ps]
            ax.errorbar(x, [p.mean for p in ps], yerr=[p.std for p in ps], marker="o",
                        capsize=3, label=f"stride {stride * 1e3:.0f} mm")  # fmt: skip
            ax.plot(x, [p.nominal for p in ps], ":", color="grey")
            for p in ps:
                if p.falls:
                    ax.plot(p.foottip_speed, p.mean, "x", color="red", ms=9)
        ax.axhspan(m - s, m + s, color="tab:green", alpha=0.2, label="thesis max speed +- std")
        loop = LOOPS[name]
        ax.set_title(f"{loop.name}, {loop.ctrl_dt * 1e3:.0f} ms")
        ax.set_xlabel("swing foottip speed [m/s]")
        ax.set_ylabel("torso speed [m/s] (dotted: nominal; x: a seed fell)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _report.save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m experiments.max_speed [--out DIR] [--seeds N] ...``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help=f"output folder (default out/experiments/{NAME})")
    ap.add_argument("--seeds", type=int, default=5, help="runs per setting (the thesis made 5)")
    ap.add_argument("--loops", nargs="+", default=list(LOOPS), choices=tuple(LOOPS))
    ap.add_argument("--speeds", type=float, nargs="+", default=None, help="[m/s] (all loops)")
    ap.add_argument("--strides", type=float, nargs="+", default=list(DEFAULT_STRIDES), help="[m]")
    ap.add_argument("--seconds", type=float, default=6.0, help="walk per run [s]")
    ap.add_argument("--warmup", type=float, default=1.0, help="start-up not measured [s]")
    ap.add_argument("--nthread", type=int, default=0, help="MuJoCo threads (0: all CPUs)")
    args = ap.parse_args(argv)
    if args.seeds < 2:
        ap.error("--seeds must be >= 2 (a spread needs two runs)")
    out = _report.out_dir(NAME, args.out)
    _, text = run(out, args.seeds, tuple(args.loops), args.strides, args.seconds, args.warmup,
                  args.nthread, args.speeds)  # fmt: skip
    print(text)
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
