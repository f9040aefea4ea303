"""rsl-rl-lib PPO (``OnPolicyRunner``) on the CPU backend, with exact checkpoint and resume.

The environment is :class:`envs.wrappers.RslRlVecEnv` over :class:`envs.batch_env.BatchLocomotion`
with observation groups ``{"actor": ["policy"], "critic": ["critic"]}``: the actor sees what the
robot has, the critic the simulator's privileged truth.

:class:`HantrRunner` is an ``OnPolicyRunner`` whose checkpoints hold, besides rsl_rl's own models
and optimizer, the backend's whole state (:meth:`BatchLocomotion.state_dict`), torch's RNG state
and the number of completed iterations, so a resumed run continues exactly as an uninterrupted
one would (same actions sampled, same minibatches, same physics). rsl_rl counts a checkpoint
written after iteration ``it`` as ``iter = it``; here ``iter`` is the number of completed
iterations, so that ``learn`` resumes at the next one instead of repeating the last.

A checkpoint holds tensors and plain containers only and is read with
``torch.load(weights_only=True)`` (:mod:`training.checkpoints`): loading a downloaded
run's checkpoint runs none of its code.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rsl_rl.runners import OnPolicyRunner

from envs.batch_env import BatchLocomotion
from envs.wrappers import RslRlVecEnv
from hantr_rl.atomic import atomic_path
from training.checkpoints import (
    ENV_STATE_TYPES,
    CheckpointError,
    load_torch,
    tree_from_torch,
    tree_to_torch,
)
from training.config import TrainConfig
from training.progress import Progress, quiet_stdout
from training.rundir import CHECKPOINT_DIR, latest_checkpoint

OBS_GROUPS = {"actor": ["policy"], "critic": ["critic"]}


def train_cfg(cfg: TrainConfig) -> dict[str, Any]:
    """rsl-rl-lib 5's ``train_cfg`` dict for ``OnPolicyRunner`` from a :class:`TrainConfig`."""
    p, r = cfg.policy, cfg.rsl_rl
    dist = {
        "class_name": "GaussianDistribution",
        "init_std": p.init_noise_std,
        "std_type": "scalar",
    }
    return {
        "num_steps_per_env": r.num_steps_per_env,
        "save_interval": cfg.save_interval,
        "obs_groups": {k: list(v) for k, v in OBS_GROUPS.items()},
        "logger": "tensorboard",
        "check_for_nan": True,
        "algorithm": {
            "class_name": "PPO",
            "num_learning_epochs": r.num_learning_epochs,
            "num_mini_batches": r.num_mini_batches,
            "clip_param": r.clip_param,
            "gamma": r.gamma,
            "lam": r.lam,
            "value_loss_coef": r.value_loss_coef,
            "entropy_coef": r.entropy_coef,
            "learning_rate": r.learning_rate,
            "max_grad_norm": r.max_grad_norm,
            "schedule": r.schedule,
            "desired_kl": r.desired_kl,
            "use_clipped_value_loss": True,
        },
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": list(p.actor_hidden),
            "activation": p.activation,
            "obs_normalization": p.obs_normalization,
            "distribution_cfg": dist,
        },
        "critic": {
            "class_name": "MLPModel",
            "hidden_dims": list(p.critic_hidden),
            "activation": p.activation,
            "obs_normalization": p.obs_normalization,
        },
    }


