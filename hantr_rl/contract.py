"""The sim-to-real contract: what a policy observes and how its action becomes servo goals.

One module owns the contract, so the simulator and the robot cannot drift apart:

- :class:`Contract` and its JSON form, the ``contract.json`` of a bundle (:data:`FORMAT`,
  version :data:`FORMAT_VERSION`): :meth:`Contract.to_json` writes it (``training.export``),
  :func:`parse` reads and validates it (``deploy.bundle``). A contract without a
  ``format_version`` is version 1; one of a version this code does not read is refused.
- :func:`observation_layout`: the actor observation's segments for an action mode and IMU.
- :func:`encode_observation`: readings -> the actor observation (:func:`encode_segment` for one
  segment); :func:`decode_ticks`: the observation -> the present and goal ticks it holds.
- :func:`decode_action`: the policy's action -> the 24 servo goals, with one rule for IKT failure.

The codecs are written once over an array namespace ``xp`` (numpy or jax.numpy), as
:mod:`hantr_rl._kinematics_core` is: the environment (``envs.locomotion``, jitted and vmapped),
the CPU batch backend, the simulated gait (``envs.gait_policy``) and the robot's controller
(``deploy.controllers.PolicyController``, numpy) call the same pure functions. Arrays broadcast
over leading dimensions; joints are in servo ID order (ID = 4 * leg + joint), SI units.

IKT failure, the one rule
-------------------------
In the foottip action modes, a leg whose target the IKT does not solve within the joint limits
(status other than OK) keeps its *fallback* goal: the gait's own goal for that leg in
``residual`` mode, the previous decoded goal in ``foottip`` mode. Then the goals of every mode
are clipped to the contract's joint range ``[joint_lower, joint_upper]``. Why this rule:

- the goal is never outside the limits the robot's safety filter enforces (``hantr-deploy``
  narrows the filter to this range), whatever the fallback holds: the present pose read at
  start-up, which may lie beyond a limit, or a gait goal. So the goal a controller remembers,
  and falls back on next time, is one the servo may really be sent;
- it is the rule the simulator always applied, so the policies in existing bundles were trained
  under it and no bundle changes meaning (the contract stays version 1). The robot used to fall
  back on its last goal unclipped and leave the clip to the safety filter.

numpy only (jax.numpy is passed in, never imported), :mod:`hantr_rl.spec`, the kinematics core
and, for a ``residual`` contract's gait, :mod:`hantr_rl.gait_np`: the robot imports this module.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any, Final

import numpy as np

from hantr_rl import _kinematics_core as _kc
from hantr_rl import spec

FORMAT: Final = "hantr-bundle"
FORMAT_VERSION: Final = 1
"""The version this code writes."""
SUPPORTED_VERSIONS: Final = (1,)
"""The versions this code reads; a contract without ``format_version`` is version 1."""
CONTRACT_FILE: Final = "contract.json"

ACTION_MODES: Final = ("joint", "foottip", "residual", "joint_absolute")
FOOT_ACTION_MODES: Final = ("foottip", "residual")
"""Action modes whose actions are foottip offsets (6 x 3) through the IKT."""
ACTION_CLIP: Final = (-1.0, 1.0)
"""Range the action is clipped to before it is scaled (not in ``joint_absolute`` mode)."""
FOOT_ORIENTATION: Final = (0.0, 0.0, -1.0)
"""Ideal foottip orientation of the foottip modes' IKT, in R0: straight down (q0 = 0 at home)."""

OBS_JOINT_TICK_SCALE: Final = 1.0 / 256.0
"""Joint ticks (relative to the home pose) in the observation, per tick."""
OBS_ERROR_TICK_SCALE: Final = 1.0 / 32.0
"""Regulating error in the observation, per tick (32 ticks is the compliance slope)."""
OBS_GYRO_SCALE: Final = 0.5
"""Gyro in the observation, per rad/s."""
OBS_GAIT_FEET_SCALE: Final = 20.0
"""The gait's foot targets relative to their nominal footprints in the observation, per m."""
COMMAND_SCALE_FLOOR: Final = 1e-6
"""Smallest command scale [m/s, rad/s]: a zero maximum speed must not divide by zero."""

