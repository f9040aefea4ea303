"""Training: configuration errors, learning with both PPOs, exact resume, NaN-reset logging.

Learning is asserted on a task whose reward is the action-rate penalty alone
(``LEARN_OVERRIDES``): the policy controls that reward directly (it can hold its clipped action
still), so a few PPO iterations improve the mean per-step reward of the training rollouts by
far more than its rollout-to-rollout noise. A broken update (wrong sign, stale storage, no
optimizer step) leaves it at the random policy's level.

The Brax test trains on two forced host devices in a subprocess (Brax pmaps over them), then
exports the run and checks the bundle against Brax's own policy. Compiling MJX and the Brax
training epoch on this 2-core CPU is the slow part (minutes); the subprocess inherits the
suite's persistent JAX compilation cache (``conftest.py``), so later runs skip most of it.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from support import TINY_RSL, jax_subprocess_env

import train as train_cli
from envs.locomotion import RewardScales
from hantr_rl.config import ConfigError
from training.checkpoints import ENV_STATE_TYPES, load_torch, tree_from_torch
from training.config import TrainConfig, load_config
from training.run import train
from training.rundir import checkpoints, load_run_config

REPO = Path(__file__).resolve().parents[1]

_ONLY_ACTION_RATE = [
    f"env.reward.scales.{f.name}=0"
    for f in dataclasses.fields(RewardScales)
    if f.name != "action_rate"
]
LEARN_OVERRIDES = [
    *_ONLY_ACTION_RATE,
    # A strong action-rate weight and wide initial noise: the random policy pays for it every
    # step, so a few iterations of learning show (the task's default weight is -0.01). Joint
    # actions with the IMU: the setting these learning rates were calibrated on (measured: rsl_rl
    # -0.24 -> -0.011 in 8 iterations; without the IMU the same rate diverged after 5, and the
    # residual default's per-step reward moved only from -0.182 to -0.171 at a rate of 0.003).
    # The tests check the PPO machinery, not the action space.
    "env.reward.scales.action_rate=-0.5",
    "policy.init_noise_std=1.0",
    "env.action_mode=joint",
    "env.use_imu=true",
    "env.terrain=flat",  # calibrated on flat ground, and the one terrain MJX takes
    "policy.obs_normalization=false",
    "export_bundle=false",
    "thresholds.enabled=false",
    "save_interval=100",
]
RSL_ITERATIONS = 12
"""Iterations of the rsl_rl learning run. 8 were enough when calibrated (-0.24 -> -0.011); since
the critic's privileged input grew (2026-12-23) the same 8 iterations wander first (-0.24 to
-0.53) and the reward climbs after them (-0.006 at 12, measured): the action-rate optimum is
reached by saturating the clip, a jumpy path, so the check gives it the room."""
RSL_LEARN = [
    *LEARN_OVERRIDES,
    "num_envs=32",
    f"iterations={RSL_ITERATIONS}",
    "rsl_rl.num_steps_per_env=16",
    "rsl_rl.entropy_coef=0.0",
    "rsl_rl.schedule=fixed",
    "rsl_rl.learning_rate=0.01",
    "rsl_rl.init_at_random_ep_len=false",
]
BRAX_LEARN = [
    *LEARN_OVERRIDES,
    "algorithm=brax",
    "backend=mjx",
    "num_envs=8",
    "iterations=14",
    "env.episode_length=10",
    "brax.batch_size=8",
    "brax.num_minibatches=2",
    "brax.unroll_length=10",
    "brax.entropy_cost=0.0",
    # 0.01 overshot once the servo ran at the pack's voltage with factory punch and the bus
    # schedule's reading times: the mean per-step reward fell from -0.26 to -0.67 before it
    # recovered after 25 iterations; at 0.003 it rises steadily to -0.14 in 14 (measured).
    "brax.learning_rate=0.003",
]
LEARN_MARGIN = 0.03
"""Required rise of the mean per-step reward [reward units]; the random policy's is ~ -0.24."""
TINY = [*TINY_RSL, "export_bundle=false"]
BRAX_PARITY_ATOL = 1e-5
BRAX_TRAINED_ATOL = 1e-4
BRAX_TRAINED_RTOL = 1e-6
"""Brax's policy computes in float32: the action-rate task's trained policy saturates the clip
with means of order 10 to 1000, where float32 rounding alone reaches ~3e-5 absolute on outputs
near 1 (cancellation of large hidden activations) and ~3e-7 relative on the large ones
(measured); the initial network is held to ``BRAX_PARITY_ATOL``."""


