"""The locomotion task on both backends: parity, standing, auto-reset, NaN guard, randomisation.

Parity tolerances (MJX float32 against C MuJoCo float64, one control step from the same state):
rewards within ``TOL_REWARD`` (about 1% of a typical step's reward), physics within
``TOL_QPOS``, observations within one AX-12A tick of the regulating-error channel plus
``TOL_OBS``: a tick reading can round the other way when the two simulators differ in the last
bits, and contact onsets within a step can differ by one substep, which moves the privileged
joint velocities by up to ``TOL_PRIV_MAX`` (scaled) in the step where it happens.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from deploy.safety import SafetyFilter, SafetyLimits
from envs.batch_env import BatchLocomotion
from envs.locomotion import Locomotion, default_config
from envs.mjx_env import MjxLocomotion
from hantr_rl import kinematics_np as kn
from hantr_rl import spec
from hantr_rl.config import override
from hantr_rl.contract import OBS_ERROR_TICK_SCALE

TOL_REWARD = 1e-3
TOL_QPOS = 3e-3  # [m, rad]
TOL_OBS = 1e-3
TOL_CONTACT_FLIPS = 0.01  # fraction of foot-contact flags that may differ
TOL_PRIV_MAX = 0.1  # privileged truth (joint velocities x 0.1) at a contact onset within a step
N_PARITY = 6
PARITY_STEPS = 50


@pytest.fixture(scope="module")
def task():
    return Locomotion(override(default_config(), {"randomization.enabled": False}))


@pytest.fixture(scope="module")
def mjx_env(task):
    env = MjxLocomotion(task=task)
    return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def test_config_validation():
    with pytest.raises(ValueError, match="whole multiple of sim_dt"):
        override(default_config(), {"ctrl_dt": 0.021})
    with pytest.raises(ValueError, match="read_delay"):
        override(default_config(), {"randomization.read_delay": [0.0, 0.05]})
    with pytest.raises(ValueError, match="supply_voltage"):
        override(default_config(), {"randomization.supply_voltage": [0.0, 12.0]})
    with pytest.raises(ValueError, match="bus_schedule='thesis'.*period"):
        override(default_config(), {"bus_schedule": "thesis"})  # 24 slots of 2 ms in 20 ms
    assert override(default_config(), {"bus_schedule": "thesis", "ctrl_dt": 0.05}).n_substeps == 25
    with pytest.raises(ValueError, match="unknown config key"):
        override(default_config(), {"reward.scales.speed": 1.0})
    with pytest.raises(ValueError, match="expected a number"):
        override(default_config(), {"ctrl_dt": "fast"})
    cfg = default_config()
    new = override(cfg, {"command.max_speed": 0.2})
    assert new.command.max_speed == 0.2 and cfg.command.max_speed == 0.35  # caller's untouched
    with pytest.raises(ValueError, match="min_speed"):
        override(default_config(), {"command.min_speed": 0.3, "command.slow_speed": 0.2})
    with pytest.raises(ValueError, match="turn_probability"):
        override(default_config(), {"command.turn_probability": 1.5})


COMMAND_DRAWS = 20_000
"""Commands drawn to check the mixture's fractions."""
FRACTION_TOL = 0.015
"""Allowed error of a drawn fraction: about 4 binomial standard deviations at 20,000 draws."""


def test_commands_mix_slow_fast_lateral_and_turning(task):
    """The drawn commands have :class:`CommandConfig`'s fractions, bounds and directions."""
    c = task.config.command
    keys = jax.random.split(jax.random.PRNGKey(0), COMMAND_DRAWS)
    cmd = np.asarray(jax.jit(jax.vmap(task.sample_command))(keys))
    speed = np.hypot(cmd[:, 0], cmd[:, 1])
    standing = speed == 0.0
    walking = speed[~standing]
    assert abs(standing.mean() - c.zero_probability) < FRACTION_TOL
    assert walking.min() >= c.min_speed - 1e-6 and walking.max() <= c.max_speed + 1e-6
    # Below the slow band's top: all slow draws plus the fast draws that land there.
    fast_below = (c.slow_speed - c.min_speed) / (c.max_speed - c.min_speed)
    expect = c.slow_probability + (1.0 - c.slow_probability) * fast_below
    assert abs(np.mean(walking < c.slow_speed) - expect) < FRACTION_TOL
    turning = cmd[~standing, 2] != 0.0
    assert abs(turning.mean() - c.turn_probability) < FRACTION_TOL
    assert np.abs(cmd[:, 2]).max() <= c.max_yaw_rate + 1e-6
    # Every direction equally: lateral (|vy| > |vx|) half the time.
    lateral = np.abs(cmd[~standing, 1]) > np.abs(cmd[~standing, 0])
    assert abs(lateral.mean() - 0.5) < FRACTION_TOL


