"""Learned foot-strike detectors, written once over an array namespace (numpy or jax.numpy).

The thesis (4.2.1) detects a strike when a leg's mean absolute regulating error exceeds Table 6's
fixed threshold, and names two better methods: a dynamic model of the leg that predicts the
error a free swing would have, and the leg's geometric Jacobian. This module holds the maths of
the learned detectors; :mod:`hantr_rl.strike_detector` (numpy, for the robot) and
:mod:`training.detectors` (jax and optax, for fitting) are its thin users.

**Inputs** are only what the robot has each control period, per leg: the present positions read
on the bus and the goals written one period earlier [ticks], the same pair from the
:data:`HISTORY` periods before (a short history, :class:`History`), the gait's commanded
foottip speed [m/s] and its swing phase (the foot target's height above the nominal support
plane [m], :func:`hantr_rl.gait.target_heights`). :func:`leg_features` turns them into
:data:`FEATURE_NAMES`, per leg (..., 6, F):

- ``e<k>_<j>``: the signed regulating error ``goal - present`` of joint ``j`` ``k`` periods ago
  [ticks];
- ``dgoal_<j>``: the commanded joint step ``goal - previous goal`` [ticks per period];
- ``dpresent<k>_<j>``: the measured joint step ``k`` periods ago [ticks per period];
- ``q_<j>``: the joint angle of the present reading [rad] (the leg's configuration, which sets
  how a vertical ground force shows in each joint);
- ``target_height`` [m] and ``foottip_speed`` [m/s].

The leg's geometric Jacobian is not among them: :func:`hantr_rl.kinematics_np.leg_jacobian`
costs milliseconds a cycle in numpy for six legs (measured in ``benchmarks/bench_detector.py``),
far over the detector's budget of 0.2 ms, and the joint angles carry the same information.

**Detectors** (a strike fires in a period where the score is above zero; the gait latches the
first one of each descent):

- :func:`classifier_logit`: a small MLP (tanh) on the standardised :func:`classifier_inputs`
  (:data:`SUMMARY_NAMES`): the Femur's and Tibia's signed errors and steps, which a vertical
  ground force loads in every direction of travel, and the leg's mean absolute errors and steps
  over its four joints. Per-joint Coxa and Trochanter inputs would tie the classifier to the
  directions of travel it was fitted on (measured: held-out directions lose about 0.1 F1).
  The score is its logit minus a decision offset.
- :func:`free_swing_residual`: the thesis's dynamic-model method. A discrete model of the
  servo-driven leg in free swing predicts each joint's step from the commanded move
  ``goal - previous present``, the previous step (the joint's velocity) and a constant (the
  droop under the leg's weight), one linear law per joint of the leg (Coxa, Trochanter, Femur,
  Tibia; the linearised servo law with its lag, fitted on free-swing samples). A foot that
  meets the ground stops moving as predicted, so the leg's mean absolute residual [ticks] is
  compared with a learned margin ``m0 + m1 * foottip_speed`` [ticks] (:func:`dynamic_score`).

Shapes: readings and goals are (..., 24) in servo ID order; the speed broadcasts to the batch
``...``; heights are (..., 6). Everything is pure and branch-free: jit and vmap with
``xp = jax.numpy``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from hantr_rl import spec

HISTORY = 2
"""Previous periods of (present, goal) the detectors see besides the present one."""

_J = spec.JOINTS_PER_LEG
_JOINT_NAMES = tuple(str(j) for j in range(_J))
FEATURE_NAMES: tuple[str, ...] = (
    tuple(f"e{k}_{j}" for k in range(HISTORY + 1) for j in _JOINT_NAMES)
    + tuple(f"dgoal_{j}" for j in _JOINT_NAMES)
    + tuple(f"dpresent{k}_{j}" for k in range(HISTORY) for j in _JOINT_NAMES)
    + tuple(f"q_{j}" for j in _JOINT_NAMES)
    + ("target_height", "foottip_speed")
)
"""Per-leg features of :func:`leg_features`, in order (units in the module docstring)."""
NUM_FEATURES = len(FEATURE_NAMES)
E0 = FEATURE_NAMES.index("e0_0")
E1 = FEATURE_NAMES.index("e1_0")
DGOAL = FEATURE_NAMES.index("dgoal_0")
DPRESENT = FEATURE_NAMES.index("dpresent0_0")
DPRESENT1 = FEATURE_NAMES.index("dpresent1_0")
Q = FEATURE_NAMES.index("q_0")
HEIGHT = FEATURE_NAMES.index("target_height")
SPEED = FEATURE_NAMES.index("foottip_speed")
"""First column of each group of four (one per joint), and of the height and the speed."""
FEMUR, TIBIA = 2, 3
"""Joints of a leg in the vertical plane of its Femur and Tibia (servo order in the leg)."""
_FT = slice(FEMUR, TIBIA + 1)  # adjacent: a slice, much cheaper in numpy than a fancy index

SUMMARY_NAMES: tuple[str, ...] = (
    tuple(f"e{k}_{j}" for k in range(HISTORY + 1) for j in (FEMUR, TIBIA))
    + tuple(f"mean_abs_e{k}" for k in range(HISTORY + 1))
    + ("mean_abs_dgoal",)
    + tuple(f"mean_abs_dpresent{k}" for k in range(HISTORY))
    + tuple(f"{name}_{j}" for name in ("dgoal", "dpresent0", "q") for j in (FEMUR, TIBIA))
    + ("target_height", "foottip_speed")
)
"""The classifier's inputs (:func:`classifier_inputs`), names as in :data:`FEATURE_NAMES`."""
NUM_SUMMARY = len(SUMMARY_NAMES)

