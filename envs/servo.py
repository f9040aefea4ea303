"""The Dynamixel AX-12A position servo as a torque law, over numpy or jax.numpy.

MuJoCo's built-in ``position`` actuator is a PD law with a fixed force limit; the AX-12A is not:
its available torque falls with speed, because the servo is a DC motor behind a 254:1 gearbox and
the motor's back-EMF eats into the supply voltage. The environment therefore computes the joint
torque with :func:`servo_torque` before every physics step and writes it to the model's ``motor``
actuators (see :mod:`envs.hantr_model`).

The model, per joint (all quantities at the output shaft, SI units):

1. Regulating error ``e = goal - q`` [rad].
2. Compliance (the AX-12A's internal P controller, Protocol 1.0 registers 26 to 29): no drive
   inside the compliance margin ``m``; beyond it the PWM duty rises linearly and reaches full
   duty ``compliance_slope`` ticks past the margin::

       e_m  = sign(e) * max(|e| - m, 0)
       duty = clip(e_m / s + sign(e_m) * punch, -torque_limit, torque_limit)

   with ``m`` and ``s`` the margin and slope converted from ticks to radians. This is the usual
   reading of the datasheet's compliance diagram (torque ramps over the slope region towards the
   goal); the firmware's exact curve is not published. ``punch`` is the minimum duty the servo
   applies as soon as the error leaves the margin (register 48 as a fraction of 1023, factory
   32). The firmware steps to it; here it is reached over ``punch_ramp`` ticks past the margin
   (default half a tick, below the encoder's resolution, so the servo's own reading cannot tell
   the difference), which keeps the law continuous for the integrator and for gradients.
3. DC motor with back-EMF, scaled to the output shaft: at supply voltage ``V``::

       tau = stall_torque * (V / nominal_voltage) * duty - (stall_torque / no_load_speed) * qd
       tau = clip(tau, -stall_torque * V / nominal_voltage, +stall_torque * V / nominal_voltage)

   At full duty the torque falls linearly with speed from the stall torque at ``qd = 0`` to zero
   at the no-load speed (``spec.AX12_NO_LOAD_SPEED`` at 12 V), the datasheet's speed-torque line.
   HAntR's servos run from its 3-cell pack, 11.1 V nominal (``spec.PACK_NOMINAL_VOLTAGE``), so
   the default ``voltage`` is 11.1 V and the datasheet's 12 V is ``nominal_voltage``.
   The speed term is the motor's electrical damping ``k_t k_e / R`` seen through the gearbox; it
   does not depend on ``V``, so the no-load speed scales with the voltage as a DC motor's does.
   The final clip is the motor's stall current: back-driving the servo against its duty cannot
   draw more than stall torque from it. The damping also acts inside the compliance margin (the
   H-bridge brakes, it does not let the motor coast); mechanical gearbox friction is not part of
   this law but of the MuJoCo joint (``frictionloss``, ``damping``, see :mod:`envs.hantr_model`).

Shapes: ``goal``, ``q`` and ``qd`` broadcast against each other (e.g. (24,) or (batch, 24)), and
every field of :class:`ServoParams` may be a float or an array broadcastable to them (per-joint
domain randomisation). The function is pure and jit/vmap/grad-able with ``xp=jax.numpy``; pass the
parameters as a closed-over constant (or build a :class:`ServoParams` of traced arrays inside the
jitted function).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hantr_rl import spec

__all__ = [
    "DEFAULT_SERVO",
    "ServoCalibration",
    "ServoParams",
    "read_calibration",
    "servo_torque",
]

ArrayLike = Any  # a float, numpy array or jax array; kept loose so both namespaces type-check


@dataclass(frozen=True)
class ServoParams:
    """Parameters of the AX-12A torque law (see the module docstring for the equations).

    Attributes:
        compliance_margin: dead band around the goal [ticks of ``spec.AX12_RAD_PER_TICK``];
            the AX-12A's factory CW/CCW Compliance Margin is 1.
        compliance_slope: error beyond the margin at which the duty saturates [ticks]; the
            factory CW/CCW Compliance Slope is 32. Sets the stiffness, see :attr:`kp`.
        punch: minimum duty once the error leaves the margin, a fraction 0..1 of full duty:
            the factory Punch register, 32 of 1023 (about 0.03).
        punch_ramp: error past the margin over which the duty rises to ``punch`` [ticks]; > 0
            keeps the law continuous (see the module docstring).
        torque_limit: Torque Limit register as a fraction 0..1 of full duty (1023 = 1.0).
        voltage: supply voltage [V]: HAntR's pack, 11.1 V nominal, 12.6 V charged
            (``spec.PACK_VOLTAGE_RANGE`` over a run). The datasheet rates the servo at 12 V.
        nominal_voltage: voltage at which ``stall_torque`` and ``no_load_speed`` hold [V].
        stall_torque: stall torque at ``nominal_voltage`` [N m].
        no_load_speed: no-load speed at ``nominal_voltage`` [rad/s].
    """

    compliance_margin: ArrayLike = float(spec.AX12_FACTORY_COMPLIANCE_MARGIN)
    compliance_slope: ArrayLike = float(spec.AX12_FACTORY_COMPLIANCE_SLOPE)
    punch: ArrayLike = spec.AX12_FACTORY_PUNCH / (spec.AX12_TICKS - 1)
    punch_ramp: ArrayLike = 0.5
    torque_limit: ArrayLike = 1.0
    voltage: ArrayLike = spec.PACK_NOMINAL_VOLTAGE
    nominal_voltage: ArrayLike = spec.AX12_VOLTAGE_MAX
    stall_torque: ArrayLike = spec.AX12_STALL_TORQUE
    no_load_speed: ArrayLike = spec.AX12_NO_LOAD_SPEED

    def __post_init__(self) -> None:
        """Check the values that are concrete numbers (arrays and tracers pass unchecked)."""
        checks = {
            "compliance_margin": lambda v: v >= 0.0,
            "compliance_slope": lambda v: v > 0.0,
            "punch": lambda v: 0.0 <= v <= 1.0,
            "punch_ramp": lambda v: v > 0.0,
            "torque_limit": lambda v: 0.0 <= v <= 1.0,
            "voltage": lambda v: v > 0.0,
            "nominal_voltage": lambda v: v > 0.0,
            "stall_torque": lambda v: v > 0.0,
            "no_load_speed": lambda v: v > 0.0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if isinstance(value, (int, float)) and not (math.isfinite(value) and ok(value)):
                raise ValueError(f"ServoParams.{name} is out of range: {value!r}")

    @property
    def voltage_scale(self) -> ArrayLike:
        """``voltage / nominal_voltage``: scales the stall torque and the no-load speed."""
        return self.voltage / self.nominal_voltage

    @property
    def kp(self) -> ArrayLike:
        """Small-signal stiffness beyond the margin, below saturation [N m / rad]."""
        slope = self.compliance_slope * spec.AX12_RAD_PER_TICK
        return self.stall_torque * self.voltage_scale * self.torque_limit / slope

    @property
    def back_emf_damping(self) -> ArrayLike:
        """Electrical damping at the output, ``stall_torque / no_load_speed`` [N m s / rad]."""
        return self.stall_torque / self.no_load_speed


DEFAULT_SERVO = ServoParams()
"""The AX-12A at its factory compliance and punch settings, on HAntR's 11.1 V pack."""


