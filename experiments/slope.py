"""Slope balancing: the largest quasistatic tilt HAntR sustains with 4 DoF and with 3 DoF legs.

Thesis 4.3.3 (Table 8): the feet stand on a supporting hexagon of circumradius ``r`` in a plane
parallel to R0's xy plane, ``h`` below R0 (``spec.SLOPE_HEXAGON``), so the torso tilts with the
supporting plane; the plane is tilted slowly while the loop computes new leg positions every
48 ms (``spec.SLOPE_CONTROL_PERIOD``). With 4 DoF the IKT's ideal foottip orientation ``o`` is
the gravity direction the IMU measures, expressed in R0, so every leg's Femur-Tibia plane
contains gravity and the legs push along it; with 3 DoF ``q0 = 0`` (``o = -z`` of R0, the
PhantomX-like leg), so the joint goals never change. The thesis measured 43.5 deg vs 37.2 deg
and a mean Femur-Tibia regulating error of 3.5 vs 8.4 ticks; all its runs ended by slipping.

Simulation (SI units):

- The MuJoCo model on flat ground; the slope is made by tilting gravity by ``angle`` towards
  the downhill azimuth ``psi`` (the same physics as a tilted plane, and the floor stays a plane
  through the origin). The robot starts level with its feet on the hexagon and settles, then
  the tilt ramps at ``rate``.
- Every control period: gravity in R0 from the torso orientation (the IMU), the IKT of the six
  hexagon corners with that ``o`` (4 DoF) or ``-z`` (3 DoF), servo goals for the legs the IKT
  solves (an unsolved leg keeps its last goal, and the first such angle is recorded), the AX-12A
  torque law before every physics step, and a joint reading ``read_latency`` before the period's
  end, quantised to ticks.
- A run ends when the torso runs away (its mean horizontal speed over the last ``slip_window``
  exceeds ``slip_speed``) or at ``max_angle``. The tilt is then held for ``confirm_time`` to
  classify the end: **tip** (the torso tilts more than ``tip_angle`` from the floor's normal),
  **collapse** (the torso falls below half of ``h``), **slip** (a loaded foot slides
  ``foot_slide`` along the floor), else **sag** (the legs give way, dragging unloaded feet).
  The sustained angle is the tilt one window before the run-away was detected. Also recorded:
  the first tilt at which a foot lifts off (carries no load), at which a loaded foot has slid
  ``foot_slide`` along the floor, and at which the IKT fails (such a leg keeps its last goal;
  the robot may stand beyond it).
- Seeds vary the downhill azimuth (uniform over one leg spacing, by the six-fold symmetry) and
  each Tibia's length by up to ``spec.TIBIA_LENGTH_TOLERANCE`` (the built robot's uneven cuts).

Run ``python -m experiments.slope --out DIR --seeds N``.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from envs import hantr_model as hm
from envs.servo import ServoParams, servo_torque
from experiments import _report
from hantr_rl import kinematics_np, spec

__all__ = ["MODES", "SlopeConfig", "SlopeResult", "hexagon_feet", "main", "run", "run_slope"]

NAME = "slope"
MODES = ("4dof", "3dof")
"""``4dof``: o = measured gravity in R0; ``3dof``: q0 = 0 (o = -z of R0)."""
ENDS = ("slip", "tip", "sag", "collapse", "max_angle")

_DOWN = np.array([0.0, 0.0, -1.0])
_GRAVITY = 9.81
_LIFTOFF_FORCE = 0.1
"""A foot whose touch sensor reads less than this normal force [N] carries no load."""
_FEMUR_TIBIA = np.array(
    [spec.servo_id(leg, j) for leg in range(spec.NUM_LEGS) for j in (spec.FEMUR, spec.TIBIA)]
)


@dataclass(frozen=True)
class SlopeConfig:
    """What the slope experiment varies (SI units).

    Attributes:
        radius: circumradius of the supporting hexagon [m] (``spec.SLOPE_HEXAGON``).
        height: distance of the hexagon's plane below R0 [m].
        rate: tilt rate [rad/s]; quasistatic.
        max_angle: the ramp stops here [rad].
        settle: time at zero tilt before the ramp [s].
        ctrl_dt: control period [s] (the thesis's 48 ms loop).
        sim_dt: physics step [s].
        read_latency: age of the joint reading at the end of a period [s]. The slope loop
            keeps one reading instant for all joints (the mid-point of the environment's former
            2-12 ms read age); it does not yet run a :mod:`deploy.schedule` bus schedule.
        slip_speed: torso speed that counts as slipping [m/s]; MuJoCo's soft-contact creep at
            the model's ``impratio`` stays well below it until the friction limit.
        slip_window: time over which that speed is averaged [s].
        tip_angle: torso tilt from the floor's normal that counts as tipping [rad].
        foot_slide: a loaded foot that moved this far along the floor has slipped [m].
        confirm_time: after a run-away is detected, the tilt is held this long to classify
            it [s].
        friction: sliding friction of the feet; ``None`` keeps the model's default.
        noslip_iterations: MuJoCo noslip solver iterations (0: the soft contacts creep).
        cone: friction cone. ``elliptic`` is Coulomb's cone; the model's default
            ``pyramidal`` (cheaper in MJX) lets feet loaded at about 0.4 of the friction
            coefficient slide when the force points between the pyramid's edges.
        servo: servo parameters of every joint.
        model_options: extra :class:`envs.hantr_model.ModelOptions` fields.
    """

    radius: float = spec.SLOPE_HEXAGON[0]
    height: float = spec.SLOPE_HEXAGON[1]
    rate: float = math.radians(1.0)
    max_angle: float = math.radians(60.0)
    settle: float = 1.0
    ctrl_dt: float = spec.SLOPE_CONTROL_PERIOD
    sim_dt: float = 0.002
    read_latency: float = 0.007
    slip_speed: float = 0.01
    slip_window: float = 0.5
    tip_angle: float = math.radians(10.0)
    foot_slide: float = 0.005
    confirm_time: float = 2.0
    friction: float | None = None
    noslip_iterations: int = 10
    cone: str = "elliptic"
    servo: ServoParams = field(default_factory=ServoParams)
    model_options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        """Validate on construction, naming the field to fix."""
        for name in ("radius", "height", "rate", "max_angle", "ctrl_dt", "sim_dt", "slip_speed",
                     "slip_window", "tip_angle", "foot_slide", "confirm_time"):  # fmt: skip
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.settle < 0 or not 0 <= self.read_latency < self.ctrl_dt:
            raise ValueError("settle must be >= 0 and read_latency in [0, ctrl_dt)")
        ratio = self.ctrl_dt / self.sim_dt
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"ctrl_dt {self.ctrl_dt} must be a multiple of sim_dt {self.sim_dt}")
        if self.friction is not None and not self.friction > 0:
            raise ValueError(f"friction must be positive, got {self.friction}")
        _, status = kinematics_np.body_ikt(hexagon_feet(self.radius, self.height), _DOWN)
        if np.any(status != kinematics_np.IKStatus.OK):
            raise ValueError(
                f"the hexagon r={self.radius} m, h={self.height} m is not reachable level "
                f"(IKT statuses {status.tolist()})"
            )

    @property
    def n_substeps(self) -> int:
        """Physics steps per control period."""
        return int(round(self.ctrl_dt / self.sim_dt))


def hexagon_feet(radius: float, height: float) -> np.ndarray:
    """Supporting hexagon corners in R0, one per leg at its azimuth, (6, 3) [m]."""
    az = spec.LEG_AZIMUTH
    return np.stack([radius * np.cos(az), radius * np.sin(az), np.full(spec.NUM_LEGS, -height)], -1)


@dataclass(frozen=True)
class SlopeResult:
    """One slope-balancing run.

    Attributes:
        mode: ``4dof`` or ``3dof``.
        seed: the run's seed.
        azimuth: downhill direction in the world [rad].
        angle: largest sustained tilt [rad].
        end: why the run ended, one of :data:`ENDS`.
        ikt_angle: first tilt at which the IKT could not solve a leg [rad] (NaN if never).
        liftoff_angle: first tilt at which a foot carried no load [rad] (NaN if never).
        foot_slide_angle: first tilt at which a loaded foot had slid ``foot_slide`` from where
            it stood when the ramp began [rad] (NaN if never).
        torso_shift: horizontal torso displacement from the ramp's start to the sustained angle
            [m]: the stance's compliance shifts the centre of mass downhill.
        com_height: height of the whole robot's centre of mass above the floor when the ramp
            starts [m].
        peak_torque: largest joint torque up to the sustained angle, a fraction of stall [-].
        ft_error_mean: mean ``|goal - present|`` of the 12 Femur and Tibia joints over the
            ramp up to the end [ticks].
        ft_error_end: the same over the last ``slip_window`` before the end [ticks].
        trace_angle: tilt at each control period [rad], (T,).
        trace_ft_error: mean Femur-Tibia error at each period [ticks], (T,).
    """

    mode: str
    seed: int
    azimuth: float
    angle: float
    end: str
    ikt_angle: float
    liftoff_angle: float
    foot_slide_angle: float
    torso_shift: float
    com_height: float
    peak_torque: float
    ft_error_mean: float
    ft_error_end: float
    trace_angle: np.ndarray
    trace_ft_error: np.ndarray


def _model(cfg: SlopeConfig, rng: np.random.Generator) -> tuple[mujoco.MjModel, hm.ModelIndices]:
    opts = dict(cfg.model_options)
    opts.update(terrain="flat", timestep=cfg.sim_dt, cone=cfg.cone)
    m = hm.make_mj_model(**opts)
    idx = hm.model_indices(m)
    if cfg.friction is not None:
        m.geom_friction[idx.foot_geom_id, 0] = cfg.friction
    # MuJoCo's soft contacts let a loaded foot creep below the friction limit (about 1 mm/s on
    # a 0.2 rad slope at the model's impratio, see envs.hantr_model); over a quasistatic ramp of
    # tens of seconds that alone would walk the feet off the hexagon. The noslip solver removes
    # the creep, so feet slide only when static friction is exceeded, as rubber on a floor.
    m.opt.noslip_iterations = cfg.noslip_iterations
    # Uneven Tibia tubes: move each foot along its knee-to-foot direction.
    delta = rng.uniform(-spec.TIBIA_LENGTH_TOLERANCE, spec.TIBIA_LENGTH_TOLERANCE, spec.NUM_LEGS)
    pos = m.site_pos[idx.foot_site_id]
    shift = pos / np.linalg.norm(pos, axis=-1, keepdims=True) * delta[:, None]
    m.site_pos[idx.foot_site_id] += shift
    m.geom_pos[idx.foot_geom_id] += shift
    return m, idx


def _gravity_in_r0(d: mujoco.MjData, idx: hm.ModelIndices, g_world: np.ndarray) -> np.ndarray:
    """What the IMU's gravity estimate gives: the unit gravity direction in R0."""
    rot = d.xmat[idx.torso_body_id].reshape(3, 3)
    g = rot.T @ g_world
    return g / np.linalg.norm(g)


def run_slope(cfg: SlopeConfig, mode: str, seed: int) -> SlopeResult:
    """Tilt the ground under HAntR until it slips, tips or collapses (see the module doc)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    rng = np.random.default_rng(seed)
    azimuth = float(rng.uniform(0.0, spec.LEG_SPACING))
    m, idx = _model(cfg, rng)
    d = mujoco.MjData(m)
    feet = hexagon_feet(cfg.radius, cfg.height)
    q0, _ = kinematics_np.body_ikt(feet, _DOWN)
    goal = q0.reshape(-1).copy()
    fq = idx.free_qpos_adr
    d.qpos[fq : fq + 3] = [0.0, 0.0, cfg.height + spec.FOOTTIP_RADIUS + 1e-3]
    d.qpos[fq + 3 : fq + 7] = [1.0, 0.0, 0.0, 0.0]
    d.qpos[idx.qpos_adr] = goal
    mujoco.mj_forward(m, d)
    downhill = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])

    read_at = min(max(cfg.n_substeps - 1 - int(round(cfg.read_latency / cfg.sim_dt)), 0),
                  cfg.n_substeps - 1)  # fmt: skip
    window = max(1, int(round(cfg.slip_window / cfg.ctrl_dt)))
    n_settle = int(round(cfg.settle / cfg.ctrl_dt))
    n_ramp = int(math.ceil(cfg.max_angle / (cfg.rate * cfg.ctrl_dt)))
    angles, errors, torso_xy, torques = [], [], [], []
    ikt_angle = liftoff_angle = foot_slide_angle = com_height = math.nan
    feet_start = None
    end, confirm_until = "max_angle", None
    feet_at_detection = np.zeros((spec.NUM_LEGS, 2))
    n_confirm = int(round(cfg.confirm_time / cfg.ctrl_dt))
    ramp_k = 0  # ramp steps taken; frozen while a run-away is being classified
    for k in range(n_settle + n_ramp + n_confirm + 1):
        if confirm_until is None:
            ramp_k = min(k - n_settle, n_ramp)
        angle = min(max(ramp_k, 0) * cfg.rate * cfg.ctrl_dt, cfg.max_angle)
        g_world = _GRAVITY * (math.sin(angle) * downhill + math.cos(angle) * _DOWN)
        m.opt.gravity[:] = g_world
        o = _gravity_in_r0(d, idx, g_world) if mode == "4dof" else _DOWN
        # 4 DoF "was allowed to reach under the robot body" (thesis 4.3); 3 DoF was not.
        q, status = kinematics_np.body_ikt(feet, o, reach_under=mode == "4dof")
        ok = status == kinematics_np.IKStatus.OK
        if not ok.all() and math.isnan(ikt_angle):
            ikt_angle = angle
        goal = np.where(np.repeat(ok, spec.JOINTS_PER_LEG), q.reshape(-1), goal)
        goal_ticks = np.rint(goal / spec.AX12_RAD_PER_TICK)
        read_q = d.qpos[idx.qpos_adr].copy()
        tau_peak = 0.0
        for sub in range(cfg.n_substeps):
            tau = servo_torque(goal, d.qpos[idx.qpos_adr], d.qvel[idx.dof_adr], cfg.servo)
            tau_peak = max(tau_peak, float(np.max(np.abs(tau))))
            d.ctrl[idx.actuator_id] = tau
            mujoco.mj_step(m, d)
            if sub == read_at:
                read_q = d.qpos[idx.qpos_adr].copy()
        present = np.rint(read_q / spec.AX12_RAD_PER_TICK)
        if confirm_until is None:
            errors.append(float(np.mean(np.abs(goal_ticks - present)[_FEMUR_TIBIA])))
            angles.append(angle)
            torques.append(tau_peak)
        torso_xy.append(d.qpos[fq : fq + 2].copy())
        if k < n_settle:
            continue
        feet_now = d.site_xpos[idx.foot_site_id][:, :2].copy()
        if feet_start is None:
            feet_start = feet_now
            com_height = float(d.subtree_com[idx.torso_body_id][2])  # floor at z = 0
        touch = d.sensordata[idx.touch_adr]
        if math.isnan(liftoff_angle) and np.any(touch < _LIFTOFF_FORCE):
            liftoff_angle = angle
        slid = np.linalg.norm(feet_now - feet_start, axis=-1) > cfg.foot_slide
        if math.isnan(foot_slide_angle) and np.any(slid & (touch >= _LIFTOFF_FORCE)):
            foot_slide_angle = angle
        zaxis = d.xmat[idx.torso_body_id].reshape(3, 3)[:, 2]
        if not np.all(np.isfinite(d.qpos)) or d.qpos[fq + 2] < 0.5 * cfg.height:
            end = "collapse"
            break
        if math.acos(min(1.0, float(zaxis[2]))) > cfg.tip_angle:
            end = "tip"
            break
        if confirm_until is None and len(torso_xy) > window:
            speed = np.linalg.norm(torso_xy[-1] - torso_xy[-1 - window]) / (window * cfg.ctrl_dt)
            if speed > cfg.slip_speed:
                # The torso runs away: hold the tilt for confirm_time to tell a fall (it tips),
                # feet sliding down (slip) and legs giving way without either (sag).
                confirm_until = k + int(round(cfg.confirm_time / cfg.ctrl_dt))
                feet_at_detection = feet_now
        if confirm_until is not None and k >= confirm_until:
            moved = np.linalg.norm(feet_now - feet_at_detection, axis=-1)
            loaded = d.sensordata[idx.touch_adr] >= _LIFTOFF_FORCE
            end = "slip" if np.any((moved > cfg.foot_slide) & loaded) else "sag"
            break
        if confirm_until is None and ramp_k >= n_ramp:
            break
    angles_a, errors_a = np.asarray(angles), np.asarray(errors)
    ramp = slice(n_settle, None)
    last = len(angles_a) - 1 if end == "max_angle" else max(len(angles_a) - 1 - window, 0)
    sustained = float(angles_a[last])  # a run-away began somewhere in the detection window
    shift = float(np.linalg.norm(torso_xy[last] - torso_xy[min(n_settle, last)]))
    return SlopeResult(
        mode=mode,
        seed=seed,
        azimuth=azimuth,
        angle=sustained,
        end=end,
        ikt_angle=ikt_angle,
        liftoff_angle=liftoff_angle,
        foot_slide_angle=foot_slide_angle,
        torso_shift=shift,
        com_height=com_height,
        peak_torque=float(np.max(torques[: last + 1])) / spec.AX12_STALL_TORQUE,
        ft_error_mean=float(np.mean(errors_a[ramp])) if errors_a[ramp].size else math.nan,
        ft_error_end=float(np.mean(errors_a[-window:])),
        trace_angle=angles_a,
        trace_ft_error=errors_a,
    )


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------
def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray([x for x in values if not math.isnan(x)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def summary_table(results: Sequence[SlopeResult]) -> tuple[str, dict[str, dict[str, float]]]:
    """Table 8 layout, simulation next to the thesis; also the numbers as a dict per mode."""
    thesis = {"4dof": spec.THESIS_SLOPE_4DOF, "3dof": spec.THESIS_SLOPE_3DOF}
    rows, numbers = [], {}
    for mode in MODES:
        rs = [r for r in results if r.mode == mode]
        if not rs:
            continue
        ang, ang_sd = _mean_std([math.degrees(r.angle) for r in rs])
        err, err_sd = _mean_std([r.ft_error_mean for r in rs])
        err_end, _ = _mean_std([r.ft_error_end for r in rs])
        ikt = [math.degrees(r.ikt_angle) for r in rs if not math.isnan(r.ikt_angle)]
        lift, _ = _mean_std([math.degrees(r.liftoff_angle) for r in rs])
        slide, _ = _mean_std([math.degrees(r.foot_slide_angle) for r in rs])
        ends = {e: sum(r.end == e for r in rs) for e in ENDS}
        numbers[mode] = {"angle_deg": ang, "ft_error": err, "ft_error_end": err_end}
        rows.append([
            mode.replace("dof", " DoF"), len(rs),
            f"{ang:.1f} ± {ang_sd:.1f}", f"{math.degrees(thesis[mode][0]):.1f}",
            f"{err:.1f} ± {err_sd:.1f}", f"{err_end:.1f}", f"{thesis[mode][1]:.1f}",
            ", ".join(f"{e} {n}" for e, n in ends.items() if n),
            f"{lift:.1f}", f"{slide:.1f}",
            f"{len(ikt)} (first {min(ikt):.1f})" if ikt else "0",
        ])  # fmt: skip
    table = _report.markdown_table(
        ["experiment", "runs", "sim angle [deg]", "thesis angle [deg]",
         "sim F-T error, ramp mean [ticks]", "sim F-T error at the end [ticks]",
         "thesis F-T error [ticks]", "ended by", "first foot lift-off [deg]",
         "first foot slide [deg]", "runs with an IKT failure (first [deg])"],
        rows,
    )  # fmt: skip
    return table, numbers


def plot_traces(results: Sequence[SlopeResult], path: Path) -> Path:
    """Femur-Tibia error against tilt, one line a run, per mode."""
    fig, ax = _report.new_figure(1, 1, figsize=(6.5, 4.0))
    colours = {"4dof": "tab:green", "3dof": "tab:orange"}
    for mode in MODES:
        for i, r in enumerate(x for x in results if x.mode == mode):
            ramp = r.trace_angle > 0
            ax.plot(
                np.degrees(r.trace_angle[ramp]),
                r.trace_ft_error[ramp],
                color=colours[mode],
                lw=0.9,
                alpha=0.8,
                label=mode.replace("dof", " DoF") if i == 0 else None,
            )
            ax.plot(math.degrees(r.angle), r.ft_error_end, "x", color=colours[mode])
    for mode, (angle, err) in (("4dof", spec.THESIS_SLOPE_4DOF), ("3dof", spec.THESIS_SLOPE_3DOF)):
        ax.plot(
            math.degrees(angle),
            err,
            "o",
            mfc="none",
            ms=9,
            color=colours[mode],
            label=f"thesis {mode.replace('dof', ' DoF')}",
        )
    ax.set_xlabel("slope angle [deg]")
    ax.set_ylabel("mean |goal - present|, Femur and Tibia [ticks]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _report.save_figure(fig, path)


def differences(
    numbers: dict[str, dict[str, float]],
    results: Sequence[SlopeResult],
    radius: float = spec.SLOPE_HEXAGON[0],
) -> list[str]:
    """An honest account of where the simulation differs from Table 8 (hexagon ``radius``)."""
    out = []
    thesis = {"4dof": spec.THESIS_SLOPE_4DOF, "3dof": spec.THESIS_SLOPE_3DOF}
    for mode, n in numbers.items():
        t_angle, t_err = math.degrees(thesis[mode][0]), thesis[mode][1]
        out.append(
            f"- {mode.replace('dof', ' DoF')}: sim {n['angle_deg']:.1f} deg vs thesis "
            f"{t_angle:.1f} deg ({n['angle_deg'] - t_angle:+.1f}); Femur-Tibia error "
            f"{n['ft_error']:.1f} vs {t_err:.1f} ticks."
        )
    if "4dof" in numbers and "3dof" in numbers:
        d_sim = numbers["4dof"]["angle_deg"] - numbers["3dof"]["angle_deg"]
        d_th = math.degrees(spec.THESIS_SLOPE_4DOF[0] - spec.THESIS_SLOPE_3DOF[0])
        out.append(f"- 4 DoF minus 3 DoF: sim {d_sim:+.1f} deg, thesis {d_th:+.1f} deg.")
    ikt = [r for r in results if r.mode == "4dof" and not math.isnan(r.ikt_angle)]
    if ikt:
        first = min(math.degrees(r.ikt_angle) for r in ikt)
        out.append(
            f"- With o = gravity, the IKT could not solve some leg from {first:.1f} deg on in "
            f"{len(ikt)} of {sum(r.mode == '4dof' for r in results)} runs: the hexagon's feet "
            "sit only 48 mm outside J0 radially but 188.5 mm below it, nearly along gravity, so "
            "a small tilt of o turns the Femur-Tibia plane far (Trochanter yaw) until a Tibia "
            "limit is hit; such legs kept their last goal."
        )
    for mode in numbers:
        rs = [r for r in results if r.mode == mode]
        lift, _ = _mean_std([math.degrees(r.liftoff_angle) for r in rs])
        shift, _ = _mean_std([r.torso_shift * 1e3 for r in rs])
        peak, _ = _mean_std([r.peak_torque for r in rs])
        com, _ = _mean_std([r.com_height for r in rs])
        edge = math.degrees(math.atan(radius * math.cos(spec.LEG_SPACING / 2) / com))
        corner = math.degrees(math.atan(radius / com))
        out.append(
            f"- {mode.replace('dof', ' DoF')} mechanism: a foot first carries no load at "
            f"{lift:.1f} deg on average (uneven Tibias; the compliant stance passes load "
            f"downhill); by the sustained angle the torso has shifted {shift:.0f} mm downhill "
            f"and the largest joint torque has reached {peak:.0%} of stall. A rigid robot with "
            f"its centre of mass {com * 1e3:.0f} mm high would tip only at {edge:.0f} (hexagon "
            f"edge) to {corner:.0f} deg (corner)."
        )
    out.append(
        "- The model's default foot friction is tan(43.5 deg), taken from this very table "
        "(its runs ended by slipping), so the slip angle is not an independent prediction."
    )
    return out


def run(
    out: Path, seeds: int = 5, modes: Sequence[str] = MODES, **overrides: Any
) -> tuple[list[SlopeResult], str]:
    """Run ``seeds`` tilts per mode, write ``report.md`` and ``ft_error_vs_angle.png``."""
    cfg = SlopeConfig(**overrides)
    t0 = time.perf_counter()
    results = [run_slope(cfg, mode, seed) for mode in modes for seed in range(seeds)]
    seconds = time.perf_counter() - t0
    table, numbers = summary_table(results)
    per_run = _report.markdown_table(
        ["mode", "seed", "downhill azimuth [deg]", "angle [deg]", "end", "IKT failure [deg]",
         "lift-off [deg]", "foot slide [deg]", "torso shift [mm]", "peak torque / stall",
         "F-T error ramp [ticks]", "F-T error end [ticks]"],
        [[r.mode, r.seed, math.degrees(r.azimuth), math.degrees(r.angle), r.end,
          math.degrees(r.ikt_angle), math.degrees(r.liftoff_angle),
          math.degrees(r.foot_slide_angle), r.torso_shift * 1e3, r.peak_torque,
          r.ft_error_mean, r.ft_error_end]
         for r in results],
    )  # fmt: skip
    plot_traces(results, out / "ft_error_vs_angle.png")
    lines = [
        "# Slope balancing (thesis 4.3.3, Table 8)",
        "",
        f"Supporting hexagon r = {cfg.radius * 1e3:.0f} mm, h = {cfg.height * 1e3:.0f} mm; "
        f"gravity tilted at {math.degrees(cfg.rate):.2g} deg/s, legs recomputed every "
        f"{cfg.ctrl_dt * 1e3:.0f} ms; slip = torso faster than {cfg.slip_speed * 1e3:.0f} mm/s "
        f"over {cfg.slip_window:.2g} s, tip = torso tilted {math.degrees(cfg.tip_angle):.0f} deg "
        f"off the floor normal; servo compliance slope {cfg.servo.compliance_slope:g} ticks. "
        "Mean ± standard deviation over runs.",
        "",
        table,
        "",
        per_run,
        "",
        "![Femur-Tibia error vs slope angle](ft_error_vs_angle.png)",
        "",
        "## Differences from the thesis",
        "",
        *differences(numbers, results, cfg.radius),
        "",
        f"Simulation took {seconds:.1f} s.",
    ]
    text = "\n".join(lines) + "\n"
    _report.atomic_write_text(out / "report.md", text)
    return results, text


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m experiments.slope [--out DIR] [--seeds N] [--rate DEG/S]``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help=f"output folder (default out/experiments/{NAME})")
    ap.add_argument("--seeds", type=int, default=5, help="runs per mode (the thesis made >= 5)")
    ap.add_argument("--rate", type=float, default=1.0, help="tilt rate [deg/s]")
    ap.add_argument("--max-angle", type=float, default=60.0, help="[deg]")
    ap.add_argument("--friction", type=float, default=None, help="foot sliding friction [-]")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument(
        "--compliance-slope",
        type=float,
        default=ServoParams().compliance_slope,
        help="AX-12A compliance slope of every servo [ticks] (sensitivity: smaller is stiffer)",
    )
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    out = _report.out_dir(NAME, args.out)
    _, text = run(
        out,
        seeds=args.seeds,
        modes=tuple(args.modes),
        rate=math.radians(args.rate),
        max_angle=math.radians(args.max_angle),
        friction=args.friction,
        servo=ServoParams(compliance_slope=args.compliance_slope),
    )
    print(text)
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