def test_observation_layout_matches_observation(task, mjx_env):
    env, reset, _ = mjx_env
    # N_PARITY environments: the batched reset the parity test compiles too (one compile).
    state = reset(jax.random.split(jax.random.PRNGKey(0), N_PARITY))
    layout = task.observation_layout()
    assert [s.name for s in layout][:5] == [
        "joint_ticks",
        "regulating_error",
        "last_action",
        "command",
        "gait_phase",
    ]
    assert state.obs["state"].shape == (N_PARITY, sum(s.size for s in layout))
    privileged = task.observation_size()["privileged_state"]
    assert state.obs["privileged_state"].shape == (N_PARITY, privileged)
    assert env.observation_size == {k: (v,) for k, v in task.observation_size().items()}


def test_backends_agree_step_by_step(task, mjx_env):
    """From the same states and actions, MJX and the C batch give the same obs and rewards."""
    _, reset, step = mjx_env
    benv = BatchLocomotion(N_PARITY, task=task, nthread=1)
    keys = jax.random.split(jax.random.PRNGKey(1), N_PARITY)
    ms = reset(keys)
    first = benv.reset(keys)
    for k in first:
        np.testing.assert_allclose(np.asarray(ms.obs[k]), first[k], atol=TOL_OBS)
    rng = np.random.default_rng(0)
    a = np.zeros((N_PARITY, task.action_size), np.float32)
    d_obs, d_priv, d_contact, d_rew, d_q, rewards = [], [], [], [], [], []
    start = task.observation_size()["state"]
    for seg in task.privileged_layout():
        if seg.name == "contact":
            contact = np.arange(start, start + seg.size)
        start += seg.size
    for _ in range(PARITY_STEPS):
        a = np.clip(0.8 * a + 0.15 * rng.normal(size=a.shape), -1, 1).astype(np.float32)
        dt = ms.pipeline_state.qpos.dtype
        data = ms.pipeline_state.replace(
            qpos=jnp.asarray(benv._qpos, dt),
            qvel=jnp.asarray(benv._qvel, dt),
            qacc_warmstart=jnp.asarray(benv.batch.bind("qacc_warmstart"), dt),
        )
        info = jax.tree.map(lambda x, y: jnp.asarray(x, y.dtype), benv.info, ms.info)
        ms = step(ms.replace(pipeline_state=data, info=info), jnp.asarray(a))
        br = benv.step(a)
        assert not br.done.any(), "a parity rollout must not fall or time out"
        d_obs.append(np.abs(np.asarray(ms.obs["state"]) - br.obs["state"]).max())
        priv = np.abs(np.asarray(ms.obs["privileged_state"]) - br.obs["privileged_state"])
        d_contact.append(np.mean(priv[:, contact] > 0.5))
        d_priv.append(np.delete(priv, contact, axis=1).max())
        d_rew.append(np.abs(np.asarray(ms.reward) - br.reward).max())
        d_q.append(np.abs(np.asarray(ms.pipeline_state.qpos) - benv._qpos).max())
        rewards.append(np.abs(br.reward).mean())
    assert max(d_obs) <= OBS_ERROR_TICK_SCALE + TOL_OBS
    assert np.median(d_obs) < TOL_OBS
    assert max(d_priv) < TOL_PRIV_MAX and np.median(d_priv) < TOL_OBS
    # A foot touching at the detection threshold can read as contact in one and not the other.
    assert np.mean(d_contact) < TOL_CONTACT_FLIPS
    assert max(d_rew) < TOL_REWARD and np.median(d_rew) < 1e-2 * np.mean(rewards)
    assert max(d_q) < TOL_QPOS


