"""Export a training run as a deployable bundle: the sim-to-real contract and the policy.

    python -m training.export RUN_DIR [--out DIR]      # default DIR: RUN_DIR/bundle

A bundle is a directory (format ``hantr-bundle``, version
:data:`hantr_rl.contract.FORMAT_VERSION`):

- ``contract.json``: what the robot's runtime must reproduce: the task's
  :class:`hantr_rl.contract.Contract` (``Locomotion.contract``: the control period, the home
  pose, the joint clip, the observation's segments, the action mode and scale, the command
  ranges, the gait clock, the bus schedule) in its JSON form, with the library versions and the
  policy files;
- ``policy.npz``: the actor MLP with observation normalisation folded in: ``obs_mean``,
  ``obs_std``, ``W0, b0, W1, b1, ...`` and ``activation`` ("elu" | "tanh" | "relu"); with
  ``x = (obs - obs_mean) / obs_std``, ``h_{k+1} = act(h_k @ W_k + b_k)`` for every layer but the
  last, which is linear; its output is the deterministic action (the Gaussian's mean, before
  the env's clip to [-1, 1]). ``W_k`` has shape (in, out).
- ``policy.onnx``: the same function, input ``"obs"`` float32 (B, N), output ``"actions"``
  (B, A): ``torch.onnx.export`` of rsl_rl's actor, or built from the npz weights with the
  ``onnx`` helper API for Brax runs.
- ``threshold_model.npz`` (when the run fitted one): learned strike thresholds for the tripod
  gait (:class:`hantr_rl.thresholds.ThresholdModel`), named by the contract's
  ``threshold_model``; ``hantr-deploy --gait tripod --thresholds BUNDLE`` walks with them.
- ``strike_detector.npz`` (when the run fitted one): the learned strike detector
  (:class:`hantr_rl.strike_detector.StrikeDetector`), named by the contract's
  ``strike_detector``; ``hantr-deploy --gait tripod --detector BUNDLE`` walks with it, and
  ``--policy BUNDLE --detector BUNDLE`` runs it under a residual policy's gait.

Every number in the contract comes from the run's own task object (``Locomotion``), never from a
second copy. The bundle is built in a temporary directory beside the target and renamed into
place, so a reader never sees a partial bundle.

The numpy policy, the ONNX writer and the contract need only numpy (and onnx); loading a run
imports the simulator's task and the training modules (:mod:`training.rundir`,
:mod:`training.rsl` or :mod:`training.brax_ppo`) where it happens, all below this module.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import platform
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

import hantr_rl
from hantr_rl import strike_detector
from hantr_rl.contract import CONTRACT_FILE

NUMPY_FILE = "policy.npz"
ONNX_FILE = "policy.onnx"
THRESHOLD_FILE = "threshold_model.npz"
"""The run's learned strike thresholds (:mod:`training.strikes`), copied as is."""
CALIBRATION_FILE = "servo_calibration.json"
"""The run's servo calibration (``env.servo_params``) in its bundle, copied as is."""
DETECTOR_FILE = strike_detector.DETECTOR_FILE
"""The run's learned strike detector (:mod:`training.detectors`), copied as is."""
ONNX_OPSET = 18


# --------------------------------------------------------------------------------------------
# The numpy policy (the reference evaluator of policy.npz)
# --------------------------------------------------------------------------------------------


def _act(name: str, x: np.ndarray) -> np.ndarray:
    if name == "elu":
        return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))
    if name == "tanh":
        return np.tanh(x)
    if name == "relu":
        return np.maximum(x, 0.0)
    raise ValueError(f"unknown activation {name!r}; expected elu, tanh or relu")


