"""A learned foot-strike detector for the robot: numpy only, evaluated every control period.

:class:`StrikeDetector` holds a fitted detector of :mod:`hantr_rl._strike_core` (its kind and
arrays, the bus schedule and control period its data came from) and reads and writes it as an
``.npz`` file (atomically, refusing files made for other features or of an unknown format).
:class:`DetectorRunner` keeps the short history of readings a detector needs and answers, each
period, which legs struck. The same runner serves the simulator's gait rollouts
(:func:`envs.gait_policy.rollout`, a batch of robots) and the robot's tripod gait
(:class:`deploy.controllers.TripodGaitController`, one robot), so both decide alike.

    detector = StrikeDetector.load("strike_detector.npz")
    runner = DetectorRunner(detector)
    fired = runner.step(present_ticks, goal_ticks, foottip_speed, target_height)  # (6,) bool
    state, q_goal, info = gait_np.step(params, state, present_ticks, goal_ticks, detected=fired)

Fitting lives in :mod:`training.detectors` (jax, optax).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from hantr_rl import _strike_core as _core
from hantr_rl import spec
from hantr_rl.atomic import write_npz_atomic

KINDS: Final = ("classifier", "dynamic")
"""Detector kinds: the small MLP, and the free-swing dynamic model with a learned margin."""
FORMAT_VERSION: Final = 1
"""Version of the ``.npz`` layout; a file of another version is refused."""
DETECTOR_FILE: Final = "strike_detector.npz"
"""The fitted detector's file in a run directory and in its bundle."""
_REQUIRED: Final = {"classifier": ("mean", "std", "offset"), "dynamic": ("coef", "margin")}


@dataclass(frozen=True)
class StrikeDetector:
    """A fitted strike detector (plain numpy).

    Attributes:
        kind: one of :data:`KINDS`.
        arrays: the parameters: ``classifier``: ``mean``, ``std`` of its inputs
            (``_strike_core.NUM_SUMMARY``,), layers ``w0, b0, w1, b1, ...`` (the last to one
            output) and ``offset`` (the decision offset on the logit); ``dynamic``: ``coef``
            (4, 3) the free-swing model, ``margin`` (2,) [ticks, ticks s/m].
        bus_schedule: the bus schedule of its data (``deploy.schedule``), ``runtime`` or
            ``thesis``: errors read at other times mean other numbers.
        control_period: the control period of its data [s].
    """

    kind: str
    arrays: dict[str, np.ndarray] = field(repr=False)
    bus_schedule: str = "runtime"
    control_period: float = spec.CONTROL_PERIOD

    def __post_init__(self) -> None:
        """Check the kind, the arrays' presence, shapes and finiteness."""
        if self.kind not in KINDS:
            raise ValueError(f"strike detector kind must be one of {KINDS}, got {self.kind!r}")
        arrays = {k: np.asarray(v, dtype=float) for k, v in self.arrays.items()}
        missing = [k for k in _REQUIRED[self.kind] if k not in arrays]
        if self.kind == "classifier" and "w0" not in arrays:
            missing.append("w0")
        if missing:
            raise ValueError(f"a {self.kind} strike detector needs arrays {missing}")
        bad = [k for k, v in arrays.items() if not np.all(np.isfinite(v))]
        if bad:
            raise ValueError(f"strike detector arrays {bad} are not finite")
        if self.kind == "classifier":
            _check_layers(arrays)
        else:
            if arrays["coef"].shape != (spec.JOINTS_PER_LEG, len(_core.DYNAMIC_INPUTS)):
                raise ValueError(
                    f"dynamic detector coef must be (4, 3), got {arrays['coef'].shape}"
                )
            if arrays["margin"].shape != (2,):
                raise ValueError(
                    f"dynamic detector margin must be (2,), got {arrays['margin'].shape}"
                )
        if not (math.isfinite(self.control_period) and self.control_period > 0):
            raise ValueError(f"control_period must be > 0 s, got {self.control_period}")
        object.__setattr__(self, "arrays", arrays)

    def score(self, features: np.ndarray) -> np.ndarray:
        """Score per leg (...,) of features (..., F): a strike where it is > 0."""
        f = np.asarray(features, dtype=float)
        if f.shape[-1] != _core.NUM_FEATURES:
            raise ValueError(f"features must end in {_core.NUM_FEATURES}, got shape {f.shape}")
        if self.kind == "classifier":
            return _core.classifier_logit(np, self.arrays, f)
        return _core.dynamic_score(np, self.arrays["coef"], self.arrays["margin"], f)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the detector to an ``.npz`` file atomically (temporary file + rename)."""
        meta = {
            "kind": np.asarray(self.kind),
            "format_version": np.asarray(FORMAT_VERSION),
            "feature_names": np.asarray(_core.FEATURE_NAMES),
            "bus_schedule": np.asarray(self.bus_schedule),
            "control_period": np.asarray(self.control_period),
        }
        clash = set(meta) & set(self.arrays)
        if clash:
            raise ValueError(f"strike detector arrays may not be named {sorted(clash)}")
        write_npz_atomic(path, {**meta, **{f"p_{k}": v for k, v in self.arrays.items()}})

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> StrikeDetector:
        """Read a detector written by :meth:`save`; refuse other formats and features."""
        try:
            with np.load(path, allow_pickle=False) as data:
                files = {k: data[k] for k in data.files}
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a strike detector file ({exc})") from None
        if "format_version" not in files or "kind" not in files:
            raise ValueError(f"{path}: not a strike detector file (no format_version or kind)")
        version = int(files["format_version"])
        if version != FORMAT_VERSION:
            raise ValueError(
                f"{path}: strike detector format {version}, this code reads {FORMAT_VERSION}: "
                "refit it with this code (python train.py or python -m experiments.detectors)"
            )
        names = tuple(str(n) for n in files["feature_names"])
        if names != _core.FEATURE_NAMES:
            raise ValueError(
                f"{path}: the detector was fitted on features {names}, this code computes "
                f"{_core.FEATURE_NAMES}: refit it with this code"
            )
        return cls(
            kind=str(files["kind"]),
            arrays={k[2:]: v for k, v in files.items() if k.startswith("p_")},
            bus_schedule=str(files["bus_schedule"]),
            control_period=float(files["control_period"]),
        )


def _check_layers(arrays: dict[str, np.ndarray]) -> None:
    """The classifier's standardisation and layer shapes chain from F features to one logit."""
    width = _core.NUM_SUMMARY
    for name in ("mean", "std"):
        if arrays[name].shape != (width,):
            raise ValueError(f"classifier {name} must be ({width},), got {arrays[name].shape}")
    if not np.all(arrays["std"] > 0):
        raise ValueError("classifier std must be > 0")
    i = 0
    while f"w{i}" in arrays:
        w, b = arrays[f"w{i}"], arrays.get(f"b{i}")
        if w.ndim != 2 or w.shape[0] != width or b is None or b.shape != (w.shape[1],):
            raise ValueError(f"classifier layer {i}: w{i} {w.shape} and b{i} do not chain")
        width = w.shape[1]
        i += 1
    if width != 1:
        raise ValueError(f"the classifier's last layer must have 1 output, got {width}")


