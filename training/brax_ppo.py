"""Brax PPO (``brax.training.agents.ppo.train``) on the MJX backend.

The environment is :class:`envs.mjx_env.MjxLocomotion`, wrapped by Brax through
``wrap_env_fn=envs.wrappers.wrap_for_brax_training`` (plus a numpy host callback,
:class:`EpisodeTap`, that collects the finished training episodes' sums) with per-environment
models from ``randomization_fn=env.domain_randomize``. Brax runs the training epoch under
``jax.pmap`` over the local devices (``brax.max_devices_per_host`` caps them), so the same code
uses one CPU, several forced host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=N``) or accelerators.

The actor is Brax's ``PolicyModuleWithStd`` (``distribution_type="normal"``): an MLP whose output
is the action mean, with a state-independent learned standard deviation, the same structure as
rsl_rl's actor, so both export to the same bundle. The actor reads ``obs["state"]``, the critic
``obs["privileged_state"]``.

One iteration is one Brax training step (``brax.batch_size * brax.num_minibatches`` unrolls of
``brax.unroll_length``). After every iteration ``checkpoints/params_<k>.npz`` holds
``(normalizer, policy, value)`` parameters: arrays and a JSON tree, read without pickle
(:mod:`training.checkpoints`). Brax's ``train`` keeps its optimizer moments, key and
environment states internal, so ``--resume`` here warm-starts from the latest parameters
(same network and normaliser, continued iteration count, seed ``seed + k`` for the rollouts, the
same randomised environment models as the first run), which is not bit-identical to an
uninterrupted run; the rsl_rl path resumes exactly. The models are constants of the compiled
programs, so keeping them lets a resume load the first run's programs from JAX's persistent
compilation cache instead of compiling them again.

On XLA:CPU, :class:`envs.wrappers.VmapModelWrapper` steps large batches of environments in
chunks (a ``lax.scan`` of vmaps): jaxlib 0.10 deadlocks in MJX's batched Cholesky calls once a
batch is split over the CPU thread pool (Brax PPO at 64 environments on one device hung on 2
cores; :mod:`envs.cpu_lapack`). Forced host devices each see ``num_envs / devices``.

Non-finite physics: :meth:`envs.locomotion.Locomotion.observe` ends the episode of an environment
whose state is not finite (``done``, zero reward and observations, metric ``nan``), and
:class:`envs.wrappers.FreshResetWrapper` restarts it from a fresh reset, so a blow-up never
reaches the policy update; the per-iteration count of such episodes is logged as
``Diagnostics/nan_episodes``.
"""

from __future__ import annotations

from envs import mjx_import  # noqa: F401  (first: brax imports mujoco.mjx; see there)

# isort: split
import contextlib
import functools
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import numpy as np
from brax.envs.base import Env, State, Wrapper

from training.checkpoints import load_brax_params, save_brax_params
from training.config import TrainConfig
from training.progress import Progress, quiet_stdout, summary_writer
from training.rundir import CHECKPOINT_DIR, latest_checkpoint

_PMAP_AXIS = "i"
"""``brax.training.agents.ppo.train._PMAP_AXIS_NAME``."""
ACTOR_OBS_KEY = "state"
CRITIC_OBS_KEY = "privileged_state"


def _device_put_replicated(x: Any, devices: list[Any]) -> Any:
    """``jax.device_put_replicated`` (removed in jax 0.10, still called by brax 0.14).

    The drop-in replacement of JAX's pmap migration guide: stack ``len(devices)`` copies along
    a new leading axis and shard that axis over ``devices``.
    """
    # The mesh axis carries Brax's pmap axis name: arrays then have exactly the sharding of
    # the training epoch's outputs, and the epoch compiles once instead of twice.
    mesh = jax.sharding.Mesh(np.array(devices), (_PMAP_AXIS,))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(_PMAP_AXIS))

    def put(leaf: Any) -> jax.Array:
        leaf = jax.numpy.asarray(leaf)
        return jax.device_put(jax.numpy.stack([leaf] * len(devices)), sharding)

    return jax.tree.map(put, x)


@contextlib.contextmanager
def _jax_compat() -> Iterator[None]:
    """Give ``jax`` back the one function brax 0.14 needs, only while Brax trains."""
    missing = not hasattr(jax, "device_put_replicated")  # jax's module __getattr__ raises
    if missing:
        jax.device_put_replicated = _device_put_replicated
    try:
        yield
    finally:
        if missing:
            del jax.device_put_replicated


def _activation(name: str) -> Callable[[jax.Array], jax.Array]:
    return {"elu": jax.nn.elu, "tanh": jax.numpy.tanh, "relu": jax.nn.relu}[name]


def network_factory(cfg: TrainConfig) -> Callable[..., Any]:
    """Brax's ``make_ppo_networks`` bound to the run's network shapes."""
    from brax.training.agents.ppo import networks as ppo_networks

    p = cfg.policy
    return functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(p.actor_hidden),
        value_hidden_layer_sizes=tuple(p.critic_hidden),
        activation=_activation(p.activation),
        policy_obs_key=ACTOR_OBS_KEY,
        value_obs_key=CRITIC_OBS_KEY,
        distribution_type="normal",
        noise_std_type="scalar",
        init_noise_std=p.init_noise_std,
    )