DYNAMIC_INPUTS = ("commanded_move", "previous_step", "constant")
"""Inputs of the free-swing model of each joint, in the order of its coefficients (3,)."""


class History(NamedTuple):
    """The last :data:`HISTORY` periods' readings and goals, newest first.

    Attributes:
        present: (..., HISTORY, 24) present positions [ticks].
        goal: (..., HISTORY, 24) the goals they were compared with [ticks].
    """

    present: Any
    goal: Any


def start_history(xp: Any, present_ticks: Any, goal_ticks: Any) -> History:
    """A history that repeats the first reading: a start or a reset has no past."""
    p = xp.asarray(present_ticks)
    g = xp.asarray(goal_ticks)
    rep = (1,) * (p.ndim - 1)
    return History(
        xp.tile(p[..., None, :], rep + (HISTORY, 1)), xp.tile(g[..., None, :], rep + (HISTORY, 1))
    )


def push_history(xp: Any, hist: History, present_ticks: Any, goal_ticks: Any) -> History:
    """The history after this period: the newest reading in front, the oldest dropped."""
    p = xp.asarray(present_ticks, dtype=hist.present.dtype)[..., None, :]
    g = xp.asarray(goal_ticks, dtype=hist.goal.dtype)[..., None, :]
    return History(
        xp.concatenate([p, hist.present[..., :-1, :]], axis=-2),
        xp.concatenate([g, hist.goal[..., :-1, :]], axis=-2),
    )


def _legs(x: Any) -> Any:
    return x.reshape(x.shape[:-1] + (spec.NUM_LEGS, _J))


def leg_features(
    xp: Any,
    hist: History,
    present_ticks: Any,
    goal_ticks: Any,
    foottip_speed: Any,
    target_height: Any,
) -> Any:
    """Features of every leg (..., 6, :data:`NUM_FEATURES`), :data:`FEATURE_NAMES` order.

    Args:
        xp: array namespace.
        hist: the previous periods (:class:`History`, before this period is pushed).
        present_ticks: this period's readings (..., 24) [ticks].
        goal_ticks: the goals they are compared with, written last period (..., 24) [ticks].
        foottip_speed: commanded foottip speed [m/s], broadcastable to ``...``.
        target_height: foot targets above the nominal support plane (..., 6) [m].
    """
    dtype = hist.present.dtype
    present = xp.asarray(present_ticks, dtype=dtype)
    goal = xp.asarray(goal_ticks, dtype=dtype)
    # Readings and goals of this and the previous periods, newest first: (..., K, 24), K =
    # HISTORY + 1. Whole-array operations: on the robot a few large numpy calls cost less than
    # many small ones.
    p = xp.concatenate([present[..., None, :], hist.present], axis=-2)
    g = xp.concatenate([goal[..., None, :], hist.goal], axis=-2)
    lead = present.shape[:-1]

    def per_leg(x: Any) -> Any:  # (..., K, 24) -> (..., 6, K * 4), period-major per leg
        k = x.shape[-2]
        x = x.reshape(lead + (k, spec.NUM_LEGS, _J))
        return x.swapaxes(-3, -2).reshape(lead + (spec.NUM_LEGS, k * _J))

    errors = per_leg(g - p)
    dgoal = _legs(goal - hist.goal[..., 0, :])
    dpresent = per_leg(p[..., :-1, :] - p[..., 1:, :])
    q = _legs((present - spec.AX12_CENTER_TICK) * spec.AX12_RAD_PER_TICK)
    height = xp.asarray(target_height, dtype=dtype)[..., None]
    speed = 0.0 * height + xp.asarray(foottip_speed, dtype=dtype)[..., None, None]
    return xp.concatenate([errors, dgoal, dpresent, q, height, speed], axis=-1)