def test_derivative_through_mjx_step(task, mjx_env):
    """Forward-mode derivatives flow through a control step.

    MJX's solver loop has a dynamic trip count, so reverse mode needs a fixed-iteration solver;
    jvp and jacfwd work as is.
    """
    env, reset, _ = mjx_env
    # One environment of the N_PARITY batch: the batched reset is compiled once for the file.
    keys = jax.random.split(jax.random.PRNGKey(2), N_PARITY)
    state = jax.tree.map(lambda x: x[0], reset(keys))

    def joints_after(action):
        return env.step(state, action).pipeline_state.qpos[jnp.asarray(task.idx.qpos_adr)]

    a0 = jnp.full(task.action_size, 0.1)
    tangent = jnp.zeros(task.action_size).at[2].set(1.0)  # leg 0's Femur goal
    _, dq = jax.jit(lambda a, t: jax.jvp(joints_after, (a,), (t,)))(a0, tangent)
    assert bool(jnp.all(jnp.isfinite(dq)))
    # A larger Femur goal moves the Femur that way within one step, and the Femur the most.
    assert float(dq[2]) > 0.0 and int(jnp.argmax(jnp.abs(dq))) == 2


def test_mjx_domain_randomize(mjx_env):
    env, _, _ = mjx_env
    rand_env = MjxLocomotion()  # randomisation enabled by default
    model, in_axes = rand_env.domain_randomize(
        rand_env.sys, jax.random.split(jax.random.PRNGKey(3), 4)
    )
    foot = rand_env.task.idx.foot_geom_id
    fr = np.asarray(model.geom_friction)[:, foot, 0]
    assert fr.shape == (4, 6) and np.unique(fr[:, 0]).size == 4
    lo, hi = rand_env.task.config.randomization.friction
    assert np.all((fr >= lo) & (fr <= hi))
    assert in_axes.geom_friction == 0 and in_axes.body_mass == 0 and in_axes.site_pos == 0
    assert in_axes.geom_size is None and all(
        x is None for x in jax.tree.leaves(in_axes.opt, is_leaf=lambda x: x is None)
    )


@pytest.fixture(scope="module")
def standing():
    env = BatchLocomotion(8, config=default_config(), nthread=2, seed=4)
    env.reset()
    heights, falls = [], 0
    for _ in range(100):  # 2 s
        r = env.step(np.zeros((8, env.task.action_size), np.float32))
        falls += int(r.metrics["fall"].sum())
        heights.append(r.metrics["torso_height"])
    return env, np.array(heights), falls


def test_cpu_backend_stands_with_zero_action(standing):
    env, heights, falls = standing
    assert falls == 0
    # Randomised servos sag under load; the torso stays within 15 mm of the home height.
    assert np.all(np.abs(heights[-20:] - env.task.nominal_height) < 0.015)


def test_cpu_backend_randomizes_each_env(standing):
    env, _, _ = standing
    fr = env.batch.expanded("geom_friction")[:, env.task.idx.foot_geom_id[0], 0]
    assert np.unique(fr).size == env.num_envs
    mass = env.batch.expanded("body_mass")[:, env.task.idx.torso_body_id]
    assert np.unique(mass).size == env.num_envs


def test_cpu_backend_uneven_tibias_move_foot_and_tube_together(standing):
    env, _, _ = standing
    idx, nominal = env.task.idx, env.task.mj_model.geom_pos
    pos = env.batch.expanded("geom_pos")  # (N, ngeom, 3)
    foot = pos[:, idx.foot_geom_id] - nominal[idx.foot_geom_id]
    tube = pos[:, idx.tibia_tube_geom_id] - nominal[idx.tibia_tube_geom_id]
    # A tube left behind would poke past a shortened foot and touch the floor.
    np.testing.assert_allclose(tube, foot, atol=1e-12)
    lengths = np.linalg.norm(foot, axis=-1)
    assert lengths.max() > 0.0 and lengths.max() <= spec.TIBIA_LENGTH_TOLERANCE + 1e-12


def test_nan_guard_resets_only_the_blown_up_env():
    env = BatchLocomotion(3, config=default_config(), nthread=1, seed=5)
    env.reset()
    zero = np.zeros((3, env.task.action_size), np.float32)
    env.step(zero)
    env._qvel[1] = np.nan  # a physics blow-up in env 1
    r = env.step(zero)
    assert r.done[1] == 1.0 and r.done[0] == 0.0 and r.done[2] == 0.0
    assert r.metrics["nan"][1] == 1.0 and env.nan_resets == 1
    assert np.all(np.isfinite(r.obs["state"])) and np.all(np.isfinite(r.reward))
    assert env.steps[1] == 0 and env.steps[0] == 2
    r = env.step(zero)
    assert np.all(np.isfinite(env._qpos)) and not r.done.any()