def _run(cfg: TrainConfig, run_dir: Path, **kw) -> list[dict[str, float]]:
    history: list[dict[str, float]] = []
    train(cfg, run_dir, progress=False, on_iteration=lambda i, m: history.append(m), **kw)
    return history


# The Brax section comes first: its subprocess is the suite's longest test, and a worker runs
# a file's tests in order, so starting it first keeps it off the suite's critical path.
# ------------------------------------------------------------------------------- brax
_BRAX_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    from training.config import load_config
    from training.run import train
    run_dir, overrides = sys.argv[1], sys.argv[2:]
    hist = []
    cfg = load_config(None, overrides)
    train(cfg, run_dir, progress=False, on_iteration=lambda i, m: hist.append(m))
    with open(run_dir + "/test_result.json", "w") as f:
        json.dump({"devices": jax.local_device_count(), "history": hist}, f)
    """
)


BRAX_XLA_FLAGS = ["--xla_cpu_use_fusion_emitters=false"]
"""XLA's older CPU loop emitters for the two-device run: its time is compiling, and they compile
an MJX step in 21 s instead of 36 s, which then runs 1.5 times slower (a step of 2 environments,
measured on the 2-core machine). This run's purpose is learning on two devices, not the programs
``train.py`` compiles; the 64-environment run (tests/test_brax_scale.py) keeps XLA's defaults."""


