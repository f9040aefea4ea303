"""Checkpoints load without running code (:mod:`training.checkpoints`).

Round trips keep every value, dtype and container type (the backend's ``GaitState``, Brax's
``RunningStatisticsState`` and ``UInt64``). A file that would run code when unpickled, as a
checkpoint of an earlier version or a doctored download may, is refused with a message that
names the upgrade command, and the code does not run: :class:`_RunsCode` creates a marker file
if anything unpickles it. The upgrade (for trusted files only) rewrites old files in the safe
format.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pytest
import torch
from support import TINY_RSL

import train as train_cli
from hantr_rl.gait import GaitState
from training import brax_ppo, checkpoints
from training.checkpoints import CheckpointError
from training.config import load_config
from training.rundir import CHECKPOINT_DIR, save_config

NORMALIZER_BATCH = 16
"""Observations the test normaliser has seen, so that its statistics are not the initial ones."""


class _RunsCode:
    """Unpickling this creates ``path``: a stand-in for a checkpoint that carries code."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> tuple[Any, ...]:
        return (open, (self.path, "w"))


def _env_state(rng: np.random.Generator) -> dict[str, Any]:
    """A tree of the kinds ``BatchLocomotion.state_dict`` holds."""
    n = 2
    gait = GaitState(
        feet=rng.normal(size=(n, 6, 3)).astype(np.float32),
        segment=rng.integers(0, 5, (n, 6)).astype(np.int32),
        seg_end=rng.normal(size=(n, 6, 3)).astype(np.float32),
        swing_tripod=np.array([0, 1], np.int32),
        q_goal=rng.normal(size=(n, 24)).astype(np.float32),
        stride=np.array([3, 4], np.int32),
        step=np.array([10, 11], np.int32),
    )
    return {
        "physics": {"qpos": rng.normal(size=(n, 31)), "act": np.zeros((n, 0))},
        "info": {
            "gait": gait,
            "rng": rng.integers(0, 2**32, (n, 2), dtype=np.uint32),
            "done": np.array([True, False]),
        },
        "steps": np.array([5, 6], np.int64),
        "nan_resets": 3,
    }


def _assert_same_tree(a: Any, b: Any) -> None:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert type(x) is type(y)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


def _old_rsl_checkpoint(path: Path, env_state: dict[str, Any]) -> None:
    """What earlier versions wrote: the backend's numpy state pickled into the torch file."""
    state = {"iter": 2, "infos": None, "env_state": env_state, "torch_rng": torch.get_rng_state()}
    torch.save(state, path)


def test_env_state_round_trip_through_weights_only_torch_load(tmp_path):
    state = _env_state(np.random.default_rng(0))
    path = tmp_path / "model_1.pt"
    torch.save({"iter": 1, "env_state": checkpoints.tree_to_torch(state, (GaitState,))}, path)
    loaded = checkpoints.load_torch(path)
    restored = checkpoints.tree_from_torch(loaded["env_state"], (GaitState,))
    _assert_same_tree(restored, state)
    assert isinstance(restored["info"]["gait"], GaitState)


def test_only_the_given_classes_are_built():
    state = _env_state(np.random.default_rng(0))
    with pytest.raises(TypeError, match="cannot store a GaitState"):
        checkpoints.pack_tree(state)
    description, arrays = checkpoints.pack_tree(state, (GaitState,))
    with pytest.raises(CheckpointError, match="unknown entry"):
        checkpoints.unpack_tree(description, arrays)  # GaitState not allowed here