_INPUT_OF: Final = {
    "joint_ticks": "present_ticks",
    "regulating_error": "goal_ticks",
    "last_action": "last_action",
    "command": "command",
    "gait_phase": "phase",
    "gait_feet": "gait_feet",
    "gait_swing": "gait_swing",
    "gyro": "gyro",
    "gravity": "gravity",
}
"""Each segment this code can encode -> the :class:`ObservationInputs` field it is made of."""
SEGMENT_NAMES: Final = tuple(_INPUT_OF)
"""Every observation segment this code can encode, in :func:`observation_layout`'s order."""
GAIT_SEGMENTS: Final = ("gait_feet", "gait_swing")
"""Segments only a ``residual`` policy's gait can fill."""
IMU_SEGMENTS: Final = ("gyro", "gravity")
"""Segments only an IMU can fill."""


_LEGS: Final = np.arange(spec.NUM_LEGS)
"""Leg indices; a host constant (not ``xp.arange``), so XLA folds it into the IKT as the JAX
kinematics' own ``body_ikt`` does, and the simulator's goals stay bit for bit."""


class ContractError(ValueError):
    """A contract that cannot be used; the message says what is wrong and what to do."""


@dataclass(frozen=True)
class Segment:
    """One named, contiguous part of an observation: ``obs = raw * scale``."""

    name: str
    size: int
    scale: float
    description: str = ""


def action_size(mode: str) -> int:
    """Numbers in an action of ``mode``: 18 foottip offsets or 24 joint values."""
    return 3 * spec.NUM_LEGS if mode in FOOT_ACTION_MODES else spec.NUM_JOINTS


def segment_sizes(mode: str) -> dict[str, int]:
    """The size every segment must have under action mode ``mode``."""
    n = spec.NUM_JOINTS
    return {
        "joint_ticks": n,
        "regulating_error": n,
        "last_action": action_size(mode),
        "command": 3,
        "gait_phase": 2,
        "gait_feet": 3 * spec.NUM_LEGS,
        "gait_swing": spec.NUM_LEGS,
        "gyro": 3,
        "gravity": 3,
    }


def observation_layout(mode: str, *, use_imu: bool) -> tuple[Segment, ...]:
    """The actor observation's segments, in order, for action mode ``mode``."""
    n = spec.NUM_JOINTS
    segs = [
        Segment(
            "joint_ticks",
            n,
            OBS_JOINT_TICK_SCALE,
            "present position minus the home pose [ticks], servo ID order",
        ),
        Segment(
            "regulating_error",
            n,
            OBS_ERROR_TICK_SCALE,
            "goal minus present position [ticks], servo ID order",
        ),
        Segment("last_action", action_size(mode), 1.0, "previous action"),
        Segment(
            "command",
            3,
            1.0,
            "vx / max_speed, vy / max_speed, yaw rate / max_yaw_rate, torso frame",
        ),
        Segment("gait_phase", 2, 1.0, "sin and cos of the phase clock"),
    ]
    if mode == "residual":
        segs += [
            Segment(
                "gait_feet",
                3 * spec.NUM_LEGS,
                OBS_GAIT_FEET_SCALE,
                "the gait's foot targets for the next period minus their nominal "
                "footprints [m], R0, leg order",
            ),
            Segment("gait_swing", spec.NUM_LEGS, 1.0, "1 where the gait swings the leg, else 0"),
        ]
    if use_imu:
        segs += [
            Segment("gyro", 3, OBS_GYRO_SCALE, "torso angular velocity [rad/s], torso frame"),
            Segment("gravity", 3, 1.0, "unit gravity direction in the torso frame"),
        ]
    return tuple(segs)


def layout_slices(layout: Sequence[Segment], offset: int = 0) -> dict[str, tuple[slice, float]]:
    """Where each named segment lies in a flat observation: name -> (slice, scale)."""
    out, start = {}, offset
    for seg in layout:
        out[seg.name] = (slice(start, start + seg.size), seg.scale)
        start += seg.size
    return out