@pytest.fixture(scope="module")
def brax_two_devices(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("brax") / "run"
    env = jax_subprocess_env(devices=2, xla_flags=BRAX_XLA_FLAGS)
    proc = subprocess.run(
        [sys.executable, "-c", _BRAX_SCRIPT, str(run_dir), *BRAX_LEARN],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return run_dir, json.loads((run_dir / "test_result.json").read_text())


def test_brax_learns_on_two_devices(brax_two_devices):
    run_dir, result = brax_two_devices
    assert result["devices"] == 2
    rewards = [h["reward"] / h["ep_len"] for h in result["history"] if "reward" in h]
    assert len(rewards) >= 8, result["history"]
    assert np.mean(rewards[-2:]) > rewards[0] + LEARN_MARGIN, rewards
    assert all(h["nan"] == 0 for h in result["history"] if "nan" in h)
    # Warm-start resume is tested in tests/test_brax_scale.py: this run's episode statistics
    # come through a host callback, which keeps its programs out of JAX's persistent cache, so
    # a resume here would compile the two-device training epoch a second time.
    assert [k for k, _ in checkpoints(run_dir)] == list(range(15))


def _check_brax_bundle(run_dir: Path, out: Path, atol: float, rtol: float = 0.0) -> None:
    from training import export

    export.export_run(run_dir, out)
    _, policy, _ = export.training_policy(run_dir)
    weights = dict(np.load(out / export.NUMPY_FILE))
    obs = np.random.default_rng(1).normal(size=(1000, weights["W0"].shape[0])).astype(np.float32)
    want = policy(obs)
    np.testing.assert_allclose(export.mlp_forward(weights, obs), want, atol=atol, rtol=rtol)
    ort = pytest.importorskip("onnxruntime")
    sess = ort.InferenceSession(str(out / export.ONNX_FILE))
    np.testing.assert_allclose(sess.run(["actions"], {"obs": obs})[0], want, atol=atol, rtol=rtol)


def test_brax_bundle_matches_brax_policy(brax_two_devices, tmp_path):
    run_dir, _ = brax_two_devices
    # The network as initialised (weights of the usual scale): the bundle's tolerance.
    first = tmp_path / "first"
    (first / "checkpoints").mkdir(parents=True)
    shutil.copy(run_dir / "config.yaml", first / "config.yaml")
    shutil.copy(run_dir / "checkpoints" / "params_0.npz", first / "checkpoints")
    _check_brax_bundle(first, tmp_path / "bundle0", BRAX_PARITY_ATOL)
    # The trained one: see BRAX_TRAINED_ATOL.
    _check_brax_bundle(run_dir, tmp_path / "bundle", BRAX_TRAINED_ATOL, BRAX_TRAINED_RTOL)


# ------------------------------------------------------------------------------- config
def test_config_defaults_and_overrides(tmp_path):
    cfg = load_config(REPO / "configs" / "default.yaml")
    assert cfg.algorithm == "rsl_rl" and cfg.backend == "cpu"
    # python train.py trains TrainConfig(): the YAML restates nothing else.
    assert cfg == TrainConfig()
    assert cfg.env.action_mode == "residual" and cfg.env.use_imu and cfg.thresholds.enabled
    assert not cfg.env.gait_turns  # off by measurement (envs.locomotion.LocomotionConfig)
    assert cfg.env.terrain == "flat"  # the curriculum is opt-in, by measurement
    path = tmp_path / "c.yaml"
    path.write_text("num_envs: 16\nenv:\n  terrain: rough\n")
    cfg = load_config(path, ["env.command.max_speed=0.2", "policy.actor_hidden=[64, 64]"])
    assert cfg.num_envs == 16 and cfg.env.terrain == "rough"
    assert cfg.env.command.max_speed == 0.2 and cfg.policy.actor_hidden == (64, 64)
    for name in ("brax_mjx.yaml", "rough.yaml"):
        load_config(REPO / "configs" / name)


def test_config_errors(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"unknown config key.*valid keys.*num_envs"):
        load_config(None, ["num_env=3"])
    with pytest.raises(ConfigError, match=r"unknown config key.*'rsl_rl'.*learning_rate"):
        load_config(None, ["rsl_rl.lr=3"])
    with pytest.raises(ConfigError, match="expected an integer"):
        load_config(None, ["num_envs=many"])
    with pytest.raises(ConfigError, match=r"runs on backend=mjx"):
        load_config(None, ["algorithm=brax"])
    with pytest.raises(ConfigError, match="multiple of num_envs"):
        load_config(None, ["algorithm=brax", "backend=mjx", "num_envs=48", "env.terrain=flat"])
    with pytest.raises(ConfigError, match="runs on backend=cpu"):
        load_config(None, ["algorithm=brax", "backend=mjx", "env.terrain=mixed"])
    with pytest.raises(ConfigError, match="joint_absolute"):
        load_config(None, ["env.action_mode=joint_absolute"])
    with pytest.raises(ConfigError, match="even number"):
        load_config(None, ["thresholds.directions=3"])
    with pytest.raises(ConfigError, match="terrains"):
        load_config(None, ["thresholds.terrains=[sand]"])
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    assert train_cli.main(["iterations=-1"]) == 2
    assert "iterations" in capsys.readouterr().err


# ------------------------------------------------------------------------------- rsl_rl
@pytest.fixture(scope="module")
def rsl_learning(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("rsl_learn")
    return run_dir, _run(load_config(None, RSL_LEARN), run_dir)


def test_rsl_rl_learns(rsl_learning):
    run_dir, hist = rsl_learning
    rewards = [h["step_reward"] for h in hist]
    assert len(rewards) == RSL_ITERATIONS
    assert np.mean(rewards[-2:]) > rewards[0] + LEARN_MARGIN, rewards
    # The run directory: resolved config, checkpoints, TensorBoard events with the NaN guard.
    assert load_run_config(run_dir) == load_config(None, RSL_LEARN)
    assert [k for k, _ in checkpoints(run_dir)] == [1, RSL_ITERATIONS]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir))
    ea.Reload()
    tags = ea.Tags()["scalars"]
    assert "Diagnostics/nan_resets" in tags and "Diagnostics/nan_resets_total" in tags
    assert len(ea.Scalars("Diagnostics/nan_resets")) == RSL_ITERATIONS
    assert "Train/mean_step_reward" in tags


def test_rsl_rl_resume_is_exact(tmp_path):
    cfg = load_config(None, TINY)
    full, part = tmp_path / "full", tmp_path / "part"
    h_full = _run(cfg, full)
    _run(load_config(None, [*TINY, "iterations=2"]), part)
    with pytest.raises(ConfigError, match="only iterations"):
        train(resume=part, resume_overrides=["num_envs=8"], progress=False)
    h_part = []
    train(
        resume=part,
        resume_overrides=["iterations=3"],
        progress=False,
        on_iteration=lambda i, m: h_part.append((i, m)),
    )
    assert [i for i, _ in h_part] == [2]  # continues at the third iteration, no repeat
    assert h_part[0][1]["step_reward"] == h_full[2]["step_reward"]
    a = load_torch(full / "checkpoints" / "model_3.pt")  # weights only: the safe reader
    b = load_torch(part / "checkpoints" / "model_3.pt")
    assert a["iter"] == b["iter"] == 3
    for key in ("actor_state_dict", "critic_state_dict"):
        for name, t in a[key].items():
            assert torch.equal(t, b[key][name]), (key, name)
    sa, sb = a["optimizer_state_dict"]["state"], b["optimizer_state_dict"]["state"]
    for k in sa:
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(sa[k][name], sb[k][name])
    env_a, env_b = (tree_from_torch(c["env_state"], ENV_STATE_TYPES) for c in (a, b))
    np.testing.assert_array_equal(env_a["physics"]["qpos"], env_b["physics"]["qpos"])
    np.testing.assert_array_equal(env_a["obs"]["state"], env_b["obs"]["state"])
    assert torch.equal(a["torch_rng"], b["torch_rng"])