class HantrRunner(OnPolicyRunner):
    """``OnPolicyRunner`` with resumable checkpoints and a per-iteration hook.

    Args:
        env: the rsl_rl environment over the CPU backend.
        cfg: the run's configuration.
        run_dir: the run directory (TensorBoard logs; checkpoints under ``checkpoints/``);
            ``None`` for no logs and no checkpoints.
        progress: show a tqdm bar (rsl_rl's own console report is silenced either way).
        callback: called with ``(iteration, metrics)`` after every iteration.
    """

    def __init__(
        self,
        env: RslRlVecEnv,
        cfg: TrainConfig,
        run_dir: str | Path | None,
        progress: bool = False,
        callback: Callable[[int, dict[str, float]], None] | None = None,
    ) -> None:
        with quiet_stdout():  # rsl_rl prints both networks
            super().__init__(env, train_cfg(cfg), log_dir=None if run_dir is None else str(run_dir))
        self.hantr_cfg = cfg
        self.run_dir = None if run_dir is None else Path(run_dir)
        self._progress_enabled = progress
        self._callback = callback
        self.progress: Progress | None = None
        self._log = self.logger.log
        self.logger.log = self._log_iteration  # rsl_rl calls it once per iteration
        self._nan_before = env.env.nan_resets

    # ------------------------------------------------------------------ per iteration
    def _log_iteration(self, **kw: Any) -> None:
        lg = self.logger
        with quiet_stdout():
            self._log(**kw)
        it = int(kw["it"])
        backend: BatchLocomotion = self.env.env
        nan_total = backend.nan_resets
        metrics: dict[str, float] = {
            "nan_resets": float(nan_total),
            "nan": float(nan_total - self._nan_before),
            "value_loss": float(kw["loss_dict"]["value"]),
            "action_std": float(kw["action_std"].detach().mean()),
            "collect_s": float(kw["collect_time"]),
            "learn_s": float(kw["learn_time"]),
            "learning_rate": float(kw["learning_rate"]),
        }
        self._nan_before = nan_total
        if lg.rewbuffer:
            metrics["reward"] = float(np.mean(lg.rewbuffer))
            metrics["ep_len"] = float(np.mean(lg.lenbuffer))
        steps = self.storage_rewards
        if steps is not None:
            metrics["step_reward"] = steps
        if lg.writer is not None:
            lg.writer.add_scalar("Diagnostics/nan_resets_total", nan_total, it)
            lg.writer.add_scalar("Diagnostics/nan_resets", metrics["nan"], it)
            if steps is not None:
                lg.writer.add_scalar("Train/mean_step_reward", steps, it)
        if self.progress is not None:
            self.progress.update(it, metrics)
        if self._callback is not None:
            self._callback(it, metrics)

    @property
    def storage_rewards(self) -> float | None:
        """Mean per-step reward of the rollout just used for the update (set by ``learn``)."""
        return getattr(self, "_step_reward", None)

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: str, infos: dict | None = None) -> None:
        """Write a complete checkpoint to ``checkpoints/model_<completed>.pt`` (atomically).

        ``path`` is rsl_rl's ``<log_dir>/model_<it>.pt``; the checkpoint goes to the run's
        ``checkpoints/`` folder under the number of completed iterations instead.
        """
        done = self.current_learning_iteration + 1
        target = Path(os.path.dirname(path)) / CHECKPOINT_DIR / f"model_{done}.pt"
        state = self.alg.save()
        state["iter"] = done
        state["infos"] = infos
        # Tensors and plain containers only: the file loads with torch's weights_only reader.
        state["env_state"] = tree_to_torch(self.env.env.state_dict(), ENV_STATE_TYPES)
        state["torch_rng"] = torch.get_rng_state()
        with atomic_path(target) as tmp:
            torch.save(state, tmp)

    def load(
        self,
        path: str,
        load_cfg: dict | None = None,
        strict: bool = True,
        map_location: str | None = None,
    ) -> dict:
        """Restore a :meth:`save` checkpoint: models, optimizer, backend, RNG, iteration.

        rsl_rl's own ``load`` reads with ``torch.load(weights_only=False)``; this reads the file
        once with the weights-only reader and hands rsl_rl the loaded dict, as its ``load``
        would.

        Raises:
            CheckpointError: an earlier version's (pickled) checkpoint, not a checkpoint, or
                one whose critic observes another privileged state than this task's.
        """
        state = load_torch(path, map_location=map_location)
        _check_critic_input(path, state, self.env.env.task.observation_size()["privileged_state"])
        if self.alg.load(state, load_cfg, strict):
            self.current_learning_iteration = state["iter"]
        backend: BatchLocomotion = self.env.env
        backend.load_state_dict(tree_from_torch(state["env_state"], ENV_STATE_TYPES))
        torch.set_rng_state(state["torch_rng"])
        self._nan_before = backend.nan_resets
        return state["infos"]