class FeatureTracker:
    """The detectors' features each period, with the history of readings they need.

    One owner of the history rule (a start or a reset repeats the first reading), shared by the
    robot's :class:`DetectorRunner` and the fitting data (:func:`training.detectors.
    from_rollout`), so the features a detector is fitted on are those it sees on the robot.

    Args:
        batch_shape: leading shape of the readings, ``()`` for one robot, ``(N,)`` for a batch.
    """

    def __init__(self, batch_shape: tuple[int, ...] = ()) -> None:
        self.batch_shape = tuple(batch_shape)
        self._hist: _core.History | None = None
        self._fresh = np.ones(self.batch_shape, bool)  # no history yet: start from this reading

    def reset(self, where: np.ndarray | None = None) -> None:
        """Forget the history (of the robots where ``where`` (batch) is true; all if None)."""
        if where is None:
            self._fresh[...] = True
        else:
            self._fresh |= np.asarray(where, bool).reshape(self.batch_shape)

    def features(
        self,
        present_ticks: np.ndarray,
        goal_ticks: np.ndarray,
        foottip_speed: np.ndarray | float,
        target_height: np.ndarray,
    ) -> np.ndarray:
        """This period's features (batch + (6, F)); then remember this reading.

        Args:
            present_ticks: readings (batch + (24,)) [ticks].
            goal_ticks: the goals written last period (batch + (24,)) [ticks].
            foottip_speed: the gait's commanded foottip speed [m/s], broadcastable to the batch.
            target_height: the gait's foot targets above the support plane (batch + (6,)) [m]
                (:func:`hantr_rl.gait_np.target_heights` before the step).
        """
        present = np.asarray(present_ticks, dtype=float)
        goal = np.asarray(goal_ticks, dtype=float)
        want = self.batch_shape + (spec.NUM_JOINTS,)
        if present.shape != want or goal.shape != want:
            raise ValueError(
                f"readings and goals must be {want}, got {present.shape}, {goal.shape}"
            )
        if self._hist is None or self._fresh.all():
            hist = _core.start_history(np, present, goal)
        elif self._fresh.any():
            start = _core.start_history(np, present, goal)
            keep = self._fresh[..., None, None]
            hist = _core.History(
                np.where(keep, start.present, self._hist.present),
                np.where(keep, start.goal, self._hist.goal),
            )
        else:
            hist = self._hist
        feats = _core.leg_features(np, hist, present, goal, foottip_speed, target_height)
        self._hist = _core.push_history(np, hist, present, goal)
        self._fresh[...] = False
        return feats


class DetectorRunner:
    """A detector with its history of readings, for a robot or a batch of robots.

    Args:
        detector: the fitted detector.
        batch_shape: leading shape of the readings, ``()`` for one robot, ``(N,)`` for a batch.
    """

    def __init__(self, detector: StrikeDetector, batch_shape: tuple[int, ...] = ()) -> None:
        self.detector = detector
        self.tracker = FeatureTracker(batch_shape)
        self.last_score: np.ndarray | None = None

    def reset(self, where: np.ndarray | None = None) -> None:
        """Forget the history (of the robots where ``where`` (batch) is true; all if None)."""
        self.tracker.reset(where)

    def step(
        self,
        present_ticks: np.ndarray,
        goal_ticks: np.ndarray,
        foottip_speed: np.ndarray | float,
        target_height: np.ndarray,
    ) -> np.ndarray:
        """Which legs struck this period (batch + (6,)) bool.

        The arguments are those of :meth:`FeatureTracker.features`.
        """
        feats = self.tracker.features(present_ticks, goal_ticks, foottip_speed, target_height)
        self.last_score = self.detector.score(feats)
        return self.last_score > 0.0
