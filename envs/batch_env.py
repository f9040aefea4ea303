"""The CPU backend: the locomotion task around MuJoCo's thread-pooled batch stepper.

``mujoco.batch.Batch`` steps ``num_envs`` simulations of one model in C on a thread pool; this is
the fast way to simulate on a CPU (docs/benchmarks.md compares it with MJX). The task logic is
the same as the MJX backend's: :class:`envs.locomotion.Locomotion`'s pure JAX functions, jitted
and vmapped over the batch, with the AX-12A torque law evaluated in numpy before every substep.

The simulator is stateful, so this backend is a stateful vectorised environment (the interface
rsl_rl's ``VecEnv`` and the benchmark use): :meth:`BatchLocomotion.reset` and
:meth:`BatchLocomotion.step` act on all environments at once and reset finished ones
automatically. Each environment slot keeps its randomised model for the run; servo and read-delay
draws are made anew at every reset. On the ``mixed`` terrain each slot keeps one kind of ground
and moves between its levels by :mod:`envs.curriculum`'s rule, applied as episodes end (the new
level's model fields written before the next episode starts). A physics blow-up (non-finite
state, or MuJoCo's own error) ends that environment's episode, is counted in
:attr:`BatchLocomotion.nan_resets`, and never reaches the observations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import mujoco
import mujoco.batch
import numpy as np

from envs import terrain
from envs.locomotion import Locomotion, LocomotionConfig
from hantr_rl import contract as sim2real

_BAD_STATE_WARNINGS = np.array(
    [
        mujoco.mjtWarning.mjWARN_BADQPOS.value,
        mujoco.mjtWarning.mjWARN_BADQVEL.value,
        mujoco.mjtWarning.mjWARN_BADQACC.value,
    ]
)


@dataclass
class StepResult:
    """One vectorised step; arrays have the batch as their leading axis.

    Attributes:
        obs: observation dict (``state``, ``privileged_state``) after the step; for environments
            that were reset, the first observation of the new episode.
        reward: (N,) reward of the step.
        done: (N,) 1.0 where the episode ended at this step (termination or time-out).
        truncated: (N,) 1.0 where it ended by the time limit alone.
        metrics: per-environment metrics of the step, (N,) each.
        episode: per-environment sums over the episodes that ended at this step
            (``return``, ``length`` and every metric), meaningful where ``done``.
    """

    obs: dict[str, np.ndarray]
    reward: np.ndarray
    done: np.ndarray
    truncated: np.ndarray
    metrics: dict[str, np.ndarray]
    episode: dict[str, np.ndarray]


class BatchLocomotion:
    """``num_envs`` HAntR locomotion environments on ``mujoco.batch``.

    Args:
        num_envs: number of environments.
        config: task configuration; ``None`` for the default.
        task: an existing task to share (overrides ``config``).
        nthread: threads of the batch stepper (0: all CPUs).
        seed: seed of the environments' randomness.
        **model_options: extra MJCF options, see :class:`envs.hantr_model.ModelOptions`.
    """

    def __init__(
        self,
        num_envs: int,
        config: LocomotionConfig | None = None,
        task: Locomotion | None = None,
        nthread: int = 0,
        seed: int = 0,
        **model_options: Any,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.task = task if task is not None else Locomotion(config, **model_options)
        self.num_envs = num_envs
        task = self.task
        m = task.mj_model
        self.batch = mujoco.batch.Batch(m, num_envs, nthread=nthread)
        b = self.batch
        self._qpos, self._qvel, self._ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
        self._sensordata, self._site_xpos = b.bind("sensordata"), b.bind("site_xpos")
        idx = task.idx
        self._qadr, self._dadr, self._act = idx.qpos_adr, idx.dof_adr, idx.actuator_id
        self._feet = idx.foot_site_id
        self._reset_fn = jax.jit(jax.vmap(task.reset))
        self._control_fn = jax.jit(jax.vmap(task.control))
        self._observe_fn = jax.jit(jax.vmap(task.observe))
        self._first_fn = jax.jit(jax.vmap(task.first_observation))
        self._rng = jax.random.PRNGKey(seed)
        self.nan_resets = 0
        """Environments reset because their physics blew up, since construction."""
        self.episode_length = task.config.episode_length
        self._randomize_models()
        self.terrain_kind = np.zeros(num_envs, np.int64)
        """(N,) each slot's kind of ground, an index into :data:`envs.terrain.KINDS`."""
        self.terrain_level = np.zeros(num_envs, np.int64)
        """(N,) each slot's curriculum level (``mixed``; 0 on the other terrains)."""
        self._last_error = np.full(num_envs, np.nan)  # of each slot's last finished episode
        if task.mixed is not None:
            # Kinds and first levels from the seed: a resumed run rebuilds the same slots.
            rng = np.random.default_rng(seed)
            curriculum = task.config.curriculum
            self.terrain_kind = curriculum.assign_kinds(num_envs, rng)
            self.terrain_level = curriculum.start_levels(num_envs, rng)
            self._terrain_fields = {k: self.batch.expand(k) for k in task.mixed.fields}
            self._apply_terrain(np.arange(num_envs))
        self.info: dict[str, Any] = {}
        self.obs: dict[str, np.ndarray] = {}
        self.steps = np.zeros(num_envs, np.int64)
        self._episode: dict[str, np.ndarray] = {}

    def _split(self, n: int) -> jax.Array:
        self._rng, key = jax.random.split(self._rng)
        return jax.random.split(key, n)

    def _randomize_models(self) -> None:
        task = self.task
        if not task.config.randomization.enabled:
            return
        nominal = task.model_fields(np)
        samples = jax.vmap(task.sample_randomization)(self._split(self.num_envs))
        samples = jax.tree.map(np.asarray, samples)
        names = list(nominal)
        live = {k: self.batch.expand(k) for k in names}
        for i in range(self.num_envs):
            sample = {k: v[i] for k, v in samples.items()}
            fields = task.randomize_fields(nominal, sample, np)
            for k in names:
                live[k][i] = fields[k]
        self.batch.set_const()

    def _apply_terrain(self, ids: np.ndarray) -> None:
        """Give the slots ``ids`` the ground of their kind and level.

        Only world geoms change, which no constant of ``mj_setConst`` depends on (it reads the
        bodies' and joints' configuration at ``qpos0``), so no ``set_const`` follows.
        """
        mixed = self.task.mixed
        rows = np.ix_(ids, mixed.geom_ids)
        for name, live in self._terrain_fields.items():
            live[rows] = mixed.fields[name][self.terrain_kind[ids], self.terrain_level[ids]]

    def _terrain_params(self) -> np.ndarray:
        """(N, 3) each slot's ground, :data:`envs.terrain.PARAMS`."""
        if self.task.mixed is None:
            return np.broadcast_to(self.task.terrain_params, (self.num_envs, 3))
        return self.task.mixed.params[self.terrain_kind, self.terrain_level]

    def _advance_curriculum(self, ids: np.ndarray, timed_out: np.ndarray) -> None:
        """Move the slots ``ids``, whose episodes just ended, by the curriculum's rule."""
        curriculum = self.task.config.curriculum
        length = np.maximum(self._episode["length"][ids], 1.0)
        error = self._episode["speed_error"][ids] / length
        redraw = np.asarray(
            jax.random.randint(self._split(1)[0], (len(ids),), 0, curriculum.levels)
        )
        self.terrain_level[ids] = curriculum.next_levels(
            self.terrain_level[ids], timed_out, error, redraw
        )
        self._last_error[ids] = error
        self._apply_terrain(ids)

    def curriculum_stats(self) -> dict[str, float]:
        """The curriculum per kind of ground (``mixed``; else empty).

        ``<kind>_level``: the mean level of its slots; ``<kind>_speed_error``: the mean over its
        slots of their last finished episode's mean speed error [m/s] (once one has finished).
        """
        if self.task.mixed is None:
            return {}
        out = {}
        for k, kind in enumerate(terrain.KINDS):
            slots = self.terrain_kind == k
            if not slots.any():
                continue
            out[f"{kind}_level"] = float(np.mean(self.terrain_level[slots]))
            errors = self._last_error[slots]
            if np.isfinite(errors).any():
                out[f"{kind}_speed_error"] = float(np.nanmean(errors))
        return out

    # ------------------------------------------------------------------------------------
    _PHYSICS_STATE = ("time", "qpos", "qvel", "act", "qacc_warmstart", "ctrl")
    """MjData state the checkpoint keeps: everything ``step`` integrates or warm-starts from."""

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly from here (numpy arrays, picklable).

        The per-slot randomised models are not included: they are drawn from ``seed`` at
        construction, so a backend built with the same arguments has them already.
        """
        if not self.info:
            raise RuntimeError("call reset() before state_dict()")
        return {
            "physics": {k: self.batch.bind(k).copy() for k in self._PHYSICS_STATE},
            "info": jax.tree.map(np.array, self.info),
            "obs": {k: v.copy() for k, v in self.obs.items()},
            "steps": self.steps.copy(),
            "episode": {k: v.copy() for k, v in self._episode.items()},
            "rng": np.asarray(self._rng),
            "nan_resets": self.nan_resets,
            "terrain_level": self.terrain_level.copy(),
            "last_error": self._last_error.copy(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` of a backend built with the same arguments."""
        phys = state["physics"]
        if phys["qpos"].shape != self._qpos.shape:
            raise ValueError(
                f"state has {phys['qpos'].shape[0]} environments, this backend {self.num_envs}"
            )
        for k in self._PHYSICS_STATE:
            self.batch.bind(k)[...] = phys[k]
        self.info = jax.tree.map(np.array, state["info"])
        self.obs = {k: np.array(v) for k, v in state["obs"].items()}
        self.steps[...] = state["steps"]
        self._episode = {k: np.array(v) for k, v in state["episode"].items()}
        self._rng = jax.numpy.asarray(state["rng"])
        self.nan_resets = int(state["nan_resets"])
        if self.task.mixed is not None:
            self.terrain_level[...] = state["terrain_level"]
            self._last_error[...] = state["last_error"]
            self._apply_terrain(np.arange(self.num_envs))

    def reset(self, keys: jax.Array | None = None) -> dict[str, np.ndarray]:
        """Reset every environment; returns the first observations.

        Args:
            keys: optional (N, 2) PRNG keys, one per environment, e.g. to start exactly as a
                vmapped :meth:`envs.mjx_env.MjxLocomotion.reset` with the same keys does.
        """
        self._reset_ids(np.arange(self.num_envs), keys)
        return self.obs

    def _reset_ids(self, ids: np.ndarray, keys: jax.Array | None = None) -> None:
        """Start new episodes in the environments ``ids`` (all state, task info, observation)."""
        if ids.size == 0:
            return
        keys = self._split(self.num_envs) if keys is None else keys
        info, qpos, qvel = self._reset_fn(keys, self._terrain_params())
        info = jax.tree.map(np.asarray, info)
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._qpos[ids] = np.asarray(qpos)[ids]
        self._qvel[ids] = np.asarray(qvel)[ids]
        self._ctrl[ids] = 0.0
        self.batch.forward(ids)
        info["feet_prev"] = self._site_xpos[:, self._feet].copy()
        phys = self._phys(self._qpos[:, self._qadr].copy(), np.zeros(self.num_envs))
        obs, info, _ = self._first_fn(info, phys)
        info = jax.tree.map(np.asarray, info)
        obs = {k: np.asarray(v) for k, v in obs.items()}
        if not self.info:
            self.info, self.obs = info, obs
        else:
            self.info = jax.tree.map(lambda new, old: _select_rows(ids, new, old), info, self.info)
            self.obs = {k: _select_rows(ids, obs[k], self.obs[k]) for k in obs}
        self.steps[ids] = 0
        for k in self._episode:
            self._episode[k][ids] = 0.0

    def _phys(self, read_q: np.ndarray, torque_sq: np.ndarray) -> dict[str, np.ndarray]:
        return {
            "qpos": self._qpos.copy(),
            "qvel": self._qvel.copy(),
            "sensordata": self._sensordata.copy(),
            "feet": self._site_xpos[:, self._feet].copy(),
            "read_q": read_q,
            "torque_sq": torque_sq,
        }

    def step(self, action: np.ndarray) -> StepResult:
        """Advance every environment by one control step and auto-reset finished ones.

        Args:
            action: (N, A) actions in [-1, 1].
        """
        if not self.info:
            raise RuntimeError("call reset() before step()")
        task = self.task
        action = np.asarray(action, np.float32)
        if action.shape != (self.num_envs, task.action_size):
            raise ValueError(
                f"action must have shape ({self.num_envs}, {task.action_size}), got {action.shape}"
            )
        info = self.info
        goal = np.asarray(self._control_fn(info, action), np.float64)
        servo_info = {
            "servo_gain": info["servo_gain"],
            "servo_torque": info["servo_torque"],
            "supply_voltage": np.asarray(info["supply_voltage"])[:, None],
        }
        previous = {"goal": np.asarray(info["goal"], np.float64)}
        weights = task.read_weights(info, xp=np)  # (n + 1, N, 24): the bus reading
        read_q = weights[0] * self._qpos[:, self._qadr]
        tsq = np.zeros(self.num_envs)
        failed = np.zeros(self.num_envs, bool)
        warnings_before = self.batch.warning[:, _BAD_STATE_WARNINGS, 1].sum(axis=1)
        for k in range(task.n_substeps):
            q = self._qpos[:, self._qadr]
            qd = self._qvel[:, self._dadr]
            tau = task.servo(servo_info, task.substep_goal(previous, goal, k, xp=np), q, qd, xp=np)
            tsq += np.sum(tau * tau, axis=-1)
            self._ctrl[:, self._act] = tau
            try:
                self.batch.step()
            except mujoco.batch.SimulationError as e:
                failed[e.ids] = True
            read_q += weights[k + 1] * self._qpos[:, self._qadr]
        # MuJoCo resets a simulation whose state became non-finite (with a warning) instead of
        # raising: count those as blow-ups too, or they would silently teleport the robot.
        failed |= self.batch.warning[:, _BAD_STATE_WARNINGS, 1].sum(axis=1) > warnings_before
        phys = self._phys(read_q, tsq / task.n_substeps)
        if failed.any():  # MuJoCo kept these at their pre-step state; treat them as blown up
            phys["qpos"][failed] = np.nan
        obs, reward, done, metrics, new_info = self._observe_fn(info, action, goal, phys)
        self.info = jax.tree.map(np.asarray, new_info)
        obs = {k: np.asarray(v) for k, v in obs.items()}
        reward, done = np.asarray(reward), np.asarray(done).copy()
        metrics = {k: np.asarray(v) for k, v in metrics.items()}
        self.nan_resets += int(np.sum(metrics["nan"] > 0))
        self.steps += 1
        truncated = (self.steps >= self.episode_length) & (done == 0)
        done = np.where(truncated, 1.0, done).astype(np.float32)

        if not self._episode:
            self._episode = {k: np.zeros(self.num_envs) for k in ["return", "length", *metrics]}
        self._episode["return"] += reward
        self._episode["length"] += 1
        for k, v in metrics.items():
            self._episode[k] += v
        episode = {k: v.copy() for k, v in self._episode.items()}
        self.obs = obs
        ids = np.flatnonzero(done)
        if self.task.mixed is not None and ids.size:
            self._advance_curriculum(ids, truncated[ids])
        self._reset_ids(ids)
        return StepResult(
            obs=self.obs,
            reward=reward,
            done=done,
            truncated=truncated.astype(np.float32),
            metrics=metrics,
            episode=episode,
        )

    def set_command(self, command: np.ndarray) -> dict[str, np.ndarray]:
        """Give the environments the velocity command ``command`` for the next step.

        The task resamples commands every ``command.resample_time`` and at every reset; an
        evaluation that holds a command calls this after each step. It writes the command into
        the task state and into the current observations' ``command`` segment (both groups:
        the privileged state starts with the actor's), encoded by the contract as
        :meth:`Locomotion.observe` encodes it.

        Args:
            command: (3,) or (N, 3) commands (vx, vy, yaw rate) in the torso frame
                [m/s, m/s, rad/s].

        Returns:
            The updated observations.
        """
        if not self.info:
            raise RuntimeError("call reset() before set_command()")
        cmd = np.broadcast_to(np.asarray(command, np.float64), (self.num_envs, 3))
        self.info["command"] = cmd.astype(self.info["command"].dtype)
        contract = self.task.contract
        where, _ = contract.slices["command"]
        encoded = sim2real.encode_segment(
            np, contract, "command", sim2real.ObservationInputs(command=cmd)
        )
        for key in ("state", "privileged_state"):
            obs = np.array(self.obs[key], copy=True)
            obs[:, where] = encoded
            self.obs[key] = obs
        return self.obs


def _select_rows(ids: np.ndarray, new: np.ndarray, old: np.ndarray) -> np.ndarray:
    out = np.array(old, copy=True)
    out[ids] = new[ids]
    return out
