"""The thesis's seamless tripod gait driving the simulated HAntR, and gait rollouts.

:class:`GaitPolicy` turns the environment's actor observation plus a batch of
:class:`hantr_rl.gait.GaitState` into ``joint_absolute`` actions (the 24 servo goals [rad]),
jitted and vmapped over the batch. It reads only what the robot has: the observation segments
``joint_ticks`` (present minus home [ticks], scaled) and ``regulating_error`` (goal minus present
[ticks], scaled), decoded by the task's contract (:func:`hantr_rl.contract.decode_ticks`, by
segment name, never by fixed offsets). So the gait sees exactly the bus readings the robot's
runtime would.

:func:`rollout` runs it on the CPU backend :class:`envs.batch_env.BatchLocomotion` and
:func:`rollout_mjx` on :class:`envs.mjx_env.MjxLocomotion`; both return a :class:`GaitRollout` of
time-major numpy arrays that :mod:`hantr_rl.metrics` scores directly. :func:`rollout` can also
take its strike thresholds from a :class:`hantr_rl.thresholds.ThresholdModel`, and can force
strikes from the simulator's contacts (``oracle_delay``) to collect that model's training data.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.batch_env import BatchLocomotion
from envs.locomotion import Locomotion
from hantr_rl import contract as sim2real
from hantr_rl import gait, gait_np, metrics, spec, thresholds
from hantr_rl.contract import layout_slices
from hantr_rl.gait import GaitParams, GaitState
from hantr_rl.strike_detector import DetectorRunner

_CTRL_DT_TOL = 1e-9  # [s] the gait's control period must equal the environment's
_ORACLE_ERROR_TICKS = 1e7  # far above any threshold: the contact oracle's forced strike


def privileged_slices(task: Locomotion) -> dict[str, tuple[slice, float]]:
    """Slices of the privileged segments in ``obs["privileged_state"]`` (after the actor's)."""
    actor = sum(s.size for s in task.observation_layout())
    return layout_slices(task.privileged_layout(), actor)


def _as_param_list(params: GaitParams | Sequence[GaitParams], num_envs: int) -> list[GaitParams]:
    if isinstance(params, GaitParams):
        return [params] * num_envs
    params = list(params)
    if len(params) != num_envs:
        raise ValueError(f"need one GaitParams per environment ({num_envs}), got {len(params)}")
    for p in params:
        if not isinstance(p, GaitParams):
            raise TypeError(f"params must be GaitParams, got {type(p).__name__}")
    return params


class GaitPolicy:
    """The seamless tripod gait as a batched ``joint_absolute`` policy for one task.

    Args:
        task: the locomotion task; its ``action_mode`` must be ``"joint_absolute"``.
        params: one :class:`GaitParams` for every environment, or one per environment.
        num_envs: batch size.

    Raises:
        ValueError: wrong action mode, a control period that differs from the task's
            ``ctrl_dt``, or an observation layout without the two tick segments.
    """

    def __init__(
        self, task: Locomotion, params: GaitParams | Sequence[GaitParams], num_envs: int
    ) -> None:
        if task.config.action_mode != "joint_absolute":
            raise ValueError(
                "GaitPolicy drives the servo goals directly: create the task with "
                f"action_mode='joint_absolute' (got {task.config.action_mode!r})"
            )
        self.params = _as_param_list(params, num_envs)
        for p in self.params:
            if abs(p.control_period - task.config.ctrl_dt) > _CTRL_DT_TOL:
                raise ValueError(
                    f"GaitParams.control_period ({p.control_period} s) must equal the task's "
                    f"ctrl_dt ({task.config.ctrl_dt} s)"
                )
        for name in ("joint_ticks", "regulating_error"):
            if name not in task.contract.slices:
                raise ValueError(f"the observation layout has no {name!r} segment")
        self.task = task
        self.num_envs = num_envs
        self.arrays = gait.stack_params(self.params)
        self._init = jax.jit(jax.vmap(gait.init_state))
        self.act_fn = jax.jit(jax.vmap(self.act_one))
        """Jitted, vmapped :meth:`act_one`: ``(arrays, states, obs) -> (action, states, info)``."""

    def decode_ticks(self, obs_state: Any, xp: Any = jnp) -> tuple[Any, Any]:
        """Present and goal ticks (..., 24) from actor observations (..., D), by segment name.

        The contract's decoder (:func:`hantr_rl.contract.decode_ticks`); ``xp`` is
        ``jax.numpy`` (traceable) or ``numpy``.
        """
        return sim2real.decode_ticks(xp, self.task.contract, obs_state)

    def act_one(
        self,
        arrays: gait.GaitArrays,
        state: GaitState,
        obs_state: jax.Array,
        extra_error_ticks: jax.Array | None = None,
        threshold_ticks: jax.Array | None = None,
        detected: jax.Array | None = None,
    ) -> tuple[jax.Array, GaitState, dict[str, jax.Array]]:
        """One environment: ``obs["state"]`` (D,) and gait state -> action (24,) [rad].

        ``extra_error_ticks`` (24,) is added to the goal ticks the gait sees (default none):
        :func:`rollout`'s contact oracle uses it to force strikes. ``threshold_ticks`` (6,)
        replaces the fixed strike threshold for this period (default: the params');
        ``detected`` (6,) bool, a learned detector's decisions, replaces the threshold test.
        """
        present, goal = self.decode_ticks(obs_state)
        if extra_error_ticks is not None:
            goal = goal + extra_error_ticks
        state, q_goal, info = gait.step(arrays, state, present, goal, threshold_ticks, detected)
        return q_goal, state, info

    def init_state(self) -> GaitState:
        """Initial gait states of the whole batch (leading axis ``num_envs``)."""
        return self._init(self.arrays)

    def reset_where(self, state: GaitState, done: np.ndarray) -> GaitState:
        """The batch's states with those of finished environments (``done`` (N,)) restarted."""
        fresh = self.init_state()
        mask = jnp.asarray(np.asarray(done, bool))

        def pick(new: jax.Array, old: jax.Array) -> jax.Array:
            return jnp.where(mask.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)

        return jax.tree.map(pick, fresh, state)

    def act(
        self,
        obs_state: Any,
        state: GaitState,
        extra_error_ticks: Any = None,
        threshold_ticks: Any = None,
        detected: Any = None,
    ) -> tuple[np.ndarray, GaitState, dict[str, np.ndarray]]:
        """Batched step: observations (N, D) -> numpy actions (N, 24) [rad], states, info.

        ``extra_error_ticks`` (N, 24), optional, is added to the goal ticks the gait sees;
        ``threshold_ticks`` (N, 6), optional, replaces the fixed strike thresholds;
        ``detected`` (N, 6) bool, optional, a learned detector's decisions, the threshold test.
        """
        if extra_error_ticks is None:
            extra_error_ticks = np.zeros((self.num_envs, spec.NUM_JOINTS), np.float32)
        if threshold_ticks is None:
            threshold_ticks = np.repeat(
                np.asarray(self.arrays.threshold_ticks)[:, None], spec.NUM_LEGS, axis=1
            )
        args = (
            self.arrays,
            state,
            jnp.asarray(obs_state),
            jnp.asarray(extra_error_ticks),
            jnp.asarray(threshold_ticks, dtype=self.arrays.threshold_ticks.dtype),
        )
        if detected is None:
            action, state, info = self.act_fn(*args)
        else:
            action, state, info = self.act_fn(*args, jnp.asarray(detected, bool))
        return np.asarray(action, np.float32), state, jax.tree.map(np.asarray, info)


@dataclass
class GaitRollout:
    """Per-step arrays of a gait rollout, time-major ``(T, N, ...)``, numpy.

    Step ``k`` is the observation after ``k`` control periods (``k = 0``: after reset), what the
    gait made of it, and the action sent. Where an episode ended (``done[k]``) the environment
    was reset, and step ``k + 1`` starts the new episode with a fresh gait state.

    Attributes:
        dt: control period [s].
        torso_pos: torso position in the world (T, N, 3) [m].
        torso_yaw: torso yaw in the world (T, N) [rad].
        heading: commanded direction in the world at each step (T, N, 2), unit vectors: the
            gait's torso-frame direction turned by the torso's yaw.
        height: torso height in the world (T, N) [m] (privileged ``height``).
        contact: true foot contacts (T, N, 6) (privileged ``contact``).
        feet: true foot positions in the torso frame (T, N, 6, 3) [m] (privileged ``feet``).
        joint_vel: true joint velocities (T, N, 24) [rad/s] (privileged ``joint_vel``).
        present_ticks: servo readings the gait saw (T, N, 24) [ticks].
        goal_ticks: the goals of the previous period the gait saw (T, N, 24) [ticks].
        q_goal: the gait's joint goals sent (T, N, 24) [rad].
        strike: strikes the gait detected (T, N, 6).
        swinging: whether each leg was in segment A, B or C when the reading came (T, N, 6).
        in_descent: whether it was in segment C, the detection window (T, N, 6).
        descent_phase: fraction of segment C done when the reading came (T, N, 6), 0 outside.
        target_height: each foot target above the nominal support plane then (T, N, 6) [m].
        segment: each leg's segment code after the step (T, N, 6), see
            :data:`hantr_rl.gait.SEGMENT_NAMES`.
        error_ticks: mean absolute regulating error per leg (T, N, 6) [ticks].
        foot_targets: the gait's foottip targets in R0 (T, N, 6, 3) [m].
        done: episode ended after the step (T, N).
        fell: the environment's fall flag of the step (T, N).
        support_speed: each environment's nominal support speed (N,) [m/s], the expected torso
            speed along the direction of travel.
    """

    dt: float
    torso_pos: np.ndarray
    torso_yaw: np.ndarray
    heading: np.ndarray
    height: np.ndarray
    contact: np.ndarray
    feet: np.ndarray
    joint_vel: np.ndarray
    present_ticks: np.ndarray
    goal_ticks: np.ndarray
    q_goal: np.ndarray
    strike: np.ndarray
    swinging: np.ndarray
    in_descent: np.ndarray
    descent_phase: np.ndarray
    target_height: np.ndarray
    segment: np.ndarray
    error_ticks: np.ndarray
    foot_targets: np.ndarray
    done: np.ndarray
    fell: np.ndarray
    support_speed: np.ndarray

    def displacement_along_heading(self) -> np.ndarray:
        """Torso displacement from step 0 to the end along the initial heading (N,) [m]."""
        disp = self.torso_pos[-1, :, :2] - self.torso_pos[0, :, :2]
        return np.einsum("ni,ni->n", disp, self.heading[0])


def _heading(yaw: np.ndarray, direction: np.ndarray) -> np.ndarray:
    a = yaw + direction
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def _record(
    policy: GaitPolicy, obs: dict[str, Any], qpos: np.ndarray, info: dict[str, Any], action: Any
) -> dict[str, np.ndarray]:
    """One step's record from the observation, the torso's qpos and the gait's info."""
    task = policy.task
    priv = np.asarray(obs["privileged_state"])
    sl = privileged_slices(task)
    fq = task.idx.free_qpos_adr

    def seg(name: str) -> np.ndarray:
        s, scale = sl[name]
        return priv[..., s] / scale

    present, goal = policy.decode_ticks(np.asarray(obs["state"], np.float64), np)
    return {
        "torso_pos": qpos[..., fq : fq + 3],
        "torso_yaw": metrics.heading(qpos[..., fq + 3 : fq + 7]),
        "height": seg("height")[..., 0],
        "contact": seg("contact") > 0.5,
        "feet": seg("feet").reshape(priv.shape[:-1] + (spec.NUM_LEGS, 3)),
        "joint_vel": seg("joint_vel"),
        "present_ticks": np.asarray(present),
        "goal_ticks": np.asarray(goal),
        "q_goal": np.asarray(action),
        "strike": np.asarray(info["strike"]),
        "swinging": np.asarray(info["swinging"]),
        "in_descent": np.asarray(info["in_descent"]),
        "descent_phase": np.asarray(info["descent_phase"]),
        "target_height": np.asarray(info["target_height"]),
        "segment": np.asarray(info["segment"]),
        "error_ticks": gait_np.leg_errors(present, goal),
        "foot_targets": np.asarray(info["feet"]),
    }


def _finish(policy: GaitPolicy, steps: list[dict[str, np.ndarray]], dt: float) -> GaitRollout:
    out = {k: np.stack([s[k] for s in steps]) for k in steps[0]}
    direction = np.array([p.direction for p in policy.params])
    out["heading"] = _heading(out["torso_yaw"], direction[None, :])
    out["support_speed"] = np.array([p.support_speed() for p in policy.params])
    return GaitRollout(dt=dt, **out)


def rollout(
    env: BatchLocomotion,
    params: GaitParams | Sequence[GaitParams],
    steps: int,
    keys: jax.Array | None = None,
    oracle_delay: int | None = None,
    threshold_model: Any = None,
    detector: Any = None,
) -> GaitRollout:
    """Run the gait on every environment of a CPU batch for ``steps`` control periods.

    The environment is reset first (with ``keys`` (N, 2) if given); environments whose episode
    ends (fall, time-out, physics blow-up) are reset by the batch and their gait restarts.

    With ``oracle_delay = K`` the simulator's truth forces a strike on a leg in segment C once
    its foot has been in true contact for ``K`` periods (by adding a large error to the goal
    ticks the gait sees; the recorded ``goal_ticks`` and ``error_ticks`` stay the true ones).
    With detection otherwise off (``threshold_ticks`` very large) this collects the regulating
    errors of the first ``K`` periods of every contact at the nominal body height: the data
    :mod:`hantr_rl.thresholds` fits a detector to.

    With ``threshold_model`` (a :class:`hantr_rl.thresholds.ThresholdModel`) the strike
    thresholds of every period come from the model, evaluated in numpy on what the robot has
    (the readings, the previous readings, the commanded foottip speed and the gait's targets),
    as the runtime would; otherwise each ``GaitParams``' fixed threshold applies. With
    ``detector`` (a :class:`hantr_rl.strike_detector.StrikeDetector`) a
    :class:`hantr_rl.strike_detector.DetectorRunner` over the batch decides the strikes, the
    runtime's code on the same readings.

    Args:
        env: a :class:`envs.batch_env.BatchLocomotion` whose task has
            ``action_mode="joint_absolute"``.
        params: one :class:`GaitParams` for all environments, or a sequence of one per
            environment (e.g. different directions); ``control_period`` must equal the task's
            ``ctrl_dt``.
        steps: number of control periods ``T``.
        keys: optional PRNG keys for the reset.
        oracle_delay: force strikes this many periods after true contact (``None``: never).
        threshold_model: adaptive strike thresholds (``None``: the fixed ones).
        detector: a learned strike detector (``None``: thresholds decide).

    Returns:
        A :class:`GaitRollout` of ``(T, N, ...)`` arrays: torso position, yaw and height, true
        contacts, strikes and swing flags (ready for :func:`hantr_rl.metrics.strike_stats`),
        readings, goals and fall flags.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if threshold_model is not None and detector is not None:
        raise ValueError("give a threshold_model or a detector, not both")
    policy = GaitPolicy(env.task, params, env.num_envs)
    runner = None if detector is None else DetectorRunner(detector, (env.num_envs,))
    qpos_view = env.batch.bind("qpos")  # live view of the simulator's state, (N, nq)
    obs = env.reset(keys)
    state = policy.init_state()
    if oracle_delay is not None and oracle_delay < 0:
        raise ValueError(f"oracle_delay must be >= 0 periods, got {oracle_delay}")
    contact_sl, _ = privileged_slices(env.task)["contact"]
    speeds = np.array([p.foottip_speed for p in policy.params])
    previous = np.zeros((env.num_envs, spec.NUM_JOINTS))  # last readings: joint speed feature
    fresh = np.ones(env.num_envs, bool)  # no previous reading yet
    in_contact = np.zeros((env.num_envs, spec.NUM_LEGS), np.int64)  # periods in true contact
    records = []
    for _ in range(steps):
        qpos = np.array(qpos_view, copy=True)
        extra = None
        if oracle_delay is not None:
            contact = np.asarray(obs["privileged_state"])[:, contact_sl] > 0.5
            in_contact = np.where(contact, in_contact + 1, 0)
            force = in_contact > oracle_delay
            extra = np.repeat(force * _ORACLE_ERROR_TICKS, spec.JOINTS_PER_LEG, axis=1)
        thr = None
        present, goal = policy.decode_ticks(np.asarray(obs["state"], np.float64), np)
        if threshold_model is not None:
            feats = thresholds.leg_features(
                speeds,
                present,
                np.where(fresh[:, None], present, previous),
                env.task.config.ctrl_dt,
                np.asarray(gait.target_heights(policy.arrays, state)),
            )
            thr = threshold_model.threshold(feats)
        fired = None
        if runner is not None:
            heights = np.asarray(gait.target_heights(policy.arrays, state))
            fired = runner.step(present, goal, speeds, heights)
        action, state, info = policy.act(obs["state"], state, extra, thr, fired)
        rec = _record(policy, obs, qpos, info, action)
        res = env.step(action)
        rec["done"] = np.asarray(res.done) > 0
        rec["fell"] = np.asarray(res.metrics["fall"]) > 0
        records.append(rec)
        obs = res.obs
        previous, fresh = present, rec["done"]  # a reset episode has no previous reading
        if rec["done"].any():
            state = policy.reset_where(state, rec["done"])
            if runner is not None:
                runner.reset(rec["done"])
    return _finish(policy, records, env.task.config.ctrl_dt)


def rollout_mjx(
    env: Any,
    params: GaitParams | Sequence[GaitParams],
    steps: int,
    rng: jax.Array,
    num_envs: int = 1,
) -> GaitRollout:
    """Run the gait on ``num_envs`` :class:`envs.mjx_env.MjxLocomotion` environments.

    The whole rollout is one jitted ``lax.scan`` of the vmapped ``env.step`` and gait policy;
    there is no auto-reset (``done`` marks where an episode would have ended).

    Args:
        env: an ``MjxLocomotion`` whose task has ``action_mode="joint_absolute"``.
        params: one :class:`GaitParams`, or one per environment.
        steps: number of control periods ``T``.
        rng: PRNG key; split into the environments' reset keys.
        num_envs: batch size ``N``.

    Returns:
        A :class:`GaitRollout` as :func:`rollout` returns.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    policy = GaitPolicy(env.task, params, num_envs)
    arrays = policy.arrays

    def one_step(carry: tuple[Any, GaitState], _: Any) -> tuple[Any, dict[str, Any]]:
        env_state, gstate = carry
        action, gstate, info = jax.vmap(policy.act_one)(arrays, gstate, env_state.obs["state"])
        out = {
            "obs": env_state.obs,
            "qpos": env_state.pipeline_state.qpos,
            "info": info,
            "action": action,
        }
        env_state = jax.vmap(env.step)(env_state, action)
        out["done"] = env_state.done > 0
        out["fell"] = env_state.metrics["fall"] > 0
        return (env_state, gstate), out

    @jax.jit
    def run(keys: jax.Array) -> dict[str, Any]:
        env_state = jax.vmap(env.reset)(keys)
        gstate = jax.vmap(gait.init_state)(arrays)
        _, outs = jax.lax.scan(one_step, (env_state, gstate), None, length=steps)
        return outs

    outs = jax.tree.map(np.asarray, run(jax.random.split(rng, num_envs)))
    records = []
    for k in range(steps):
        at = jax.tree.map(lambda a, k=k: a[k], outs)
        rec = _record(policy, at["obs"], at["qpos"], at["info"], at["action"])
        rec["done"], rec["fell"] = at["done"], at["fell"]
        records.append(rec)
    return _finish(policy, records, env.task.config.ctrl_dt)


def expected_displacement(r: GaitRollout) -> np.ndarray:
    """Nominal torso travel of each environment over the rollout (N,) [m]: speed x time."""
    return r.support_speed * r.dt * (r.torso_pos.shape[0] - 1)
