"""The MJX backend: the locomotion task around ``mjx.step``, pure JAX (jit, vmap, grad).

:class:`MjxLocomotion` is a Brax ``Env``: ``reset(rng) -> State`` and ``step(state, action) ->
State`` are pure functions of one environment; the caller jits and vmaps them (or uses
:func:`envs.wrappers.wrap_for_brax_training`). ``sys`` is the ``mjx.Model`` and
:meth:`MjxLocomotion.domain_randomize` is a pure ``f(model, rng) -> (model, in_axes)`` in the
MuJoCo Playground style.

On this project's 2-core CPU MJX is slow (see docs/benchmarks.md); it is the backend for
accelerators and for differentiable work. The CPU backend is :mod:`envs.batch_env`.
"""

from __future__ import annotations

from envs.mjx_import import mjx  # first: brax imports mujoco.mjx too (see there)

# isort: split
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from envs.locomotion import Locomotion, LocomotionConfig


class MjxLocomotion(Env):
    """HAntR locomotion on MJX.

    Args:
        config: task configuration; ``None`` for :func:`envs.locomotion.default_config`.
        task: an existing :class:`envs.locomotion.Locomotion` to share (overrides ``config``).
        **model_options: extra MJCF options, see :class:`envs.hantr_model.ModelOptions`.
    """

    def __init__(
        self,
        config: LocomotionConfig | None = None,
        task: Locomotion | None = None,
        **model_options: Any,
    ) -> None:
        self.task = task if task is not None else Locomotion(config, **model_options)
        if self.task.mixed is not None:
            raise ValueError(
                "terrain='mixed' (the terrain curriculum) runs on the CPU backend: it switches a "
                "simulation's ground by its collision bits, which MJX fixes when the model is "
                "put on the device; train with backend=cpu, or give MJX one terrain"
            )
        self.sys = mjx.put_model(self.task.mj_model)
        idx = self.task.idx
        self._qadr = jnp.asarray(idx.qpos_adr)
        self._dadr = jnp.asarray(idx.dof_adr)
        self._act = jnp.asarray(idx.actuator_id)
        self._feet = jnp.asarray(idx.foot_site_id)

    # Brax Env interface -----------------------------------------------------------------
    @property
    def observation_size(self) -> dict[str, tuple[int]]:
        """Sizes of the observation dict's entries."""
        return {k: (v,) for k, v in self.task.observation_size().items()}

    @property
    def action_size(self) -> int:
        """Size of the action vector."""
        return self.task.action_size

    @property
    def backend(self) -> str:
        """The physics backend's name."""
        return "mjx"

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return self.task.config.ctrl_dt

    def reset(self, rng: jax.Array) -> State:
        """A new episode (pure): randomised command, pose noise, servo and read-delay draw."""
        info, qpos, qvel = self.task.reset(rng)
        data = mjx.make_data(self.sys)
        data = data.replace(qpos=qpos, qvel=qvel)
        data = mjx.forward(self.sys, data)
        info["feet_prev"] = data.site_xpos[self._feet]
        phys = self._phys(data, qpos[self._qadr], jnp.zeros(()))
        obs, info, metrics = self.task.first_observation(info, phys)
        zero = jnp.zeros(())
        return State(data, obs, zero, zero, metrics, info)

    def _phys(
        self, data: mjx.Data, read_q: jax.Array, torque_sq: jax.Array
    ) -> dict[str, jax.Array]:
        return {
            "qpos": data.qpos,
            "qvel": data.qvel,
            "sensordata": data.sensordata,
            "feet": data.site_xpos[self._feet],
            "read_q": read_q,
            "torque_sq": torque_sq,
        }

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (pure): ``n_substeps`` servo-law evaluations and ``mjx.step`` calls."""
        task = self.task
        info = state.info
        goal = task.control(info, action)
        n = task.n_substeps

        weights = task.read_weights(info)  # (n + 1, 24): the bus reading between steps

        def substep(carry, k):
            data, read_q, tsq = carry
            q = data.qpos[self._qadr]
            tau = task.servo(info, task.substep_goal(info, goal, k), q, data.qvel[self._dadr])
            data = data.replace(ctrl=data.ctrl.at[self._act].set(tau))
            data = mjx.step(self.sys, data)
            read_q = read_q + weights[k + 1] * data.qpos[self._qadr]
            return (data, read_q, tsq + jnp.sum(tau * tau)), None

        start = state.pipeline_state
        init = (start, weights[0] * start.qpos[self._qadr], jnp.zeros(()))
        (data, read_q, tsq), _ = jax.lax.scan(substep, init, jnp.arange(n))
        phys = self._phys(data, read_q, tsq / n)
        obs, reward, done, metrics, info = task.observe(info, action, goal, phys)
        return state.replace(
            pipeline_state=data, obs=obs, reward=reward, done=done, metrics=metrics, info=info
        )

    # Domain randomisation -----------------------------------------------------------------
    def domain_randomize(self, model: mjx.Model, rng: jax.Array) -> tuple[mjx.Model, Any]:
        """Per-environment model variants (pure): ``rng`` (B, 2) -> batched model and in_axes.

        Randomises foottip friction, link masses and inertias, torso payload and Tibia
        lengths, as drawn by :meth:`envs.locomotion.Locomotion.sample_randomization`; each
        environment slot keeps its model for the whole run (Brax's convention, also the CPU
        backend's), while the servo and read-delay draws are made anew at every episode's reset.
        """
        task = self.task
        nominal = {k: getattr(model, k) for k in task.model_fields()}

        def one(key):
            sample = task.sample_randomization(key)
            return task.randomize_fields(nominal, sample, jnp)

        fields = jax.vmap(one)(rng)
        in_axes = jax.tree.map(lambda _: None, model)
        in_axes = in_axes.tree_replace({k: 0 for k in fields})
        return model.tree_replace(fields), in_axes