def _group(f: Any, first: int) -> Any:
    return f[..., first : first + _J]


def classifier_inputs(xp: Any, features: Any) -> Any:
    """The classifier's inputs (..., :data:`NUM_SUMMARY`) of features (..., F)."""
    f = features
    lead = f.shape[:-1]
    errors = f[..., E0 : E0 + _J * (HISTORY + 1)].reshape(lead + (HISTORY + 1, _J))
    steps = f[..., DPRESENT : DPRESENT + _J * HISTORY].reshape(lead + (HISTORY, _J))
    dgoal = _group(f, DGOAL)
    # Means as sums over the four joints: numpy's mean costs more than the arithmetic here.
    inv = 1.0 / _J
    return xp.concatenate(
        [
            errors[..., _FT].reshape(lead + (2 * (HISTORY + 1),)),
            xp.abs(errors).sum(axis=-1) * inv,
            xp.abs(dgoal).sum(axis=-1, keepdims=True) * inv,
            xp.abs(steps).sum(axis=-1) * inv,
            dgoal[..., _FT],
            steps[..., 0, _FT],
            _group(f, Q)[..., _FT],
            f[..., HEIGHT : SPEED + 1],
        ],
        axis=-1,
    )


def classifier_logit(xp: Any, params: dict[str, Any], features: Any) -> Any:
    """The MLP's logit per leg (...,) of features (..., F).

    ``params``: ``mean``, ``std`` (:data:`NUM_SUMMARY`,) standardise
    :func:`classifier_inputs`; ``w<i>``, ``b<i>`` the layers (tanh between them, a linear last
    layer to one output); ``offset`` the decision offset.
    """
    return mlp_logit(xp, params, classifier_inputs(xp, features))


def mlp_logit(xp: Any, params: dict[str, Any], inputs: Any) -> Any:
    """The MLP of :func:`classifier_logit` on its inputs (..., :data:`NUM_SUMMARY`)."""
    h = (inputs - params["mean"]) / params["std"]
    layers = sum(k[0] == "w" for k in params)
    for i in range(layers):
        h = h @ params[f"w{i}"] + params[f"b{i}"]
        if i < layers - 1:
            h = xp.tanh(h)
    return h[..., 0] - params["offset"]


def dynamic_inputs(features: Any, xp: Any) -> Any:
    """The free-swing model's inputs per joint (..., 4 joints, :data:`DYNAMIC_INPUTS`).

    The commanded move of this period is this goal minus the previous reading
    (``e0 + dpresent0``); the previous step is ``dpresent1``.
    """
    move = _group(features, E0) + _group(features, DPRESENT)
    before = _group(features, DPRESENT1)
    return xp.stack([move, before, xp.ones_like(move)], axis=-1)


def free_swing_residual(xp: Any, coef: Any, features: Any) -> Any:
    """Measured minus predicted joint step, per joint (..., 6, 4) [ticks].

    ``coef`` (4 joints, 3 inputs): the free-swing model, :data:`DYNAMIC_INPUTS` order.
    """
    pred = xp.sum(dynamic_inputs(features, xp) * coef, axis=-1)
    return _group(features, DPRESENT) - pred


def dynamic_score(xp: Any, coef: Any, margin: Any, features: Any) -> Any:
    """The dynamic-model detector's score per leg (...,) [ticks]: > 0 fires.

    The leg's mean absolute free-swing residual minus the margin ``margin[0] + margin[1] *
    foottip_speed`` [ticks, ticks s/m].
    """
    resid = xp.mean(xp.abs(free_swing_residual(xp, coef, features)), axis=-1)
    return resid - (margin[0] + margin[1] * features[..., SPEED])
