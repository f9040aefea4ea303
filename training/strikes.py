"""Adaptive foot-strike thresholds for a training run: collect, fit with optax, score vs Table 6.

The thesis's open problem (4.2): a strike threshold that adapts to the leg's motion instead of
Table 6's fixed values. :func:`collect` runs the tripod gait on the CPU batch with detection
switched off, the simulator's true contact ending each descent a few periods after touchdown
(:func:`envs.gait_policy.rollout`'s contact oracle), so that every descent's regulating errors
are recorded in the air and in contact. :func:`fit_and_score` fits a
:class:`hantr_rl.thresholds.ThresholdModel` on half of the directions of travel and scores it and
Table 6 on the other half, per terrain and foottip speed, as a latched detector fires
(:func:`hantr_rl.thresholds.score`).

``python train.py`` calls :func:`fit_for_run` after the policy (``thresholds.enabled``): the
model is fitted on the gait that ``hantr-deploy --gait tripod`` walks (``thresholds.gait``), saved
as ``threshold_model.npz`` beside the checkpoints and exported into the bundle; its scores go to
``thresholds.json``. ``python -m experiments.thresholds`` is the same comparison with its own
report and plot.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hantr_rl import metrics
from hantr_rl import thresholds as th
from hantr_rl.atomic import write_text_atomic
from hantr_rl.gait import GaitParams

TERRAIN_OPTIONS: dict[str, dict[str, Any]] = {
    "flat": {},
    "rough_low": {"terrain": "rough", "rough_amplitude": 0.02},
    "rough_high": {"terrain": "rough", "rough_amplitude": 0.04},
}
"""Terrains of the strike data: :class:`envs.locomotion.LocomotionConfig` overrides."""
THRESHOLD_FILE = "threshold_model.npz"
"""The fitted model in a run directory and in its bundle."""
REPORT_FILE = "thresholds.json"
"""Held-out scores of the fitted model and Table 6, in a run directory."""
STAT_KEYS = ("precision", "recall", "latency", "midair_stops")
"""Scores per terrain and foottip speed (means over the held-out episodes)."""
NEVER_FIRES = 1e6
"""[ticks] the threshold of the data runs: detection is off, the contact oracle ends descents."""


@dataclass(frozen=True)
class StrikeFitConfig:
    """How a run fits its strike thresholds (``thresholds.*`` of the training config)."""

    enabled: bool = True
    """Fit thresholds after the policy and put them into the bundle."""
    foottip_speeds: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
    """Foottip speeds of the data [m/s], Table 6's span: from 0.7 m/s no foot of the default gait
    touches down inside segment C, and the detector must learn to hold off there
    (``experiments.detectors.SPEEDS``)."""
    terrains: tuple[str, ...] = ("flat", "rough_low", "rough_high")
    """Terrains of the data, from :data:`TERRAIN_OPTIONS` (2 and 4 cm rough ground)."""
    directions: int = 4
    """Directions of travel per speed, evenly spaced: half to fit, half to score (even)."""
    seconds: float = 4.0
    """Length of each data rollout [s]."""
    oracle_delay: int = 3
    """Control periods of true contact before the oracle ends a descent."""
    w_false: float = 10.0
    """Cost of a mid-air signal (false strike) against one period of detection delay."""
    fit_steps: int = 500
    """optax Adam steps (full batch) of the Jacobian-scaled threshold."""
    detector: bool = True
    """Also fit the learned strike detectors (:mod:`training.detectors`), keep the
    one with the best held-out F1 as ``strike_detector.npz`` and export it into the bundle."""
    detector_hidden: tuple[int, ...] = (8,)
    """Hidden layer widths of the classifier."""
    detector_steps: int = 2000
    """optax Adam steps (full batch) of the classifier."""
    gait: GaitParams = field(default_factory=GaitParams)
    """The gait the thresholds are for: its geometry (body height, stance, descent) shapes the
    errors; its direction and foottip speed are replaced by the data's."""

    def __post_init__(self) -> None:
        """Validate on the host."""
        if self.directions < 2 or self.directions % 2:
            raise ValueError(
                f"thresholds.directions must be an even number >= 2 (half fit, half score), "
                f"got {self.directions}"
            )
        if not self.foottip_speeds or min(self.foottip_speeds) <= 0:
            raise ValueError("thresholds.foottip_speeds must be a non-empty list of speeds > 0")
        bad = [t for t in self.terrains if t not in TERRAIN_OPTIONS]
        if bad or not self.terrains:
            raise ValueError(
                f"thresholds.terrains must be from {sorted(TERRAIN_OPTIONS)}, got {bad}"
            )
        if not self.seconds > 0 or self.oracle_delay < 1 or self.fit_steps < 1:
            raise ValueError("thresholds.seconds, oracle_delay and fit_steps must be positive")
        if self.detector_steps < 1 or not self.detector_hidden or min(self.detector_hidden) < 1:
            raise ValueError(
                "thresholds.detector_steps must be >= 1 and detector_hidden a non-empty list "
                "of widths >= 1"
            )


