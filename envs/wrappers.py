"""Training wrappers: Brax PPO over the MJX backend, rsl_rl's ``VecEnv`` over the CPU backend.

:func:`wrap_for_brax_training` is a drop-in ``wrap_env_fn`` for
``brax.training.agents.ppo.train.train``. It keeps the bookkeeping of Brax's stock wrappers
(``info['steps']``, ``info['truncation']``, ``info['episode_metrics']``, ``info['episode_done']``)
but fixes how a finished episode restarts. Brax's ``AutoResetWrapper`` restores one state cached
at the very first reset and keeps the old task ``info``: every later episode of an environment
slot would then start from the same pose with the same command, servo and read-delay draw, and with
the task's step counter (command resampling, the first-step slip guard) still running. Here a
finished environment restarts from a fresh :meth:`envs.mjx_env.MjxLocomotion.reset` whose key is
split off the environment's own RNG, so runs are reproducible from the training seed.

The wrappers are pure: state goes in, state comes out, and everything can be jitted, vmapped and
pmapped. The environment's ``sys`` attribute is swapped only while a per-environment model is
traced (the pattern of Brax's ``DomainRandomizationVmapWrapper``) and is always restored.

:class:`RslRlVecEnv` adapts the stateful :class:`envs.batch_env.BatchLocomotion` to rsl-rl-lib 5's
``VecEnv``: observation groups ``"policy"`` (the actor's ``state``) and ``"critic"`` (the
``privileged_state``), so ``obs_groups={"actor": ["policy"], "critic": ["critic"]}`` works.

    from brax.training.agents.ppo import train as ppo
    env = MjxLocomotion()
    ppo.train(env, ..., wrap_env_fn=wrap_for_brax_training,
              randomization_fn=env.domain_randomize)

    runner = OnPolicyRunner(RslRlVecEnv(BatchLocomotion(4096)), train_cfg, device="cpu")
"""

from __future__ import annotations

from envs import mjx_import  # noqa: F401  (first: brax imports mujoco.mjx; see there)

# isort: split
import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import torch
from brax.envs.base import Env, State, Wrapper
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from envs import cpu_lapack
from envs.batch_env import BatchLocomotion
from hantr_rl.config import to_dict

EPISODE_KEYS = ("steps", "truncation", "time_out", "episode_done", "episode_metrics")
"""``State.info`` entries owned by :class:`EpisodeWrapper`; a fresh reset never overwrites them."""

RandomizationFn = Callable[[Any], tuple[Any, Any]]
"""``f(sys) -> (batched sys, in_axes)``, e.g. ``functools.partial(env.domain_randomize, rng=keys)``
with ``keys`` of shape (num_envs, 2); Brax's ``ppo.train`` builds exactly this partial from its
``randomization_fn`` argument."""


# --------------------------------------------------------------------------------------------
# Brax
# --------------------------------------------------------------------------------------------


def wrap_for_brax_training(
    env: Env,
    episode_length: int | None = None,
    action_repeat: int = 1,
    randomization_fn: RandomizationFn | None = None,
) -> Wrapper:
    """Wrap one-environment ``env`` (an :class:`envs.mjx_env.MjxLocomotion`) for batched training.

    The result takes (B, 2) PRNG keys in ``reset`` and (B, A) actions in ``step``; B is fixed by
    ``randomization_fn`` when one is given. Layers, inside out: :class:`ClipActionWrapper`
    (actions clipped to [-1, 1], as :class:`RslRlVecEnv` does: a Gaussian policy samples
    beyond, and the task's reward and observation take the action as given),
    :class:`VmapModelWrapper` (per-environment models), :class:`EpisodeWrapper` (time limit,
    episode metrics), :class:`FreshResetWrapper` (restart finished environments from a fresh
    reset).

    Args:
        env: a Brax ``Env`` of one environment whose ``State.info`` holds its PRNG key under
            ``"rng"`` and whose unwrapped env has the model as ``sys``.
        episode_length: time limit in environment steps (each ``action_repeat`` control steps);
            ``None`` for the task's ``config.episode_length``.
        action_repeat: control steps per environment step, with the same action.
        randomization_fn: ``f(sys) -> (batched sys, in_axes)``; ``None`` for the nominal model.

    Returns:
        The wrapped, batched environment; pure and jit-able.
    """
    if episode_length is None:
        task = getattr(env.unwrapped, "task", None)
        if task is None:
            raise ValueError(
                "episode_length=None takes the time limit from env.task.config.episode_length, "
                f"but {type(env.unwrapped).__name__} has no task; pass episode_length explicitly"
            )
        episode_length = task.config.episode_length
    task = getattr(env.unwrapped, "task", None)
    absolute = task is not None and task.config.action_mode == "joint_absolute"
    if not absolute:
        env = ClipActionWrapper(env)
    env = VmapModelWrapper(env, randomization_fn)
    env = EpisodeWrapper(env, episode_length, action_repeat)
    return FreshResetWrapper(env)