def _joint_vector(value: Any, name: str) -> np.ndarray:
    a = np.array(value, dtype=np.float64).reshape(-1)
    if a.shape != (spec.NUM_JOINTS,) or not np.all(np.isfinite(a)):
        raise ContractError(f"{name!r} must be {spec.NUM_JOINTS} finite numbers [rad]")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Contract:
    """A validated sim-to-real contract; joint arrays (24,) in servo ID order, SI units.

    Built by the simulator's task (``envs.locomotion.Locomotion.contract``) or by :func:`parse`
    from a bundle's ``contract.json``; validated on construction (:class:`ContractError`).
    """

    control_period: float
    """Control period [s]."""
    default_pose: np.ndarray
    """The home pose (24,) [rad]: offset of ``joint_ticks`` and of ``joint`` actions."""
    joint_lower: np.ndarray
    """Lowest goal per servo (24,) [rad]; every decoded goal is clipped into the range."""
    joint_upper: np.ndarray
    """Highest goal per servo (24,) [rad]."""
    segments: tuple[Segment, ...]
    """The actor observation's segments, in order."""
    action_mode: str
    """One of :data:`ACTION_MODES`."""
    action_scale: float
    """[rad] (``joint``) or [m] (foottip modes) per unit action; unused by ``joint_absolute``."""
    max_speed: float
    """Command scale of vx and vy [m/s]."""
    max_yaw_rate: float
    """Command scale of the yaw rate [rad/s]."""
    gait_frequency: float
    """Frequency of the observation's phase clock [Hz]."""
    action_clip: tuple[float, float] = ACTION_CLIP
    gait: Any = None
    """``residual`` only: the gait under the policy (``hantr_rl.gait_np.GaitParams``)."""
    gait_turns: bool = False
    """``residual`` only: whether the gait under the policy turns at the command's yaw rate
    (``GaitParams.yaw_rate``, through :func:`gait_command`); False, the straight gait, for
    bundles exported before the gait could turn."""
    bus_schedule: Any = None
    """When the simulator wrote each goal and read each joint (``deploy.schedule.BusSchedule``,
    or its JSON when :func:`parse` got no ``schedule_from_json``); None for bundles exported
    before the contract named it (the ``runtime`` schedule then)."""
    threshold_model: str | None = None
    """File name of the learned strike thresholds in the bundle, or None."""
    strike_detector: str | None = None
    """File name of the learned strike detector in the bundle
    (:class:`hantr_rl.strike_detector.StrikeDetector`), or None."""
    servo_calibration: str | None = None
    """File name in the bundle of the servo calibration the policy was trained on (``python -m
    training.sysid``'s JSON, the run's ``env.servo_params``), or None: the datasheet's servo."""
    policy_files: Mapping[str, str] = field(default_factory=dict)
    versions: Mapping[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        """Validate on the host; raise :class:`ContractError` saying what to fix."""
        for name in ("default_pose", "joint_lower", "joint_upper"):
            object.__setattr__(self, name, _joint_vector(getattr(self, name), name))
        object.__setattr__(self, "segments", tuple(self.segments))
        if not (math.isfinite(self.control_period) and self.control_period > 0):
            raise ContractError(f"control_period must be positive [s], got {self.control_period}")
        mode = self.action_mode
        if mode not in ACTION_MODES:
            raise ContractError(f"action.mode must be one of {ACTION_MODES}, got {mode!r}")
        lo, hi = self.action_clip
        if not lo < hi:
            raise ContractError(f"action.clip must be [low, high], got {self.action_clip}")
        sizes = segment_sizes(mode)
        for s in self.segments:
            if s.name not in sizes:
                raise ContractError(
                    f"unknown observation segment {s.name!r}; this code can build"
                    f" {SEGMENT_NAMES}: update hantr-rl on the robot"
                )
            if s.size != sizes[s.name]:
                raise ContractError(
                    f"segment {s.name!r} has size {s.size}, expected {sizes[s.name]}"
                )
            if s.name in GAIT_SEGMENTS and mode != "residual":
                raise ContractError(
                    f"segment {s.name!r} needs action.mode 'residual', got {mode!r}"
                )
        if (mode == "residual") != (self.gait is not None):
            raise ContractError("a 'gait' is needed by, and only by, action.mode 'residual'")

    @property
    def observation_size(self) -> int:
        """Numbers in the actor observation."""
        return sum(s.size for s in self.segments)

    @property
    def action_size(self) -> int:
        """Numbers in an action."""
        return action_size(self.action_mode)

    @property
    def needs_imu(self) -> bool:
        """Whether the observation has gyro or gravity segments."""
        return any(s.name in IMU_SEGMENTS for s in self.segments)

    @functools.cached_property
    def home_ticks(self) -> np.ndarray:
        """The home pose as AX-12A ticks (24,), float64."""
        return spec.rad_to_ticks(self.default_pose).astype(np.float64)

    @functools.cached_property
    def command_scale(self) -> np.ndarray:
        """What the command (vx, vy, yaw rate) is divided by (3,) [m/s, m/s, rad/s]."""
        scale = np.array([self.max_speed, self.max_speed, self.max_yaw_rate])
        return np.maximum(scale, COMMAND_SCALE_FLOOR)

    @functools.cached_property
    def slices(self) -> dict[str, tuple[slice, float]]:
        """Where each segment lies in the observation: name -> (slice, scale)."""
        return layout_slices(self.segments)

    def to_json(self) -> dict[str, Any]:
        """The ``contract.json`` document (plain JSON types)."""
        schedule = self.bus_schedule
        if schedule is not None and not isinstance(schedule, Mapping):
            schedule = schedule.to_json()
        gait = None
        if self.gait is not None:
            gait = dataclasses.asdict(self.gait)
            gait["foot_orientation"] = [float(v) for v in self.gait.foot_orientation]
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "versions": dict(self.versions),
            "control_period": self.control_period,
            **({} if schedule is None else {"bus_schedule": dict(schedule)}),
            # Observations and actions are in servo ID order; written for older readers.
            "servo_ids": [int(i) for i in spec.SERVO_IDS],
            "default_pose": [float(v) for v in self.default_pose],
            "joint_lower": [float(v) for v in self.joint_lower],
            "joint_upper": [float(v) for v in self.joint_upper],
            "observation": {
                "size": self.observation_size,
                "segments": [
                    {"name": s.name, "size": s.size, "scale": s.scale, "description": s.description}
                    for s in self.segments
                ],
            },
            "action": {
                "mode": self.action_mode,
                "size": self.action_size,
                "scale": self.action_scale,
                "clip": [float(c) for c in self.action_clip],
            },
            "command": {"max_speed": self.max_speed, "max_yaw_rate": self.max_yaw_rate},
            "gait_phase": {"frequency": self.gait_frequency},
            **({} if gait is None else {"gait": gait, "gait_turns": bool(self.gait_turns)}),
            "threshold_model": self.threshold_model,
            "strike_detector": self.strike_detector,
            "servo_calibration": self.servo_calibration,
            "policy": dict(self.policy_files),
        }


