"""Tests of :mod:`envs.wrappers`: Brax training wrappers on MJX and rsl_rl's VecEnv on CPU.

The Brax part compiles one wrapped MJX step for a batch of two environments with per-environment
models (module-scoped, ~40 s on 2 cores) and drives it through two short episodes, checking the
bookkeeping Brax PPO reads and that a finished environment restarts from a *fresh* reset, not
from a cached first state. The rsl_rl part checks the ``VecEnv`` contract rsl-rl-lib 5 relies on.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from envs.batch_env import BatchLocomotion
from envs.locomotion import LocomotionConfig
from envs.mjx_env import MjxLocomotion
from envs.wrappers import EpisodeWrapper, RslRlVecEnv, VmapModelWrapper, wrap_for_brax_training

EPISODE = 3
"""Time limit of the test episodes [control steps]: short, so two episodes fit in a few steps."""
BATCH = 2
RTOL_SUM = 1e-5
"""Relative tolerance of episode sums against the rewards summed by the test (float32)."""


def _short_config() -> LocomotionConfig:
    return LocomotionConfig(episode_length=EPISODE)


# --------------------------------------------------------------------------------------------
# Brax
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def brax_env():
    env = MjxLocomotion(_short_config())
    keys = jax.random.split(jax.random.PRNGKey(7), BATCH)
    rand = functools.partial(env.domain_randomize, rng=keys)
    wrapped = wrap_for_brax_training(env, randomization_fn=rand)
    return env, wrapped, jax.jit(wrapped.reset), jax.jit(wrapped.step)


@pytest.fixture(scope="module")
def brax_rollout(brax_env):
    """States after reset and after each of 2 * EPISODE + 1 steps with zero actions."""
    env, _, reset, step = brax_env
    state = reset(jax.random.split(jax.random.PRNGKey(0), BATCH))
    states = [state]
    action = jnp.zeros((BATCH, env.action_size))
    for _ in range(2 * EPISODE + 1):
        state = step(state, action)
        states.append(state)
    return jax.tree.map(np.asarray, states)


def test_brax_time_limit_and_truncation(brax_rollout) -> None:
    for t, s in enumerate(brax_rollout):
        # Standing with zero action never terminates, so only the time limit ends episodes.
        expect_done = float(t > 0 and t % EPISODE == 0)
        np.testing.assert_array_equal(s.done, expect_done, err_msg=f"step {t}")
        np.testing.assert_array_equal(s.info["truncation"], expect_done)
        np.testing.assert_array_equal(s.info["time_out"], expect_done)
        np.testing.assert_array_equal(s.info["steps"], (t - 1) % EPISODE + 1 if t else 0)


def test_brax_episode_metrics_sum_whole_episodes(brax_rollout) -> None:
    end = brax_rollout[EPISODE]
    total = sum(s.reward for s in brax_rollout[1 : EPISODE + 1])
    np.testing.assert_allclose(end.info["episode_metrics"]["sum_reward"], total, rtol=RTOL_SUM)
    np.testing.assert_array_equal(end.info["episode_metrics"]["length"], EPISODE)
    # The sums restart at the first step of the next episode.
    nxt = brax_rollout[EPISODE + 1]
    np.testing.assert_allclose(nxt.info["episode_metrics"]["sum_reward"], nxt.reward, rtol=RTOL_SUM)


def test_brax_restart_is_a_fresh_reset(brax_rollout) -> None:
    first, restarted = brax_rollout[0], brax_rollout[EPISODE]
    # The task's own step counter starts again: the restarted state is a reset, not a step.
    np.testing.assert_array_equal(restarted.info["step"], 0)
    # A fresh reset draws a new command and new initial pose per environment, unlike Brax's
    # AutoResetWrapper, which would restore the very first state.
    assert not np.allclose(restarted.info["command"], first.info["command"])
    assert not np.allclose(restarted.pipeline_state.qpos, first.pipeline_state.qpos)
    # Different environments restart differently.
    assert not np.allclose(restarted.info["command"][0], restarted.info["command"][1])


def test_brax_models_are_per_environment(brax_env) -> None:
    env, wrapped, _, _ = brax_env
    inner = wrapped.env.env
    assert isinstance(inner, VmapModelWrapper) and inner.batch_size == BATCH
    friction = np.asarray(inner._models.geom_friction)
    assert friction.shape[0] == BATCH
    assert not np.allclose(friction[0], friction[1])
    # The environment's own model is restored after tracing.
    assert env.sys.geom_friction.ndim == 2


def test_brax_wrapper_errors(brax_env) -> None:
    env, wrapped, _, _ = brax_env
    with pytest.raises(ValueError, match="drew models for 2 environments"):
        wrapped.reset(jax.random.split(jax.random.PRNGKey(0), 3))
    with pytest.raises(ValueError, match="episode_length must be >= 1"):
        EpisodeWrapper(env, 0)


# --------------------------------------------------------------------------------------------
# rsl_rl
# --------------------------------------------------------------------------------------------

N_RSL = 3


@pytest.fixture(scope="module")
def vec_env() -> RslRlVecEnv:
    return RslRlVecEnv(BatchLocomotion(N_RSL, _short_config(), nthread=1, seed=3))


def test_rsl_observation_groups(vec_env: RslRlVecEnv) -> None:
    obs = vec_env.get_observations()
    sizes = vec_env.env.task.observation_size()
    assert isinstance(obs, TensorDict) and tuple(obs.batch_size) == (N_RSL,)
    assert obs["policy"].shape == (N_RSL, sizes["state"])
    assert obs["critic"].shape == (N_RSL, sizes["privileged_state"])
    assert obs["policy"].dtype == torch.float32
    # The actor's observation is the first part of the critic's.
    torch.testing.assert_close(obs["critic"][:, : sizes["state"]], obs["policy"])
    assert vec_env.num_actions == 24 and vec_env.max_episode_length == EPISODE
    assert vec_env.step_dt == pytest.approx(0.02)


def test_rsl_step_time_outs_and_logs(vec_env: RslRlVecEnv) -> None:
    vec_env.reset()
    actions = torch.full((N_RSL, vec_env.num_actions), 3.0)  # beyond [-1, 1]: clipped
    kept = actions.clone()
    returns = torch.zeros(N_RSL)
    for t in range(1, EPISODE + 1):
        obs, rew, dones, extras = vec_env.step(actions * 0.0)
        returns += rew
        assert rew.shape == (N_RSL,) and dones.shape == (N_RSL,)
        assert torch.all(torch.isfinite(obs["policy"]))
        if t < EPISODE:
            assert not torch.any(dones)
            assert "/episode/return" not in extras["log"]
    torch.testing.assert_close(dones, torch.ones(N_RSL))
    torch.testing.assert_close(extras["time_outs"], torch.ones(N_RSL))
    log = extras["log"]
    assert log["/episode/length"] == EPISODE and log["/episode/time_out"] == 1.0
    assert log["/episode/return"] == pytest.approx(float(returns.mean()), rel=RTOL_SUM)
    assert log["/diagnostics/nan_resets"] == 0.0
    # The next step is the first of the new episodes.
    vec_env.step(actions)
    np.testing.assert_array_equal(vec_env.episode_length_buf.numpy(), 1)
    torch.testing.assert_close(actions, kept)  # the caller's actions are not clipped in place


def test_rsl_episode_length_buf_writes_through(vec_env: RslRlVecEnv) -> None:
    vec_env.reset()
    vec_env.episode_length_buf = torch.tensor([EPISODE - 1, 0, 1])
    _, _, dones, extras = vec_env.step(torch.zeros(N_RSL, vec_env.num_actions))
    torch.testing.assert_close(dones, torch.tensor([1.0, 0.0, 0.0]))
    torch.testing.assert_close(extras["time_outs"], torch.tensor([1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="episode_length_buf must have shape"):
        vec_env.episode_length_buf = torch.zeros(N_RSL + 1)


def test_rsl_errors(vec_env: RslRlVecEnv) -> None:
    with pytest.raises(ValueError, match=r"actions must have shape \(3, 24\)"):
        vec_env.step(torch.zeros(N_RSL, 18))
    with pytest.raises(TypeError, match="wraps an envs.batch_env.BatchLocomotion"):
        RslRlVecEnv(object())  # type: ignore[arg-type]