def servo_torque(
    goal: ArrayLike,
    q: ArrayLike,
    qd: ArrayLike,
    params: ServoParams = DEFAULT_SERVO,
    *,
    xp: Any = np,
) -> ArrayLike:
    """Output-shaft torque of AX-12A servos holding ``goal``.

    Args:
        goal: goal joint angles [rad], any shape broadcastable with ``q``.
        q: present joint angles [rad].
        qd: present joint velocities [rad/s].
        params: servo parameters; each field a float or an array broadcastable with ``q``.
        xp: array namespace, ``numpy`` (default) or ``jax.numpy``.

    Returns:
        Joint torque [N m], the broadcast shape of the inputs, positive in the direction of
        positive joint angle (it pushes ``q`` towards ``goal``).
    """
    goal, q, qd = xp.asarray(goal), xp.asarray(q), xp.asarray(qd)
    margin = params.compliance_margin * spec.AX12_RAD_PER_TICK
    slope = params.compliance_slope * spec.AX12_RAD_PER_TICK

    error = goal - q
    beyond = xp.maximum(xp.abs(error) - margin, 0.0)
    direction = xp.sign(error)
    # Punch applies only where the error has left the margin (there ``direction`` is +-1),
    # reached over ``punch_ramp`` so that the law stays continuous.
    ramp = params.punch_ramp * spec.AX12_RAD_PER_TICK
    punch = params.punch * xp.minimum(beyond / ramp, 1.0)
    duty = xp.clip(direction * (beyond / slope + punch), -params.torque_limit, params.torque_limit)

    stall = params.stall_torque * params.voltage_scale
    tau = stall * duty - params.back_emf_damping * qd
    return xp.clip(tau, -stall, stall)


def torque_across_write(
    before: ArrayLike,
    after: ArrayLike,
    share: ArrayLike,
    q: ArrayLike,
    qd: ArrayLike,
    params: ServoParams = DEFAULT_SERVO,
) -> np.ndarray:
    """Mean torque over a physics step in which the goal changes (numpy) [N m].

    A goal written ``share`` of the way into a step (``before`` acting until then, ``after``
    from then on) [rad, rad, -]: the torque held over the step is the share-weighted mean of
    the two, the step's impulse as the write splits it; ``share`` 1 is ``before`` throughout.
    Without it a goal acts from a whole physics step, which moves every goal by up to one step
    (2 ms), by the same amount for a stretch of a log (its cycles keep their phase to the
    step grid), and a fitted read delay absorbs it (docs/sysid.md). The virtual robot and the
    servo identification's replay both hold goals so.
    """
    share = np.asarray(share)
    tau = servo_torque(before, q, qd, params)
    if np.all(share >= 1.0):
        return tau
    return share * tau + (1.0 - share) * servo_torque(after, q, qd, params)