# --------------------------------------------------------------------------------------------
# contract.json -> Contract
# --------------------------------------------------------------------------------------------
def _get(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, Mapping) or key not in d:
        raise ContractError(f"contract.json: missing {where}{key!r}; re-export the bundle")
    return d[key]


def parse(
    data: Mapping[str, Any], *, schedule_from_json: Callable[[Mapping[str, Any]], Any] | None = None
) -> Contract:
    """Validate a ``contract.json`` document (the parsed JSON) and return it typed.

    Args:
        data: the parsed JSON.
        schedule_from_json: builds the ``bus_schedule`` section's object
            (``deploy.schedule.BusSchedule.from_json``; a ``ValueError`` it raises is reported);
            ``None`` keeps the section's JSON.

    Raises:
        ContractError: saying which field is wrong and what to do.
    """
    if _get(data, "format", "") != FORMAT:
        raise ContractError(f"contract.json: format must be {FORMAT!r}, got {data['format']!r}")
    version = data.get("format_version", 1)  # bundles written before the field were version 1
    if version not in SUPPORTED_VERSIONS or isinstance(version, bool):
        raise ContractError(
            f"contract.json: format_version {version!r} is not one this code reads"
            f" ({', '.join(map(str, SUPPORTED_VERSIONS))}): re-export the bundle with this"
            " hantr-rl (python -m training.export RUN_DIR), or update hantr-rl on the robot"
        )
    ids = [int(i) for i in _get(data, "servo_ids", "")]
    if ids != list(spec.SERVO_IDS):
        raise ContractError(
            f"contract.json: servo_ids must be 0..{spec.NUM_JOINTS - 1} in order (observations"
            f" and actions are in servo ID order), got {ids}; re-export the bundle"
        )
    obs, act = _get(data, "observation", ""), _get(data, "action", "")
    segments = []
    for k, seg in enumerate(_get(obs, "segments", "observation.")):
        name = _get(seg, "name", f"observation.segments[{k}].")
        size = int(_get(seg, "size", f"segment {name}."))
        scale = float(_get(seg, "scale", f"segment {name}."))
        segments.append(Segment(name, size, scale, str(seg.get("description", ""))))
    mode = _get(act, "mode", "action.")
    cmd = _get(data, "command", "")
    period = float(_get(data, "control_period", ""))
    fields = dict(
        control_period=period,
        default_pose=_get(data, "default_pose", ""),
        joint_lower=_get(data, "joint_lower", ""),
        joint_upper=_get(data, "joint_upper", ""),
        segments=tuple(segments),
        action_mode=mode,
        action_scale=float(_get(act, "scale", "action.")),
        max_speed=float(_get(cmd, "max_speed", "command.")),
        max_yaw_rate=float(_get(cmd, "max_yaw_rate", "command.")),
        gait_frequency=float(_get(_get(data, "gait_phase", ""), "frequency", "gait_phase.")),
        action_clip=tuple(float(c) for c in act.get("clip", ACTION_CLIP)),
        gait=_gait(data, period) if mode == "residual" else None,
        gait_turns=bool(data.get("gait_turns", False)),
        bus_schedule=_bus_schedule(data, period, schedule_from_json),
        threshold_model=_file_name(data.get("threshold_model"), "threshold_model"),
        strike_detector=_file_name(data.get("strike_detector"), "strike_detector"),
        servo_calibration=_file_name(data.get("servo_calibration"), "servo_calibration"),
        policy_files=dict(_get(data, "policy", "")),
        versions=dict(data.get("versions", {})),
        format_version=int(version),
    )
    try:
        contract = Contract(**fields)
    except (ValueError, TypeError) as exc:  # the constructor's checks, and unreadable arrays
        raise ContractError(f"contract.json: {exc}") from exc
    size = int(_get(obs, "size", "observation."))
    if size != contract.observation_size:
        raise ContractError(
            f"contract.json: observation.size {size} is not the sum of its segments"
            f" ({contract.observation_size})"
        )
    size = int(_get(act, "size", "action."))
    if size != contract.action_size:
        raise ContractError(
            f"contract.json: action.size must be {contract.action_size} for {mode!r}, got {size}"
        )
    return contract