def save_params(path: str | Path, params: Any, iteration: int) -> None:
    """Write ``(normalizer, policy, value)`` and the completed iterations as a safe ``.npz``.

    See :func:`training.checkpoints.save_brax_params`: arrays and a JSON tree, no
    pickle, so :func:`load_params` runs no code from the file.
    """
    save_brax_params(path, params, iteration)


def load_params(path: str | Path) -> tuple[int, Any]:
    """``(completed iterations, (normalizer, policy, value))`` of :func:`save_params`.

    Raises:
        CheckpointError: an earlier version's pickled ``params_<k>.pkl`` (the message says how
            to upgrade a trusted one), or not such a file.
    """
    return load_brax_params(path)


class EpisodeTap:
    """Host-side sums over the training episodes that end, fed by ``jax.debug.callback``.

    Used instead of Brax's ``log_training_metrics`` path, whose host callback calls
    ``jax.numpy``; this one is numpy only. (The 64-environment CPU hang once blamed on that
    callback was jaxlib's batched LAPACK deadlocking in MJX, with or without any callback; see
    :mod:`envs.cpu_lapack`.) It sees every environment step of the training unrolls, so
    :meth:`pop` gives per-iteration means over exactly the episodes that ended in that iteration
    (sums over each episode: ``sum_reward``, ``length`` and every task metric). A program with
    a host callback is never written to JAX's persistent compilation cache, so with
    ``brax.episode_stats`` the training epoch compiles anew in every process.
    """

    def __init__(self) -> None:
        self._sums: dict[str, float] = {}
        self._count = 0

    def __call__(self, episode_metrics: dict[str, Any], episode_done: Any) -> None:
        """Add the episodes with ``episode_done`` (B,) of one batched step."""
        done = np.asarray(episode_done) > 0
        n = int(done.sum())
        if n == 0:
            return
        self._count += n
        for k, v in episode_metrics.items():
            self._sums[k] = self._sums.get(k, 0.0) + float(np.asarray(v)[done].sum())

    def pop(self) -> dict[str, float]:
        """Means over the episodes since the last call, plus ``count``; ``{}`` if none ended."""
        if self._count == 0:
            return {}
        out = {k: v / self._count for k, v in self._sums.items()}
        out["count"] = float(self._count)
        self._sums, self._count = {}, 0
        return out


class _TapWrapper(Wrapper):
    """A batched env whose every step hands its episode book to an :class:`EpisodeTap`."""

    def __init__(self, env: Any, tap: EpisodeTap) -> None:
        super().__init__(env)
        self._tap = tap

    def step(self, state: Any, action: jax.Array) -> Any:
        """Step the wrapped env and report the episodes that ended."""
        state = self.env.step(state, action)
        jax.debug.callback(self._tap, state.info["episode_metrics"], state.info["episode_done"])
        return state


class _NoEvalEnv(Env):
    """The evaluation environment handed to Brax, which never evaluates here (``run_evals=False``).

    ``brax.training.agents.ppo.train`` builds its ``Evaluator`` even without evaluations, and
    the evaluator compiles and runs its environment's batched ``reset`` at once. With the task
    itself as that environment this was one more MJX reset program (for ``num_eval_envs``, 128 by
    default, models and all), never used: 5 to 7 s of tracing and 44 to 65 s of compiling in
    every ``train`` call with an empty compilation cache (measured on the 2-core CPU). This one's
    reset returns zeros; ``_wrap_with_tap`` passes it through unwrapped.
    """

    def reset(self, rng: jax.Array) -> State:
        zero = jax.numpy.zeros(rng.shape[:-1])
        return State(None, zero, zero, zero, {}, {})

    def step(self, state: State, action: jax.Array) -> State:
        return state

    observation_size = 1
    action_size = 1
    backend = "none"


NUM_EVAL_ENVS = 1
"""``num_eval_envs`` for Brax, whose evaluator (:class:`_NoEvalEnv`) never runs."""


def _wrap_with_tap(env: Any, tap: EpisodeTap | None, **kwargs: Any) -> Any:
    from envs.wrappers import wrap_for_brax_training

    if isinstance(env, _NoEvalEnv):
        return env
    env = wrap_for_brax_training(env, **kwargs)
    return env if tap is None else _TapWrapper(env, tap)


def make_env(cfg: TrainConfig) -> Any:
    """The run's MJX environment."""
    from envs.mjx_env import MjxLocomotion

    return MjxLocomotion(cfg.env)