class ClipActionWrapper(Wrapper):
    """Clip actions to [-1, 1] before the environment sees them (not for ``joint_absolute``).

    The task's ``control`` clips the servo goals, but its reward (``action_rate``) and the
    observation's ``last_action`` take the action as given: an unclipped Gaussian sample would
    make them unbounded, and differ from the CPU backend's, where :class:`RslRlVecEnv` clips.
    """

    def step(self, state: State, action: jax.Array) -> State:
        """Step with ``clip(action, -1, 1)``."""
        return self.env.step(state, jnp.clip(action, -1.0, 1.0))


@contextlib.contextmanager
def _model_swapped(env: Env, model: Any) -> Iterator[Env]:
    """Let ``env`` trace with ``model`` as its ``sys``, restoring the original afterwards."""
    original = env.sys
    env.sys = model
    try:
        yield env
    finally:
        env.sys = original


class VmapModelWrapper(Wrapper):
    """Vectorise a one-environment ``Env``, optionally with one randomised model per environment.

    On XLA:CPU a large batch runs as a ``lax.scan`` over chunks of at most
    :func:`envs.cpu_lapack.chunk_size` environments, each chunk vmapped: jaxlib 0.10 deadlocks
    in MJX's batched Cholesky factorisations once a batch is large enough to be split over the
    intra-op thread pool (64 environments hung on 2 cores; see :mod:`envs.cpu_lapack`). The
    last chunk is padded with copies of the first environments, whose results are dropped.
    Elsewhere (GPU, TPU) and for small batches the whole batch is one ``vmap``.

    Args:
        env: the environment (its ``unwrapped`` env must have ``sys``).
        randomization_fn: ``f(sys) -> (batched sys, in_axes)``, called once here on the
            environment's own ``sys``; ``None`` to vmap over the state alone.
        max_chunk: largest number of environments per vmapped call; ``None`` for
            :func:`envs.cpu_lapack.chunk_size`'s choice (no limit off XLA:CPU).
    """

    def __init__(
        self,
        env: Env,
        randomization_fn: RandomizationFn | None = None,
        max_chunk: int | None = None,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        if randomization_fn is not None and not hasattr(base, "sys"):
            raise TypeError(
                f"{type(base).__name__} has no 'sys' model; domain randomisation needs an env "
                "such as envs.mjx_env.MjxLocomotion"
            )
        if max_chunk is not None and max_chunk < 1:
            raise ValueError(f"max_chunk must be >= 1, got {max_chunk}")
        self.max_chunk = max_chunk
        self.batch_size: int | None = None
        """Number of environments the randomised models were drawn for; ``None`` without."""
        self._models: Any = None
        self._in_axes: Any = None
        if randomization_fn is not None:
            self._models, self._in_axes = randomization_fn(base.sys)
            sizes: set[int] = set()

            def note(axis: Any, leaf: Any) -> None:
                if axis == 0:
                    sizes.add(int(np.shape(leaf)[0]))

            jax.tree.map(note, self._in_axes, self._models, is_leaf=_is_none)
            if len(sizes) != 1:
                raise ValueError(
                    "randomization_fn must batch at least one model field along axis 0, all with "
                    f"the same size; got batch sizes {sorted(sizes)}"
                )
            self.batch_size = sizes.pop()

    def _check(self, batch: int) -> None:
        if self.batch_size is not None and batch != self.batch_size:
            raise ValueError(
                f"randomization_fn drew models for {self.batch_size} environments but got a batch "
                f"of {batch}; split as many keys for randomization_fn as for reset"
            )

    def chunk(self, batch: int) -> int:
        """Environments per vmapped call for a batch of ``batch`` (``batch``: one call)."""
        nv = getattr(getattr(self.env.unwrapped, "sys", None), "nv", None)
        if self.max_chunk is not None:
            return cpu_lapack.chunk_size(batch, 0, limit=self.max_chunk)
        if nv is None:  # not an MJX model: no LAPACK calls to keep inline
            return batch
        return cpu_lapack.chunk_size(batch, int(nv))

    def _map(self, one: Callable[..., State], *xs: Any) -> State:
        """``one(model, *x)`` for every environment, where each ``x`` has the batch axis first."""
        batch = int(np.shape(jax.tree.leaves(xs)[0])[0])
        if self._models is None:
            per_model, shared = None, None
        else:
            # Split the models into per-environment fields (mapped) and shared ones (closed over).
            per_model = jax.tree.map(
                lambda a, leaf: leaf if a == 0 else None,
                self._in_axes,
                self._models,
                is_leaf=_is_none,
            )
            shared = jax.tree.map(
                lambda a, leaf: None if a == 0 else leaf,
                self._in_axes,
                self._models,
                is_leaf=_is_none,
            )

        def per_env(fields: Any, *x: Any) -> State:
            if fields is None:
                return one(None, *x)
            model = jax.tree.map(
                lambda a, f, s: f if a == 0 else s, self._in_axes, fields, shared, is_leaf=_is_none
            )
            return one(model, *x)

        args = (per_model, *xs)
        chunk = self.chunk(batch)
        if chunk >= batch:
            return jax.vmap(per_env)(*args)
        n = -(-batch // chunk)
        pad = n * chunk - batch

        def split(x: jax.Array) -> jax.Array:
            if pad:
                x = jnp.concatenate([x, x[:pad]])
            # Explicit shapes, not -1: some MJX fields have a zero-sized axis.
            return x.reshape((n, chunk) + x.shape[1:])

        def body(carry: None, chunk_args: tuple[Any, ...]) -> tuple[None, State]:
            return carry, jax.vmap(per_env)(*chunk_args)

        _, out = jax.lax.scan(body, None, jax.tree.map(split, args))
        return jax.tree.map(lambda y: y.reshape((n * chunk,) + y.shape[2:])[:batch], out)

    def reset(self, rng: jax.Array) -> State:
        """Reset every environment: ``rng`` (B, 2) -> batched ``State``."""
        self._check(rng.shape[0])
        if self._models is None:
            return self._map(lambda _, key: self.env.reset(key), rng)

        def one(model: Any, key: jax.Array) -> State:
            with _model_swapped(self.env.unwrapped, model):
                return self.env.reset(key)

        return self._map(one, rng)

    def step(self, state: State, action: jax.Array) -> State:
        """Step every environment: batched ``state`` and ``action`` (B, A) -> batched ``State``."""
        self._check(action.shape[0])
        if self._models is None:
            return self._map(lambda _, s, a: self.env.step(s, a), state, action)

        def one(model: Any, s: State, a: jax.Array) -> State:
            with _model_swapped(self.env.unwrapped, model):
                return self.env.step(s, a)

        return self._map(one, state, action)


def _is_none(x: Any) -> bool:
    return x is None


class EpisodeWrapper(Wrapper):
    """Time limit and episode metrics, with the semantics of Brax's ``EpisodeWrapper``.

    Adds to ``State.info`` (all (B,) float32 unless noted):

    - ``steps``: environment steps into the episode, counted in control steps (so a multiple
      of ``action_repeat``); :class:`FreshResetWrapper` zeroes it at the step after ``done``.
    - ``truncation`` (and its alias ``time_out``, which Brax PPO's ``bootstrap_on_timeout``
      reads): 1 where the episode ended by the time limit alone.
    - ``episode_done``: ``done`` of the last step, kept because auto-reset clears ``done``.
    - ``episode_metrics``: dict of sums over the episode so far, ``sum_reward``, ``length``
      [control steps] and every entry of ``State.metrics``; they restart at the step after
      ``episode_done``, so at ``episode_done`` they hold the whole episode (what Brax's
      training logger reads).

    Unlike Brax's wrapper this one never mutates the ``info`` dict it is given, and with
    ``action_repeat > 1`` a termination in any repeat ends the step (later repeats add no reward).

    Args:
        env: a batched environment.
        episode_length: time limit [control steps], >= 1.
        action_repeat: control steps per environment step, >= 1.
    """

    def __init__(self, env: Env, episode_length: int, action_repeat: int = 1) -> None:
        super().__init__(env)
        if int(episode_length) < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        if int(action_repeat) < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        self.episode_length = int(episode_length)
        self.action_repeat = int(action_repeat)

    def reset(self, rng: jax.Array) -> State:
        """Reset, with zeroed step counter, flags and episode metrics."""
        state = self.env.reset(rng)
        zero = jnp.zeros(state.done.shape, jnp.float32)
        info = dict(state.info)
        info.update(steps=zero, truncation=zero, time_out=zero, episode_done=zero)
        info["episode_metrics"] = {
            "sum_reward": zero,
            "length": zero,
            **{k: zero for k in state.metrics},
        }
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """``action_repeat`` control steps with ``action``; sets ``done`` at the time limit."""
        book = {k: state.info[k] for k in EPISODE_KEYS}
        # The inner environment sees only its own info: nothing of ours can leak into its state.
        inner = state.replace(info={k: v for k, v in state.info.items() if k not in EPISODE_KEYS})

        def repeat(carry: tuple[State, jax.Array, jax.Array], _: None) -> tuple[Any, None]:
            s, ended, reward = carry
            s = self.env.step(s, action)
            reward = reward + (1.0 - ended) * s.reward
            return (s, jnp.maximum(ended, s.done), reward), None

        zero = jnp.zeros_like(state.reward)
        (nstate, terminated, reward), _ = jax.lax.scan(
            repeat, (inner, zero, zero), None, length=self.action_repeat
        )
        steps = book["steps"] + self.action_repeat
        at_limit = (steps >= self.episode_length).astype(jnp.float32)
        terminated = terminated.astype(jnp.float32)
        done = jnp.maximum(terminated, at_limit)
        truncation = at_limit * (1.0 - terminated)
        # Sums restart at the first step after an episode ended.
        keep = 1.0 - book["episode_done"]
        old = book["episode_metrics"]
        metrics = {
            "sum_reward": old["sum_reward"] * keep + reward,
            "length": old["length"] * keep + self.action_repeat,
        }
        for k, v in nstate.metrics.items():
            metrics[k] = old[k] * keep + v
        info = dict(nstate.info)
        info.update(
            steps=steps,
            truncation=truncation,
            time_out=truncation,
            episode_done=done,
            episode_metrics=metrics,
        )
        return nstate.replace(reward=reward, done=done, info=info)


class FreshResetWrapper(Wrapper):
    """Restart finished environments from a fresh ``reset`` (new command, pose, servo draw).

    After each step, every environment with ``done`` gets the pipeline state, observation and
    task ``info`` of ``env.reset(key)``, where ``key`` is split off that environment's
    ``info['rng']`` (so the restart is reproducible and differs per environment and episode).
    ``reward``, ``done``, ``metrics`` and the :data:`EPISODE_KEYS` bookkeeping stay those of the
    step that ended the episode. The reset is computed only when some environment is done.

    Args:
        env: a batched environment, normally an :class:`EpisodeWrapper`; its ``State.info``
            must hold each environment's PRNG key under ``"rng"``, shape (B, 2).
    """

    def step(self, state: State, action: jax.Array) -> State:
        """Step every environment, then restart the ones that are done."""
        info = dict(state.info)
        if "steps" in info:  # the step after an episode ended is the new episode's first
            info["steps"] = jnp.where(state.done > 0, 0.0, info["steps"])
        state = state.replace(info=info, done=jnp.zeros_like(state.done))
        nstate = self.env.step(state, action)
        if "rng" not in nstate.info:
            raise KeyError(
                "FreshResetWrapper derives reset keys from State.info['rng'], which "
                f"{type(self.env.unwrapped).__name__} does not provide"
            )
        keys = jax.vmap(jax.random.split)(nstate.info["rng"])  # (B, 2, 2)
        info = dict(nstate.info)
        info["rng"] = keys[:, 0]
        nstate = nstate.replace(info=info)
        reset_keys = keys[:, 1]
        done = nstate.done > 0

        def restart(s: State) -> State:
            return _select_fresh(done, self.env.reset(reset_keys), s)

        return jax.lax.cond(jnp.any(done), restart, lambda s: s, nstate)


def _select_fresh(done: jax.Array, fresh: State, old: State) -> State:
    """``old`` with pipeline state, obs and task info taken from ``fresh`` where ``done`` (B,)."""

    def pick(new: jax.Array, cur: jax.Array) -> jax.Array:
        mask = done.reshape(done.shape + (1,) * (jnp.ndim(cur) - done.ndim))
        return jnp.where(mask, new, cur).astype(jnp.result_type(cur))

    if set(fresh.info) != set(old.info):
        raise ValueError(
            "reset() and step() must return the same State.info keys for auto-reset; "
            f"only in reset: {sorted(set(fresh.info) - set(old.info))}, "
            f"only in step: {sorted(set(old.info) - set(fresh.info))}"
        )
    info = {
        k: v if k in EPISODE_KEYS else jax.tree.map(pick, fresh.info[k], v)
        for k, v in old.info.items()
    }
    return old.replace(
        pipeline_state=jax.tree.map(pick, fresh.pipeline_state, old.pipeline_state),
        obs=jax.tree.map(pick, fresh.obs, old.obs),
        info=info,
    )


# --------------------------------------------------------------------------------------------
# rsl_rl
# --------------------------------------------------------------------------------------------


def _to_torch(a: np.ndarray) -> torch.Tensor:
    """A CPU tensor sharing ``a``'s memory where numpy allows it (writable, contiguous)."""
    a = np.ascontiguousarray(a)
    if not a.flags.writeable:  # e.g. a zero-copy view of a jax buffer: torch needs its own
        a = a.copy()
    return torch.from_numpy(a)


class RslRlVecEnv(VecEnv):
    """rsl-rl-lib 5's ``VecEnv`` over the CPU backend :class:`envs.batch_env.BatchLocomotion`.

    Observations are a ``TensorDict`` with batch size (N,): ``"policy"`` (N, state) the actor's
    observation, ``"critic"`` (N, privileged) the critic's. Everything is float32 on the CPU
    (``device = "cpu"``); a runner on another device moves what it needs. Arrays the backend
    returns writable are shared with the tensors, not copied.

    Args:
        env: the backend; it is reset here unless it already has observations.
    """

    def __init__(self, env: BatchLocomotion) -> None:
        if not isinstance(env, BatchLocomotion):
            raise TypeError(
                f"RslRlVecEnv wraps an envs.batch_env.BatchLocomotion, got {type(env).__name__}"
            )
        self.env = env
        """The wrapped backend."""
        self.num_envs = env.num_envs
        self.num_actions = env.task.action_size
        self.max_episode_length = env.episode_length
        self.device = "cpu"
        self.cfg = to_dict(env.task.config)
        """The task configuration as a plain dict (rsl_rl's loggers store it)."""
        if not env.obs:
            env.reset()

    @property
    def unwrapped(self) -> RslRlVecEnv:
        """This environment: rsl_rl's RND extension reads ``env.unwrapped.step_dt``."""
        return self

    @property
    def step_dt(self) -> float:
        """Control period [s]."""
        return self.env.task.config.ctrl_dt

    @property
    def episode_length_buf(self) -> torch.Tensor:
        """(N,) int64 control steps into each episode: the backend's counter itself, not a copy.

        Assigning (rsl_rl's ``init_at_random_ep_len``) writes into the backend, which then times
        out each environment when its counter reaches ``max_episode_length``.
        """
        return torch.from_numpy(self.env.steps)

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor | np.ndarray) -> None:
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
        value = np.asarray(value)
        if value.shape not in ((), (self.num_envs,)):
            raise ValueError(
                f"episode_length_buf must have shape ({self.num_envs},), got {value.shape}"
            )
        np.copyto(self.env.steps, value, casting="unsafe")

    def _observations(self, obs: dict[str, np.ndarray]) -> TensorDict:
        return TensorDict(
            {"policy": _to_torch(obs["state"]), "critic": _to_torch(obs["privileged_state"])},
            batch_size=[self.num_envs],
            device=self.device,
        )

    def get_observations(self) -> TensorDict:
        """The current observations: ``"policy"`` (N, state) and ``"critic"`` (N, privileged)."""
        return self._observations(self.env.obs)

    def reset(self) -> TensorDict:
        """Start new episodes in every environment; returns the first observations."""
        return self._observations(self.env.reset())

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """One control step of every environment; finished ones restart automatically.

        Args:
            actions: (N, A) actions, clipped to [-1, 1] (a Gaussian policy samples beyond).

        Returns:
            ``(obs, rewards, dones, extras)``: the observations after the step (the first of
            the new episode where one ended), (N,) float32 rewards, (N,) float32 dones (1 where
            the episode ended by termination or time limit) and ``extras`` with
            ``"time_outs"`` (N,) float32, 1 where it ended by the time limit alone, and
            ``"log"``: ``"/diagnostics/nan_resets"`` (environments reset because the physics
            blew up, since the backend was built), on the ``mixed`` terrain
            ``"/curriculum/<kind>_level"`` and ``"/curriculum/<kind>_speed_error"``
            (:meth:`envs.batch_env.BatchLocomotion.curriculum_stats`) and, when an
            episode ended at this step, the
            mean over those episodes of ``"/episode/return"`` (sum of rewards),
            ``"/episode/length"`` [control steps], ``"/episode/time_out"`` (fraction that
            timed out) and ``"/episode/<metric>"`` (per-step mean of every backend metric).
        """
        if tuple(actions.shape) != (self.num_envs, self.num_actions):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, {self.num_actions}), "
                f"got {tuple(actions.shape)}"
            )
        # Out of place: rsl_rl keeps the sampled actions for the update and must see them intact.
        clipped = torch.clamp(actions.detach().to("cpu", torch.float32), -1.0, 1.0)
        res = self.env.step(clipped.numpy())
        log: dict[str, float] = {"/diagnostics/nan_resets": float(self.env.nan_resets)}
        for name, value in self.env.curriculum_stats().items():
            log[f"/curriculum/{name}"] = value
        ended = res.done > 0
        if ended.any():
            length = res.episode["length"][ended]
            log["/episode/return"] = float(np.mean(res.episode["return"][ended]))
            log["/episode/length"] = float(np.mean(length))
            log["/episode/time_out"] = float(np.mean(res.truncated[ended]))
            for k, v in res.episode.items():
                if k not in ("return", "length"):
                    log[f"/episode/{k}"] = float(np.mean(v[ended] / length))
        extras = {"time_outs": _to_torch(res.truncated), "log": log}
        return (
            self._observations(res.obs),
            _to_torch(res.reward.astype(np.float32, copy=False)),
            _to_torch(res.done),
            extras,
        )