def _check_critic_input(path: str, state: dict[str, Any], size: int) -> None:
    """Refuse a checkpoint whose critic reads another privileged observation than ``size``."""
    first = state.get("critic_state_dict", {}).get("mlp.0.weight")
    if first is not None and first.shape[1] != size:
        raise CheckpointError(
            f"{path}: its critic observes {first.shape[1]} privileged values, this version's "
            f"task {size} (the critic was given the ground's slope, rise and roughness on "
            "2026-12-23): continue the run with the version that wrote it; its actor is "
            "unchanged, so export and evaluate it with this one"
        )


def make_env(cfg: TrainConfig) -> RslRlVecEnv:
    """The rsl_rl environment of a run: its seed fixes the randomised models and episodes."""
    return RslRlVecEnv(BatchLocomotion(cfg.num_envs, cfg.env, nthread=cfg.nthread, seed=cfg.seed))


def make_runner(
    cfg: TrainConfig,
    run_dir: str | Path | None,
    progress: bool = False,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> HantrRunner:
    """Seed torch, build the environment and the runner (fresh networks from ``cfg.seed``)."""
    torch.manual_seed(cfg.seed)
    env = make_env(cfg)
    return HantrRunner(env, cfg, run_dir, progress=progress, callback=callback)


def _track_step_reward(runner: HantrRunner) -> None:
    """Record each rollout's mean per-step reward before rsl_rl clears its storage."""
    alg = runner.alg
    compute = alg.compute_returns

    def compute_returns(obs: Any) -> None:
        # Rewards in storage include the time-out bootstrap; subtract nothing: the figure is a
        # training signal, the episode returns are logged separately.
        runner._step_reward = float(alg.storage.rewards.mean())
        compute(obs)

    alg.compute_returns = compute_returns


def train(
    cfg: TrainConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> HantrRunner:
    """Train ``cfg.iterations`` iterations in total into ``run_dir`` (continuing if ``resume``).

    Returns:
        The runner after training (its policy is ``runner.alg.get_policy()``).
    """
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    runner = make_runner(cfg, run_dir, progress=progress, callback=callback)
    _track_step_reward(runner)
    start = 0
    if resume:
        start, path = latest_checkpoint(run_dir)
        runner.load(str(path))
    remaining = cfg.iterations - start
    if remaining > 0:
        runner.progress = Progress(
            cfg.iterations, start, cfg.env_steps_per_iteration, disable=not progress
        )
        try:
            runner.learn(
                remaining, init_at_random_ep_len=cfg.rsl_rl.init_at_random_ep_len and not resume
            )
        finally:
            runner.progress.close()
    return runner


def load_actor(checkpoint: str | Path, cfg: TrainConfig, obs_sizes: dict[str, int]) -> Any:
    """The actor ``MLPModel`` of a checkpoint, in eval mode (its deterministic output is the mean).

    Args:
        checkpoint: a ``model_<k>.pt`` of :meth:`HantrRunner.save`.
        cfg: the run's configuration (network shapes).
        obs_sizes: :meth:`envs.locomotion.Locomotion.observation_size` of the run's task.
    """
    from rsl_rl.models import MLPModel
    from tensordict import TensorDict

    tc = train_cfg(cfg)["actor"]
    obs = TensorDict(
        {
            "policy": torch.zeros(1, obs_sizes["state"]),
            "critic": torch.zeros(1, obs_sizes["privileged_state"]),
        },
        batch_size=[1],
    )
    state = load_torch(checkpoint, map_location="cpu")
    n_act = state["actor_state_dict"]["distribution.std_param"].shape[0]
    actor = MLPModel(
        obs,
        OBS_GROUPS,
        "actor",
        n_act,
        hidden_dims=tc["hidden_dims"],
        activation=tc["activation"],
        obs_normalization=tc["obs_normalization"],
        distribution_cfg=tc["distribution_cfg"],
    )
    actor.load_state_dict(state["actor_state_dict"])
    actor.eval()
    return actor