def train(
    cfg: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> tuple[Callable[..., Any], Any]:
    """Train ``cfg.iterations`` Brax PPO iterations into ``run_dir``.

    Returns:
        ``(make_policy, params)`` of Brax: ``make_policy(params, deterministic=True)`` is the
        policy, ``params = (normalizer, policy, value)``.
    """
    from brax.training.agents.ppo import train as ppo

    run_dir = Path(run_dir)
    b = cfg.brax
    env = make_env(cfg)
    start, restore = 0, None
    if resume:
        start, path = latest_checkpoint(run_dir)
        _, restore = load_params(path)
    remaining = cfg.iterations - start
    per_it = cfg.env_steps_per_iteration
    writer = summary_writer(run_dir)
    bar = Progress(cfg.iterations, start, per_it, disable=not progress)
    tap = EpisodeTap()

    def progress_fn(step: int, metrics: dict[str, Any]) -> None:
        it = start + int(round(step / per_it)) - 1
        row: dict[str, float] = {
            "value_loss": float(metrics.get("training/v_loss", np.nan)),
            "env_steps_per_s_brax": float(metrics["training/sps"]),
        }
        episodes = tap.pop()
        if episodes:
            row["episodes"] = episodes["count"]
            row["reward"] = episodes["sum_reward"]
            row["ep_len"] = episodes["length"]
            row["speed_err"] = episodes.get("speed_error", np.nan) / max(episodes["length"], 1.0)
            row["nan"] = episodes.get("nan", 0.0) * episodes["count"]
        for k, v in row.items():
            writer.add_scalar(f"Train/{k}", v, it)
        if "nan" in row:
            writer.add_scalar("Diagnostics/nan_episodes", row["nan"], it)
        for k, v in metrics.items():
            if k.startswith("training/") and np.ndim(v) == 0:
                writer.add_scalar(f"Loss/{k.removeprefix('training/')}", float(v), it)
        bar.update(it, row)
        if callback is not None:
            callback(it, row)

    # The environments' models are drawn from the run's seed alone, with the key Brax derives from
    # ``seed`` for its own draw (so a new run draws exactly what Brax would), not from the
    # resumed run's ``seed + k``: a warm-start resume keeps every environment slot's model, and,
    # since the models are constants of the compiled reset and training epoch, it compiles the
    # very programs of the first run, which then come from JAX's persistent cache. Of Brax's
    # ``rng`` only the number of keys (environments per device) is used.
    model_key = _brax_env_key(cfg.seed)

    def randomization_fn(sys: Any, rng: jax.Array) -> tuple[Any, Any]:
        return env.domain_randomize(sys, jax.random.split(model_key, rng.shape[0]))

    def policy_params_fn(step: int, make_policy: Any, params: Any) -> None:
        done = start + int(round(step / per_it))
        if step > 0 or start == 0:
            save_params(run_dir / CHECKPOINT_DIR / f"params_{done}.npz", params, done)

    kwargs: dict[str, Any] = dict(
        environment=env,
        num_timesteps=remaining * per_it,
        num_evals=remaining + 1,
        run_evals=False,
        eval_env=_NoEvalEnv(),  # see _NoEvalEnv
        num_eval_envs=NUM_EVAL_ENVS,
        log_training_metrics=False,  # see EpisodeTap
        num_envs=cfg.num_envs,
        episode_length=cfg.env.episode_length,
        wrap_env_fn=functools.partial(_wrap_with_tap, tap=tap if b.episode_stats else None),
        randomization_fn=randomization_fn,
        learning_rate=b.learning_rate,
        entropy_cost=b.entropy_cost,
        discounting=b.discounting,
        unroll_length=b.unroll_length,
        batch_size=b.batch_size,
        num_minibatches=b.num_minibatches,
        num_updates_per_batch=b.num_updates_per_batch,
        normalize_observations=cfg.policy.obs_normalization,
        reward_scaling=b.reward_scaling,
        clipping_epsilon=b.clipping_epsilon,
        gae_lambda=b.gae_lambda,
        max_grad_norm=b.max_grad_norm,
        bootstrap_on_timeout=True,
        network_factory=network_factory(cfg),
        seed=cfg.seed + start,
        max_devices_per_host=b.max_devices_per_host or None,
        progress_fn=progress_fn,
        policy_params_fn=policy_params_fn,
        restore_params=restore,
    )
    if remaining <= 0:
        kwargs.update(num_timesteps=0, num_evals=1)
    try:
        with _jax_compat(), quiet_stdout():  # Brax prints its own progress
            make_policy, params, _ = ppo.train(**kwargs)
    finally:
        bar.close()
        writer.close()
    return make_policy, params


def _brax_env_key(seed: int) -> jax.Array:
    """``key_env`` of ``brax.training.agents.ppo.train`` for ``seed`` (its models' draw key)."""
    key = jax.random.PRNGKey(seed)
    _, local_key = jax.random.split(key)
    local_key = jax.random.fold_in(local_key, jax.process_index())
    _, key_env, _ = jax.random.split(local_key, 3)
    return key_env


def make_inference(cfg: TrainConfig, obs_size: dict[str, int], action_size: int) -> Any:
    """Brax's ``make_policy`` for the run's networks, without training (for export and tests)."""
    from brax.training import acme
    from brax.training.agents.ppo import networks as ppo_networks

    normalize = acme.running_statistics.normalize if cfg.policy.obs_normalization else None
    kwargs = {} if normalize is None else {"preprocess_observations_fn": normalize}
    net = network_factory(cfg)({k: (v,) for k, v in obs_size.items()}, action_size, **kwargs)
    return ppo_networks.make_inference_fn(net)