# --------------------------------------------------------------------------------------------
# A calibration: the servo law and the joints fitted to a robot's logs, as a JSON file
# --------------------------------------------------------------------------------------------
CALIBRATION_FORMAT = "hantr-servo-calibration"
"""The ``format`` of a calibration file (``python -m training.sysid``'s ``servo.json``)."""
CALIBRATION_VERSION = 1
"""Its ``format_version``; a file of another version is refused."""
_FITTED_SERVO_FIELDS = (
    "compliance_margin",
    "compliance_slope",
    "punch",
    "voltage",
    "stall_torque",
    "no_load_speed",
)


@dataclass(frozen=True)
class ServoCalibration:
    """What the servo identification fits: the torque law, the gearbox and the bus's delay.

    The simulator's nominal servo is the datasheet's (:data:`DEFAULT_SERVO`, the joints'
    ``ModelOptions`` friction and damping, no extra read delay); a calibration replaces it, and
    domain randomisation is centred on it (``LocomotionConfig.servo_params``).

    Attributes:
        servo: the AX-12A law's parameters (floats).
        group_torque_scale: per joint group (Coxa, Trochanter, Femur, Tibia) scale on the
            stall torque [-]: loads, wear or inertia the model gets wrong per group.
        joint_frictionloss: Coulomb friction of the gearbox at the output [N m] (MuJoCo's
            joint ``frictionloss``).
        joint_damping: viscous friction of the gearbox at the output [N m s / rad].
        read_delay: delay of every position sample behind the bus schedule's wire model, in
            the simulator's convention (``RandomizationConfig.read_delay``) [s].
        read_jitter: standard deviation of that delay from cycle to cycle [s].
    """

    servo: ServoParams = DEFAULT_SERVO
    group_torque_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    joint_frictionloss: float = 0.05
    joint_damping: float = 0.02
    read_delay: float = 0.0
    read_jitter: float = 0.0

    def __post_init__(self) -> None:
        """Validate on the host; messages say which value is out of range."""
        scale = tuple(float(v) for v in self.group_torque_scale)
        if len(scale) != spec.JOINTS_PER_LEG or not all(math.isfinite(v) and v > 0 for v in scale):
            raise ValueError(f"group_torque_scale must be 4 positive numbers, got {scale}")
        object.__setattr__(self, "group_torque_scale", scale)
        for name in ("joint_frictionloss", "joint_damping", "read_jitter"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not math.isfinite(self.read_delay):
            raise ValueError(f"read_delay must be finite, got {self.read_delay!r}")

    def servo_params(self) -> ServoParams:
        """The law's parameters with the group scales applied: stall torque (24,) if not 1."""
        if all(v == 1.0 for v in self.group_torque_scale):
            return self.servo
        scale = np.tile(np.asarray(self.group_torque_scale), spec.NUM_LEGS)
        return dataclasses.replace(self.servo, stall_torque=self.servo.stall_torque * scale)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON (SI units, the law's registers in ticks and fractions as in ServoParams)."""
        return {
            "servo": {k: float(getattr(self.servo, k)) for k in _FITTED_SERVO_FIELDS},
            "group_torque_scale": list(self.group_torque_scale),
            "joint_frictionloss": self.joint_frictionloss,
            "joint_damping": self.joint_damping,
            "read_delay": self.read_delay,
            "read_jitter": self.read_jitter,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ServoCalibration:
        """Inverse of :meth:`to_json`; raises ``ValueError`` naming a missing or bad entry."""
        try:
            servo = data["servo"]
            unknown = sorted(set(servo) - set(_FITTED_SERVO_FIELDS))
            if unknown:
                raise ValueError(f"unknown servo fields {unknown}")
            return cls(
                servo=ServoParams(**{k: float(v) for k, v in servo.items()}),
                group_torque_scale=tuple(float(v) for v in data["group_torque_scale"]),
                joint_frictionloss=float(data["joint_frictionloss"]),
                joint_damping=float(data["joint_damping"]),
                read_delay=float(data["read_delay"]),
                read_jitter=float(data["read_jitter"]),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed servo calibration: missing or bad {exc}") from exc


def read_calibration(path: str | Path) -> ServoCalibration:
    """The calibration in a ``python -m training.sysid`` JSON file (its ``calibration`` entry).

    Raises:
        ValueError: the file is missing, not JSON, of another format or version, or malformed;
            the message names the file and what to do.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(
            f"{path}: no such servo calibration; fit one with python -m training.sysid LOG.csv"
            f" --out {path}"
        ) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable JSON servo calibration ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != CALIBRATION_FORMAT:
        raise ValueError(f"{path}: not a servo calibration (format {CALIBRATION_FORMAT!r})")
    if data.get("format_version") != CALIBRATION_VERSION:
        raise ValueError(
            f"{path}: calibration format_version {data.get('format_version')!r}; this version"
            f" reads {CALIBRATION_VERSION}: fit it again with python -m training.sysid"
        )
    try:
        return ServoCalibration.from_json(data["calibration"])
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from exc