def mlp_forward(weights: dict[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """Evaluate ``policy.npz`` contents on observations (B, N) -> actions (B, A), float64."""
    x = (np.asarray(obs, np.float64) - weights["obs_mean"]) / weights["obs_std"]
    n = sum(1 for k in weights if k.startswith("W"))
    act = str(np.asarray(weights["activation"]))
    for k in range(n):
        x = x @ weights[f"W{k}"] + weights[f"b{k}"]
        if k < n - 1:
            x = _act(act, x)
    return x


# --------------------------------------------------------------------------------------------
# Weights out of each algorithm
# --------------------------------------------------------------------------------------------


def rsl_weights(actor: Any) -> dict[str, np.ndarray]:
    """``policy.npz`` arrays of an rsl_rl ``MLPModel`` actor (normaliser folded in)."""
    import torch

    n_in = actor.obs_dim
    if actor.obs_normalization:
        norm = actor.obs_normalizer
        mean = norm._mean.squeeze(0).detach().double().numpy()
        std = (norm._std.squeeze(0) + norm.eps).detach().double().numpy()
    else:
        mean, std = np.zeros(n_in), np.ones(n_in)
    out: dict[str, np.ndarray] = {"obs_mean": mean, "obs_std": std}
    linears = [m for m in actor.mlp if isinstance(m, torch.nn.Linear)]
    acts = {type(m).__name__.lower() for m in actor.mlp if not isinstance(m, torch.nn.Linear)}
    if len(acts) != 1:
        raise ValueError(f"expected one activation type in the actor, found {sorted(acts)}")
    for k, lin in enumerate(linears):
        out[f"W{k}"] = lin.weight.detach().double().numpy().T.copy()
        out[f"b{k}"] = lin.bias.detach().double().numpy().copy()
    out["activation"] = np.array(acts.pop())
    return out


def brax_weights(params: Any, activation: str, normalized: bool) -> dict[str, np.ndarray]:
    """``policy.npz`` arrays of Brax PPO ``(normalizer, policy, value)`` parameters."""
    from training.brax_ppo import ACTOR_OBS_KEY

    normalizer, policy = params[0], params[1]["params"]
    hidden = policy["MLP_0"]
    names = sorted(hidden, key=lambda s: int(s.split("_")[-1]))
    layers = [hidden[n] for n in names] + [policy["Dense_0"]]
    n_in = np.shape(layers[0]["kernel"])[0]
    if normalized:
        mean = np.asarray(normalizer.mean[ACTOR_OBS_KEY], np.float64)
        std = np.asarray(normalizer.std[ACTOR_OBS_KEY], np.float64)
    else:
        mean, std = np.zeros(n_in), np.ones(n_in)
    out: dict[str, np.ndarray] = {"obs_mean": mean, "obs_std": std}
    for k, layer in enumerate(layers):
        out[f"W{k}"] = np.asarray(layer["kernel"], np.float64)
        out[f"b{k}"] = np.asarray(layer["bias"], np.float64)
    out["activation"] = np.array(activation)
    return out


# --------------------------------------------------------------------------------------------
# ONNX
# --------------------------------------------------------------------------------------------


def onnx_from_weights(weights: dict[str, np.ndarray], path: str | Path) -> None:
    """Write ``policy.onnx`` computing :func:`mlp_forward` (float32) with the onnx helper API."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n = sum(1 for k in weights if k.startswith("W"))
    act = str(np.asarray(weights["activation"]))
    op = {"elu": "Elu", "tanh": "Tanh", "relu": "Relu"}[act]
    n_in, n_out = weights["W0"].shape[0], weights[f"W{n - 1}"].shape[1]
    inits = [
        numpy_helper.from_array(weights["obs_mean"].astype(np.float32), "obs_mean"),
        numpy_helper.from_array(weights["obs_std"].astype(np.float32), "obs_std"),
    ]
    nodes = [
        helper.make_node("Sub", ["obs", "obs_mean"], ["centred"]),
        helper.make_node("Div", ["centred", "obs_std"], ["h0"]),
    ]
    for k in range(n):
        inits += [
            numpy_helper.from_array(weights[f"W{k}"].astype(np.float32), f"W{k}"),
            numpy_helper.from_array(weights[f"b{k}"].astype(np.float32), f"b{k}"),
        ]
        lin = "actions" if k == n - 1 else f"z{k}"
        nodes.append(helper.make_node("Gemm", [f"h{k}", f"W{k}", f"b{k}"], [lin]))
        if k < n - 1:
            kw = {"alpha": 1.0} if op == "Elu" else {}
            nodes.append(helper.make_node(op, [lin], [f"h{k + 1}"], **kw))
    graph = helper.make_graph(
        nodes,
        "hantr_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", n_in])],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["batch", n_out])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)])
    model.ir_version = min(model.ir_version, 10)  # readable by older onnxruntime on the robot
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def onnx_from_rsl(actor: Any, path: str | Path) -> None:
    """Write ``policy.onnx`` with ``torch.onnx.export`` of rsl_rl's ONNX view of the actor.

    torch 2.13's exporter is the ``torch.export`` based one (it needs ``onnxscript``); the
    weights are stored inside the file (``external_data=False``) so that the bundle stays three
    files, and the batch axis is dynamic.
    """
    import inspect

    import torch

    # rsl-rl-lib 5.5.1 requires as_onnx(verbose); 5.5.2 dropped the argument (and the prints).
    quiet = {"verbose": False} if "verbose" in inspect.signature(actor.as_onnx).parameters else {}
    module = actor.as_onnx(**quiet).to("cpu").eval()
    with _quiet():  # the exporter reports its stages on stdout
        torch.onnx.export(
            module,
            module.get_dummy_inputs(),
            str(path),
            input_names=module.input_names,
            output_names=module.output_names,
            dynamic_shapes=({0: torch.export.Dim("batch")},),
            opset_version=ONNX_OPSET,
            dynamo=True,
            external_data=False,
            verbose=False,
        )


def _quiet() -> Any:
    import contextlib
    import io

    return contextlib.redirect_stdout(io.StringIO())


# --------------------------------------------------------------------------------------------
# The contract
# --------------------------------------------------------------------------------------------


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def contract(task: Any, algorithm: str, obs_size: int, action_size: int) -> dict[str, Any]:
    """The ``contract.json`` of a policy trained on ``task`` (an envs.locomotion.Locomotion)."""
    c = task.contract
    if c.observation_size != obs_size or c.action_size != action_size:
        raise ValueError(
            f"the policy maps {obs_size} observations to {action_size} actions but the task's"
            f" contract has {c.observation_size} and {c.action_size}: the run and the task"
            " config disagree"
        )
    versions = {"hantr_rl": hantr_rl.__version__, "python": platform.python_version()}
    libs = ("torch", "rsl-rl-lib") if algorithm == "rsl_rl" else ("jax", "brax")
    versions.update({name: _version(name) for name in libs})
    files = {"onnx": ONNX_FILE, "numpy": NUMPY_FILE}
    return dataclasses.replace(c, versions=versions, policy_files=files).to_json()


# --------------------------------------------------------------------------------------------
# Runs -> bundles
# --------------------------------------------------------------------------------------------


def training_policy(
    run_dir: str | Path, checkpoint: int | None = None
) -> tuple[Any, Any, dict[str, np.ndarray]]:
    """A run's policy: ``(cfg, training-time policy fn, npz weights)``.

    The policy function maps observations (B, N) float32 numpy to actions (B, A) numpy exactly
    as the training code evaluates it (torch module, or Brax's deterministic ``make_policy``).

    Args:
        run_dir: the run directory.
        checkpoint: completed iterations of the checkpoint to load; ``None`` for the latest.

    Raises:
        FileNotFoundError: no such checkpoint (the message lists those there are).
    """
    from envs.locomotion import Locomotion
    from training.rundir import checkpoints, latest_checkpoint, load_run_config

    cfg = load_run_config(run_dir)
    task = Locomotion(cfg.env)
    sizes = task.observation_size()
    if checkpoint is None:
        _, path = latest_checkpoint(run_dir)
    else:
        found = dict(checkpoints(run_dir))
        if checkpoint not in found:
            raise FileNotFoundError(
                f"{run_dir} has no checkpoint after {checkpoint} iterations; it has {sorted(found)}"
            )
        path = found[checkpoint]
    if cfg.algorithm == "rsl_rl":
        import torch
        from tensordict import TensorDict

        from training.rsl import load_actor

        actor = load_actor(path, cfg, sizes)

        def fn(obs: np.ndarray) -> np.ndarray:
            o = torch.as_tensor(np.asarray(obs, np.float32))
            td = TensorDict(
                {"policy": o, "critic": torch.zeros(len(o), sizes["privileged_state"])},
                batch_size=[len(o)],
            )
            with torch.inference_mode():
                return actor(td).numpy()

        fn.actor = actor  # type: ignore[attr-defined]
        return cfg, fn, rsl_weights(actor)

    import jax

    from training.brax_ppo import load_params, make_inference

    _, params = load_params(path)
    policy = make_inference(cfg, sizes, task.action_size)(params, deterministic=True)
    jpolicy = jax.jit(policy)

    def bfn(obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, np.float32)
        full = {"state": o, "privileged_state": np.zeros((len(o), sizes["privileged_state"]))}
        return np.asarray(jpolicy(full, jax.random.PRNGKey(0))[0])

    return cfg, bfn, brax_weights(params, cfg.policy.activation, cfg.policy.obs_normalization)


def export_run(run_dir: str | Path, out: str | Path | None = None, overwrite: bool = False) -> Path:
    """Write the bundle of a run's latest checkpoint to ``out`` (default ``RUN_DIR/bundle``).

    Raises:
        FileExistsError: ``out`` exists and ``overwrite`` is false.
    """
    from envs.locomotion import Locomotion

    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "bundle"
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; remove it or pass overwrite=True")
    cfg, fn, weights = training_policy(run_dir)
    task = Locomotion(cfg.env)
    n_in, n_out = weights["W0"].shape[0], weights[f"W{sum(k[0] == 'W' for k in weights) - 1}"]
    n_out = n_out.shape[1]
    doc = contract(task, cfg.algorithm, n_in, n_out)
    doc["algorithm"] = cfg.algorithm
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    try:
        np.savez(tmp / NUMPY_FILE, **weights)
        if cfg.algorithm == "rsl_rl":
            onnx_from_rsl(fn.actor, tmp / ONNX_FILE)
        else:
            onnx_from_weights(weights, tmp / ONNX_FILE)
        for name, key in ((THRESHOLD_FILE, "threshold_model"), (DETECTOR_FILE, "strike_detector")):
            if (run_dir / name).is_file():  # fitted by train.py after the policy
                shutil.copyfile(run_dir / name, tmp / name)
                doc[key] = name
        if cfg.env.servo_params is not None:  # what the policy was trained on goes with it
            # (the run's config read it already: a file that has gone stops training_policy)
            shutil.copyfile(cfg.env.servo_params, tmp / CALIBRATION_FILE)
            doc["servo_calibration"] = CALIBRATION_FILE
        (tmp / CONTRACT_FILE).write_text(json.dumps(doc, indent=2) + "\n")
        if out.exists():
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old."))
            out.rename(old / out.name)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m training.export RUN_DIR [--out DIR]``."""
    parser = argparse.ArgumentParser(description="Export a training run as a deployable bundle.")
    parser.add_argument("run_dir")
    parser.add_argument("--out", default=None, help="bundle directory (default RUN_DIR/bundle)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing bundle")
    args = parser.parse_args(argv)
    from hantr_rl.config import ConfigError
    from training.checkpoints import CheckpointError

    try:
        out = export_run(args.run_dir, args.out, overwrite=args.overwrite)
    except (FileNotFoundError, FileExistsError, CheckpointError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"bundle written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