def test_code_in_a_torch_checkpoint_does_not_run(tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "model_2.pt"
    torch.save({"iter": 2, "payload": _RunsCode(marker)}, path)
    with pytest.raises(CheckpointError, match=r"--trust .*model_2\.pt"):
        checkpoints.load_torch(path)
    assert not marker.exists()


def test_old_rsl_checkpoint_is_refused(tmp_path):
    path = tmp_path / "model_2.pt"
    _old_rsl_checkpoint(path, _env_state(np.random.default_rng(0)))
    with pytest.raises(CheckpointError, match="not a checkpoint of this version"):
        checkpoints.load_torch(path)


def test_code_in_a_brax_checkpoint_does_not_run(tmp_path):
    marker = tmp_path / "ran"
    old = tmp_path / "params_3.pkl"
    old.write_bytes(pickle.dumps({"iteration": 3, "params": _RunsCode(marker)}))
    with pytest.raises(CheckpointError, match=r"earlier version, written with pickle.*--trust"):
        brax_ppo.load_params(old)
    doctored = tmp_path / "params_4.npz"
    with open(doctored, "wb") as f:
        np.savez(
            f,
            __format__=np.array(checkpoints.BRAX_FORMAT),
            payload=np.array([_RunsCode(marker)], dtype=object),
        )
    with pytest.raises(CheckpointError, match="not a Brax checkpoint of this version"):
        brax_ppo.load_params(doctored)
    assert not marker.exists()


def _brax_params() -> tuple[Any, Any, Any]:
    """``(normalizer, policy, value)`` as Brax PPO makes them; the normaliser has seen data."""
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.ppo import networks as ppo_networks

    sizes = {"state": (5,), "privileged_state": (7,)}
    net = ppo_networks.make_ppo_networks(
        sizes,
        3,
        policy_obs_key="state",
        value_obs_key="privileged_state",
        preprocess_observations_fn=running_statistics.normalize,
        policy_hidden_layer_sizes=(4,),
        value_hidden_layer_sizes=(4,),
        distribution_type="normal",
        noise_std_type="scalar",
    )
    key = jax.random.PRNGKey(0)
    norm = running_statistics.init_state(
        {k: specs.Array(v, np.dtype("float32")) for k, v in sizes.items()}
    )
    batch = {
        k: jax.random.normal(jax.random.fold_in(key, i), (NORMALIZER_BATCH, *v))
        for i, (k, v) in enumerate(sizes.items())
    }
    norm = running_statistics.update(norm, batch)
    return norm, net.policy_network.init(key), net.value_network.init(key)


def test_brax_params_round_trip(tmp_path):
    params = jax.tree.map(np.asarray, _brax_params())
    path = tmp_path / "params_7.npz"
    brax_ppo.save_params(path, params, 7)
    iteration, loaded = brax_ppo.load_params(path)
    assert iteration == 7
    _assert_same_tree(loaded, params)  # the tree's structure holds the normaliser's mode
    assert type(loaded[0]).__name__ == "RunningStatisticsState"


def test_upgrade_rewrites_trusted_files(tmp_path, capsys):
    run_dir = tmp_path / "run"
    folder = run_dir / CHECKPOINT_DIR
    folder.mkdir(parents=True)
    env_state = _env_state(np.random.default_rng(0))
    _old_rsl_checkpoint(folder / "model_2.pt", env_state)
    params = jax.tree.map(np.asarray, _brax_params())
    (folder / "params_3.pkl").write_bytes(pickle.dumps({"iteration": 3, "params": params}))
    with pytest.raises(SystemExit) as exc:  # the flag is required: unpickling runs code
        checkpoints.main([str(run_dir)])
    assert exc.value.code == 2
    assert checkpoints.main(["--trust", str(run_dir)]) == 0
    assert "params_3.npz" in capsys.readouterr().out
    restored = checkpoints.tree_from_torch(
        checkpoints.load_torch(folder / "model_2.pt")["env_state"], (GaitState,)
    )
    _assert_same_tree(restored, env_state)
    iteration, loaded = brax_ppo.load_params(folder / "params_3.npz")
    assert iteration == 3
    _assert_same_tree(loaded, params)
    assert sorted(p.name for p in folder.iterdir()) == [
        "model_2.pt",
        "params_3.npz",
        "params_3.pkl.pickle-backup",
    ]


def test_resume_from_an_old_checkpoint_says_how_to_upgrade(tmp_path, capsys):
    run_dir = tmp_path / "run"
    (run_dir / CHECKPOINT_DIR).mkdir(parents=True)
    save_config(load_config(None, [*TINY_RSL, "export_bundle=false"]), run_dir)
    marker = tmp_path / "ran"
    torch.save({"iter": 2, "payload": _RunsCode(marker)}, run_dir / CHECKPOINT_DIR / "model_2.pt")
    assert train_cli.main(["--resume", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert "python -m training.checkpoints --trust" in err
    assert "finish the run with" not in err  # resuming again would not help
    assert not marker.exists()


def test_export_of_an_old_brax_run_says_how_to_upgrade(tmp_path, capsys):
    from training import export

    run_dir = tmp_path / "run"
    (run_dir / CHECKPOINT_DIR).mkdir(parents=True)
    brax = ["algorithm=brax", "backend=mjx", "env.terrain=flat", "num_envs=8", "brax.batch_size=8"]
    save_config(load_config(None, [*brax, "brax.num_minibatches=2"]), run_dir)
    marker = tmp_path / "ran"
    old = run_dir / CHECKPOINT_DIR / "params_3.pkl"
    old.write_bytes(pickle.dumps({"iteration": 3, "params": _RunsCode(marker)}))
    assert export.main([str(run_dir)]) == 2
    assert f"python -m training.checkpoints --trust {old}" in capsys.readouterr().err
    assert not marker.exists()