def test_truncation_and_auto_reset():
    cfg = override(default_config(), {"episode_length": 3})
    env = BatchLocomotion(2, config=cfg, nthread=1, seed=6)
    env.reset()
    zero = np.zeros((2, env.task.action_size), np.float32)
    for _ in range(2):
        assert not env.step(zero).done.any()
    r = env.step(zero)
    assert np.all(r.done == 1.0) and np.all(r.truncated == 1.0)
    assert np.all(r.episode["length"] == 3)
    assert np.all(env.steps == 0)
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(np.zeros((2, 3), np.float32))


def test_foottip_actions_go_through_the_ikt():
    # The decoding alone: the runtime's rate limit is tested below.
    cfg = override(
        default_config(),
        {"action_mode": "foottip", "randomization.enabled": False, "goal_rate_limit": False},
    )
    task = Locomotion(cfg)
    assert task.action_size == 18
    info, _, _ = task.reset(jax.random.PRNGKey(0))
    goal0 = np.asarray(task.control(info, jnp.zeros(18)))
    np.testing.assert_allclose(goal0.reshape(6, 4), task.home_q, atol=1e-6)
    a = np.zeros(18, np.float32)
    a[0:3] = [0.4, -0.2, 0.6]  # leg 0 out, sideways and up
    goal = np.asarray(task.control(info, jnp.asarray(a))).reshape(6, 4)
    expected = np.asarray(task.home_feet)[0] + cfg.foottip_action_scale * a[0:3]
    np.testing.assert_allclose(kn.leg_dkt(goal[0], 0), expected, atol=1e-5)
    assert abs(goal[0, 0]) < 1e-6  # o = [0, 0, -1]: the 3-DoF solution
    np.testing.assert_allclose(goal[1:], task.home_q[1:], atol=1e-6)


def test_goals_respect_the_cable_limit():
    # The contract's clip alone: the rate limit would take several steps to get there.
    cfg = override(default_config(), {"joint_action_scale": 3.0, "goal_rate_limit": False})
    task = Locomotion(cfg)
    info, _, _ = task.reset(jax.random.PRNGKey(0))
    goal = np.asarray(task.control(info, jnp.ones(24))).reshape(6, 4)
    assert np.all(np.abs(goal[:, 0]) <= spec.COXA_CABLE_LIMIT + 1e-6)
    assert np.all(goal <= spec.JOINT_UPPER + 1e-6)
    assert math.isclose(float(goal[0, 0]), spec.COXA_CABLE_LIMIT, rel_tol=1e-6)


GATE_TOL = 1e-6
"""[rad] float32 goals of the simulator against the runtime's float64 filter."""


@pytest.mark.parametrize("mode", ["residual", "joint"])
def test_simulator_sends_only_goals_the_runtime_safety_filter_passes(mode):
    """Random actions through the simulator, its goals through ``hantr-deploy``'s filter.

    The simulator's goals are what the robot's :class:`deploy.safety.SafetyFilter` would send
    for them: each step within the AX-12A's no-load speed times the period of the last, so the
    filter leaves them as they are. Random actions outrun that bound, so it is reached.
    """
    cfg = override(default_config(), {"action_mode": mode, "randomization.enabled": False})
    env = BatchLocomotion(2, config=cfg, nthread=1, seed=3)
    env.reset()
    rng = np.random.default_rng(0)
    goals = [np.asarray(env.info["goal"], np.float64)]
    for _ in range(20):
        env.step(rng.uniform(-1, 1, (2, env.task.action_size)).astype(np.float32))
        goals.append(np.asarray(env.info["goal"], np.float64))
    step = SafetyLimits().max_rate * cfg.ctrl_dt
    for i in range(2):
        filt = SafetyFilter(period=cfg.ctrl_dt)
        filt.reset(goals[0][i])
        biggest = 0.0
        for before, goal in zip(goals[:-1], goals[1:], strict=True):
            np.testing.assert_allclose(filt.filter(goal[i]), goal[i], atol=GATE_TOL)
            assert np.all(np.abs(goal[i] - before[i]) <= step + GATE_TOL)
            biggest = max(biggest, float(np.max(np.abs(goal[i] - before[i]) / step)))
        assert biggest > 0.99  # the bound was reached: without the gate these actions exceed it