def _file_name(value: Any, key: str) -> str | None:
    """A file name inside the bundle (no directories), or None."""
    if value is None:
        return None
    if not isinstance(value, str) or not value or PurePath(value).name != value:
        raise ContractError(
            f"contract.json: {key!r} must be a file name in the bundle, got {value!r}"
        )
    return value


def _bus_schedule(data: Mapping[str, Any], period: float, build: Callable | None) -> Any:
    """The contract's bus schedule, checked against its control period, or None."""
    if "bus_schedule" not in data:
        return None
    section = data["bus_schedule"]
    stated = float(_get(section, "period", "bus_schedule."))
    if not math.isclose(stated, period, rel_tol=1e-9):
        raise ContractError(
            f"contract.json: bus_schedule.period {stated} differs from control_period"
            f" {period}; re-export the bundle"
        )
    if build is None:
        return dict(section)
    try:
        return build(section)
    except ValueError as exc:
        raise ContractError(f"contract.json: 'bus_schedule' is not valid: {exc}") from exc


def _gait(data: Mapping[str, Any], period: float) -> Any:
    """The ``gait`` of a ``residual`` contract as validated ``GaitParams`` at ``period``."""
    from hantr_rl import gait_np  # numpy only; imported here: other contracts need no gait

    fields = dict(_get(data, "gait", ""))
    if "foot_orientation" in fields:
        fields["foot_orientation"] = tuple(fields["foot_orientation"])
    try:
        params = gait_np.GaitParams(**fields)
    except (TypeError, ValueError) as exc:
        raise ContractError(f"contract.json: 'gait' is not a valid tripod gait: {exc}") from exc
    if abs(params.control_period - period) > 1e-9:
        raise ContractError(
            f"contract.json: gait.control_period ({params.control_period} s) must equal "
            f"control_period ({period} s); re-export the bundle"
        )
    return params