def rollouts(
    terrain_options: Mapping[str, Any],
    speeds: Sequence[float],
    directions: int,
    steps: int,
    seed: int,
    gait: GaitParams | None = None,
    oracle_delay: int = 3,
    *,
    randomization: Mapping[str, Any] | None = None,
    model_options: Mapping[str, Any] | None = None,
    direction_span: float = 2.0 * math.pi,
    servo_params: str | None = None,
) -> tuple[Any, np.ndarray, np.ndarray]:
    """Gait rollouts with detection off, and each environment's foottip speed and direction.

    The rollout is an :class:`envs.gait_policy.GaitRollout`.

    Args:
        terrain_options: keyword overrides of :class:`envs.locomotion.LocomotionConfig`.
        speeds: foottip speeds [m/s]; each runs ``directions`` evenly spaced directions.
        directions: directions of travel per speed.
        steps: control periods per rollout.
        seed: seed of the environments (randomised robots).
        gait: the gait geometry (default ``GaitParams()``); direction and speed are replaced.
        oracle_delay: periods of true contact before a descent is ended.
        randomization: overrides of :class:`envs.locomotion.RandomizationConfig` (e.g. shifted
            servos: ``servo_gain_scale=(2.0, 2.0)`` is compliance slope 16).
        model_options: :class:`envs.hantr_model.ModelOptions` overrides (e.g. ``steps_start``).
        direction_span: the directions are spread evenly over this angle [rad], centred on +x
            of the torso when less than a turn (with ``init_yaw=0``: up the steps).
        servo_params: a servo calibration (``python -m training.sysid``'s JSON) the robots are
            randomised about (:attr:`envs.locomotion.LocomotionConfig.servo_params`); ``None``,
            the datasheet's servo.
    """
    from envs import gait_policy
    from envs.batch_env import BatchLocomotion

    base = gait if gait is not None else GaitParams()
    speed = np.repeat(np.asarray(speeds, float), directions)
    if direction_span >= 2.0 * math.pi:
        angles = np.arange(directions) * 2.0 * math.pi / directions
    else:
        angles = (np.arange(directions) + 0.5) / directions * direction_span - direction_span / 2
    direction = np.tile(angles, len(speeds))
    cfg = rollout_config(terrain_options, randomization, servo_params)
    env = BatchLocomotion(len(speed), cfg, seed=seed, **(model_options or {}))
    params = [
        dataclasses.replace(
            base,
            direction=float(a),
            foottip_speed=float(v),
            threshold_ticks=NEVER_FIRES,
            control_period=cfg.ctrl_dt,
        )
        for a, v in zip(direction, speed, strict=True)
    ]
    return gait_policy.rollout(env, params, steps, oracle_delay=oracle_delay), speed, direction


def rollout_config(
    terrain_options: Mapping[str, Any],
    randomization: Mapping[str, Any] | None = None,
    servo_params: str | None = None,
) -> Any:
    """The :class:`envs.locomotion.LocomotionConfig` of :func:`rollouts`' environments.

    The gait drives the joints (``joint_absolute``) on the terrain of ``terrain_options``, the
    robots randomised by the default :class:`envs.locomotion.RandomizationConfig` with
    ``randomization``'s overrides, about the servo of ``servo_params`` (a calibration file) or
    the datasheet's.
    """
    from envs.locomotion import LocomotionConfig

    cfg = LocomotionConfig(
        action_mode="joint_absolute", servo_params=servo_params, **terrain_options
    )
    if randomization:
        rnd = dataclasses.replace(cfg.randomization, **randomization)
        cfg = dataclasses.replace(cfg, randomization=rnd)
    return cfg


def collect(
    terrain_options: Mapping[str, Any],
    speeds: Sequence[float],
    directions: int,
    steps: int,
    seed: int,
    gait: GaitParams | None = None,
    oracle_delay: int = 3,
) -> tuple[th.StrikeDataset, np.ndarray, np.ndarray]:
    """The threshold model's dataset of :func:`rollouts`, each environment's speed, direction."""
    r, speed, direction = rollouts(
        terrain_options, speeds, directions, steps, seed, gait, oracle_delay
    )
    return dataset_of(r, speed), speed, direction


def dataset_of(r: Any, speed: np.ndarray) -> th.StrikeDataset:
    """The threshold model's :class:`hantr_rl.thresholds.StrikeDataset` of a rollout."""
    return th.dataset(
        r.present_ticks,
        r.error_ticks,
        r.in_descent,
        r.target_height,
        r.contact,
        r.swinging,
        speed,
        r.dt,
    )


def concat(parts: Sequence[th.StrikeDataset]) -> th.StrikeDataset:
    """Datasets of equal length side by side along the environment axis."""

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in parts], axis=1)

    return th.StrikeDataset(
        cat("features"),
        cat("error_ticks"),
        cat("in_descent"),
        cat("contact"),
        cat("swinging"),
        parts[0].dt,
    )