# --------------------------------------------------------------------------------------------
# Observations
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ObservationInputs:
    """What one observation is built from; arrays with the same leading dimensions ``...``.

    A field a contract's segments do not use may be None.
    """

    present_ticks: Any = None
    """Present positions [ticks] (..., 24)."""
    goal_ticks: Any = None
    """The goals written last period [ticks] (..., 24)."""
    last_action: Any = None
    """The previous action (..., A)."""
    command: Any = None
    """(vx [m/s], vy [m/s], yaw rate [rad/s]) in the torso frame (..., 3)."""
    phase: Any = None
    """The phase clock [rad] (...,), already advanced for this observation."""
    gait_feet: Any = None
    """The gait's foot targets minus their nominal footprints in R0 [m] (..., 6, 3)."""
    gait_swing: Any = None
    """1.0 where the gait swings the leg, else 0.0 (..., 6)."""
    gyro: Any = None
    """Torso angular velocity [rad/s] (..., 3), torso frame."""
    gravity: Any = None
    """Unit gravity direction (..., 3), torso frame."""


def gait_command(contract: Contract, command: Any) -> Any:
    """The command the gait under a ``residual`` policy walks at (for ``command_arrays``).

    (vx, vy, yaw rate) when the contract's gait turns (:attr:`Contract.gait_turns`), else
    (vx, vy): the gait walks straight and turning is the policy's. The simulator and the robot's
    runtime both call this, so the gait under a policy is the one it was trained with.
    """
    return command if contract.gait_turns else command[:2]


def advance_phase(xp: Any, contract: Contract, phase: Any) -> Any:
    """The phase clock one control period on [rad], in [0, 2 pi); before each observation."""
    step = 2.0 * math.pi * contract.gait_frequency * contract.control_period
    return xp.mod(phase + step, 2.0 * math.pi)


def encode_segment(xp: Any, contract: Contract, name: str, inp: ObservationInputs) -> Any:
    """Segment ``name`` of the observation, ``raw * scale`` (..., size).

    Raises:
        ContractError: the contract has no such segment, or ``inp`` lacks what it needs (found
            on the host, at trace time).
    """
    if name not in contract.slices:
        raise ContractError(f"the observation has no segment {name!r}")
    where, scale = contract.slices[name]
    value = getattr(inp, _INPUT_OF[name])
    if value is None or (name == "regulating_error" and inp.present_ticks is None):
        raise ContractError(f"segment {name!r} needs ObservationInputs.{_INPUT_OF[name]}")
    if name == "joint_ticks":
        raw = value - contract.home_ticks
    elif name == "regulating_error":
        raw = value - inp.present_ticks
    elif name == "command":
        raw = value / contract.command_scale
    elif name == "gait_phase":
        sin_cos = [xp.sin(value), xp.cos(value)]
        # One clock (the robot's, and each vmapped env's): a plain array, 5x cheaper than stack.
        raw = xp.asarray(sin_cos) if xp.ndim(value) == 0 else xp.stack(sin_cos, axis=-1)
    elif name == "gait_feet":
        raw = xp.reshape(value, value.shape[:-2] + (where.stop - where.start,))
    else:  # last_action, gait_swing, gyro, gravity: as they are
        raw = value
    # A scale of 1 is left out, not multiplied: the simulator's numbers stay bit for bit.
    return raw if scale == 1.0 else raw * scale


def encode_observation(xp: Any, contract: Contract, inp: ObservationInputs) -> Any:
    """The actor observation (..., N), the contract's segments in order.

    The simulator passes its noisy bus readings and jax.numpy; the robot its bus readings and
    numpy. The result has the inputs' float dtype (the robot casts it to float32).
    """
    parts = [encode_segment(xp, contract, s.name, inp) for s in contract.segments]
    return xp.concatenate(parts, axis=-1)


def decode_ticks(xp: Any, contract: Contract, obs: Any) -> tuple[Any, Any]:
    """Present and goal ticks (..., 24) from observations (..., N), by segment name.

    The observation holds whole ticks times power-of-two scales, so rounding recovers them
    exactly (the simulated gait reads what the robot's gait reads).
    """
    if "joint_ticks" not in contract.slices or "regulating_error" not in contract.slices:
        raise ContractError("the observation needs 'joint_ticks' and 'regulating_error' segments")
    (t_sl, t_scale), (e_sl, e_scale) = (
        contract.slices["joint_ticks"],
        contract.slices["regulating_error"],
    )
    present = xp.round(obs[..., t_sl] / t_scale) + xp.asarray(contract.home_ticks)
    goal = present + xp.round(obs[..., e_sl] / e_scale)
    return present, goal


# --------------------------------------------------------------------------------------------
# Actions
# --------------------------------------------------------------------------------------------
def decode_action(
    xp: Any, contract: Contract, action: Any, *, base_feet: Any = None, fallback: Any = None
) -> Any:
    """The servo goals (..., 24) [rad] of an action (..., A), within the joint range.

    ``joint_absolute``: the action is the goals. Otherwise the action is clipped to
    ``action_clip`` and scaled: ``joint``, goals = ``default_pose + scale * action``; foottip
    modes, foot targets = ``base_feet + scale * action`` (6 x 3) through the IKT (ideal foottip
    orientation straight down), a leg the IKT does not solve keeping its ``fallback`` goals
    (the module docstring's rule). Every mode's goals are then clipped to the joint range.

    Args:
        xp: array namespace.
        contract: the contract.
        action: the policy's action (..., A).
        base_feet: foottip modes: what the offsets are added to, in R0 [m] (..., 6, 3): the home
            pose's feet (``foottip``) or the gait's targets for this period (``residual``).
        fallback: foottip modes: the goals (..., 24) [rad] a leg keeps where the IKT fails: the
            previous decoded goals (``foottip``) or the gait's own goals (``residual``).

    Raises:
        ContractError: a foottip mode without ``base_feet`` or ``fallback``.
    """
    lo, hi = contract.joint_lower, contract.joint_upper
    mode = contract.action_mode
    if mode == "joint_absolute":
        return xp.clip(action, lo, hi)
    action = xp.clip(action, *contract.action_clip)
    if mode == "joint":
        goal = xp.asarray(contract.default_pose) + contract.action_scale * action
        return xp.clip(goal, lo, hi)
    if base_feet is None or fallback is None:
        raise ContractError(f"action mode {mode!r} needs base_feet and fallback")
    offsets = xp.reshape(action, action.shape[:-1] + (spec.NUM_LEGS, 3))
    targets = base_feet + contract.action_scale * offsets
    down = xp.asarray(FOOT_ORIENTATION, dtype=targets.dtype)[None, :]
    # Lanes the IKT masks out may compute inf before they are replaced; numpy would warn.
    quiet = np.errstate(all="ignore") if xp is np else contextlib.nullcontext()
    with quiet:
        q, status = _kc.leg_ikt(xp, targets, down, _LEGS)
    ok = (status == int(_kc.IKStatus.OK))[..., None]
    keep = xp.reshape(fallback, fallback.shape[:-1] + (spec.NUM_LEGS, spec.JOINTS_PER_LEG))
    goal = xp.reshape(xp.where(ok, q, keep), q.shape[:-2] + (spec.NUM_JOINTS,))
    return xp.clip(goal, lo, hi)