def stats(model: th.ThresholdModel | np.ndarray, data: th.StrikeDataset) -> dict[str, float]:
    """Means over the episodes of :func:`hantr_rl.thresholds.score`, plus counts."""
    s = th.score(model, data)
    out = {k: float(metrics.summarize(getattr(s, k)).mean) for k in STAT_KEYS}
    out["detections"] = float(np.sum(s.detections))
    out["touchdowns"] = float(np.sum(s.touchdowns))
    return out


def fit_and_score(
    sets: Mapping[str, tuple[th.StrikeDataset, np.ndarray, np.ndarray]],
    speeds: Sequence[float],
    w_false: float,
    fit_steps: int,
) -> tuple[th.ThresholdModel, list[dict[str, Any]]]:
    """Fit on the even directions of every terrain and speed, score on the odd ones.

    Args:
        sets: terrain name -> :func:`collect`'s result.
        speeds: the foottip speeds of the data [m/s].
        w_false: cost of a mid-air signal [periods of delay].
        fit_steps: optax steps.

    Returns:
        The model and one row per (terrain, speed, threshold) with :data:`STAT_KEYS`,
        ``detections`` and ``touchdowns``.
    """
    train_parts, test = [], {}
    for t, (data, speed, _) in sets.items():
        idx = np.arange(speed.size)
        train_parts.append(data.select(idx % 2 == 0))
        test[t] = (data.select(idx % 2 == 1), speed[idx % 2 == 1])
    train = concat(train_parts)
    m = train.in_descent
    init = th.ThresholdModel.imitate(train.features[m], th.table6_thresholds(train)[m])
    model = th.fit(train, init, w_false=w_false, steps=fit_steps)
    rows = []
    for t, (data, speed) in test.items():
        for v in speeds:
            sub = data.select(speed == v)
            for name, thr in (("table6", th.table6_thresholds(sub)), ("learned", model)):
                rows.append({"terrain": t, "foottip_speed": float(v), "threshold": name,
                             **stats(thr, sub)})  # fmt: skip
    return model, rows


def fit_for_run(
    cfg: StrikeFitConfig,
    run_dir: str | Path,
    seed: int,
    ctrl_dt: float,
    servo_params: str | None = None,
) -> Path:
    """Fit a run's thresholds: writes ``threshold_model.npz`` and ``thresholds.json``.

    ``servo_params``: the run's servo calibration (``env.servo_params``), so that the
    thresholds and the detector are fitted on the servos the policy was trained on; the report
    names it.

    Returns:
        The path of the model file.
    """
    from training import detectors

    run_dir = Path(run_dir)
    steps = int(round(cfg.seconds / ctrl_dt))
    runs = {
        t: rollouts(
            TERRAIN_OPTIONS[t],
            cfg.foottip_speeds,
            cfg.directions,
            steps,
            seed,
            gait=cfg.gait,
            oracle_delay=cfg.oracle_delay,
            servo_params=servo_params,
        )
        for t in cfg.terrains
    }
    sets = {t: (dataset_of(r, v), v, d) for t, (r, v, d) in runs.items()}
    model, rows = fit_and_score(sets, cfg.foottip_speeds, cfg.w_false, cfg.fit_steps)
    path = run_dir / THRESHOLD_FILE
    model.save(path)
    report: dict[str, Any] = {
        "features": list(th.FEATURE_NAMES),
        "weights": [float(w) for w in model.weights],
        "min_ticks": float(model.min_ticks),
        "servo_params": servo_params,
        "held_out": rows,
    }
    if cfg.detector:
        data = {t: detectors.from_rollout(r, v) for t, (r, v, _) in runs.items()}
        det, det_rows = detectors.fit_and_choose(
            data,
            model,
            hidden=cfg.detector_hidden,
            steps=cfg.detector_steps,
            seed=seed,
        )
        det.save(run_dir / detectors.DETECTOR_FILE)
        report["detector"] = det.kind
        report["detectors_held_out"] = det_rows
    write_text_atomic(run_dir / REPORT_FILE, json.dumps(report, indent=2) + "\n")
    return path


def summary_lines(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """One line per terrain and speed: learned vs Table 6 precision, recall and delay."""
    by = {(r["terrain"], r["foottip_speed"], r["threshold"]): r for r in rows}
    out = []
    for t, v in sorted({(r["terrain"], r["foottip_speed"]) for r in rows}):
        a, b = by[(t, v, "learned")], by[(t, v, "table6")]

        def f(x: float) -> str:
            return "n/a" if not np.isfinite(x) else f"{x:.2f}"

        out.append(
            f"{t:>5} {v:.2f} m/s: precision {f(a['precision'])} (Table 6 {f(b['precision'])}), "
            f"recall {f(a['recall'])} ({f(b['recall'])}), delay "
            f"{f(1e3 * a['latency'])} ms ({f(1e3 * b['latency'])})"
        )
    return out
