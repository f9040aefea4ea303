"""Exported policy bundles on the robot: load, validate, evaluate the policy.

A bundle is a directory written by :mod:`training.export`:

* ``contract.json``: the sim-to-real contract (:mod:`hantr_rl.contract` owns its JSON form, its
  version and its validation: ``{"format": "hantr-bundle", "format_version": 1, "versions",
  "control_period" [s], "bus_schedule", "servo_ids" (0..23: observations and actions are in
  servo ID order), "default_pose", "joint_lower", "joint_upper" (24 [rad]), "observation":
  {"size", "segments": [{"name", "size", "scale", "description"}]}, "action": {"mode", "size",
  "scale", "clip"}, "command": {"max_speed" [m/s], "max_yaw_rate" [rad/s]}, "gait_phase":
  {"frequency" [Hz]}, "gait" (``residual`` only), "threshold_model", "strike_detector",
  "servo_calibration", "policy": {"onnx", "numpy"}}``). The bus schedule is when the simulator
  wrote each goal and read each joint (:meth:`deploy.schedule.BusSchedule.to_json`);
  ``hantr-deploy`` runs the same one;
* ``policy.npz``: the actor MLP with the observation normalisation folded in: ``obs_mean``,
  ``obs_std``, ``W0, b0, W1, b1, ...`` (``W`` shaped (in, out)) and ``activation`` ("elu",
  "tanh" or "relu"); the last layer is linear and gives the action mean;
* ``policy.onnx``: the same network, input ``obs`` float32 (B, N), output ``actions`` (B, A).

:func:`load_bundle` reads and checks all of it; the policy is evaluated with onnxruntime when
importable, else with :class:`NumpyPolicy`. A contract of a format version this code does not
read, an unknown segment, a missing file: each is a :class:`BundleError` that says what to fix.
:class:`deploy.controllers.PolicyController` runs a bundle on the robot.

numpy (and optionally onnxruntime) only: this runs on the robot.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Protocol

import numpy as np

from hantr_rl import contract as sim2real
from hantr_rl.contract import CONTRACT_FILE, Contract, ContractError

from .schedule import BusSchedule

PRETRAINED: Final = Path(__file__).resolve().parent / "pretrained" / "default"
"""The default ``python train.py`` run's bundle, committed in the repository and shipped with the
package (``hantr-deploy --policy deploy/pretrained/default``): a policy to try on the robot, the
virtual robot and the benchmark without training first. ``tests/test_pretrained.py`` walks it."""

ACTIVATIONS: Final[dict[str, Callable[[np.ndarray], np.ndarray]]] = {
    "elu": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))),
    "tanh": np.tanh,
    "relu": lambda x: np.maximum(x, 0.0),
}


class BundleError(ContractError):
    """A bundle that cannot be used; the message names the file and what to fix."""


def parse_contract(data: Mapping[str, Any]) -> Contract:
    """Validate a ``contract.json`` document (the parsed JSON) and return it typed.

    :func:`hantr_rl.contract.parse`, with the bus schedule built as
    :class:`deploy.schedule.BusSchedule`.

    Raises:
        BundleError: saying which field is wrong and what to do.
    """
    try:
        return sim2real.parse(data, schedule_from_json=BusSchedule.from_json)
    except ContractError as exc:
        raise BundleError(str(exc)) from exc


# --------------------------------------------------------------------------------------------
# Policy evaluators
# --------------------------------------------------------------------------------------------
class Policy(Protocol):
    """Maps observations (N,) or (B, N) to action means (A,) or (B, A), float32."""

    backend: str

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action means."""
        ...


class NumpyPolicy:
    """The MLP of ``policy.npz`` in numpy: ``((obs - mean) / std) -> [W x + b, act]* -> W x + b``.

    Args:
        path: the ``.npz`` file.
    """

    backend = "numpy"

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise BundleError(
                f"{path}: cannot read the numpy policy ({exc}); re-export it"
            ) from exc
        for key in ("obs_mean", "obs_std", "W0", "b0", "activation"):
            if key not in arrays:
                raise BundleError(f"{path}: missing array {key!r}; re-export the bundle")
        act = str(np.asarray(arrays["activation"]).reshape(-1)[0])
        if act not in ACTIVATIONS:
            raise BundleError(f"{path}: activation {act!r} is not one of {tuple(ACTIVATIONS)}")
        self.activation = act
        self._act = ACTIVATIONS[act]
        self.layers: list[tuple[np.ndarray, np.ndarray]] = []
        k = 0
        while f"W{k}" in arrays:
            w = np.asarray(arrays[f"W{k}"], dtype=np.float64)
            b = np.asarray(arrays.get(f"b{k}"), dtype=np.float64)
            if w.ndim != 2 or b.shape != (w.shape[1],):
                raise BundleError(f"{path}: W{k} {w.shape} and b{k} {b.shape} do not fit")
            if self.layers and self.layers[-1][0].shape[1] != w.shape[0]:
                raise BundleError(
                    f"{path}: W{k} takes {w.shape[0]} inputs, the layer before"
                    f" gives {self.layers[-1][0].shape[1]}"
                )
            self.layers.append((w, b))
            k += 1
        self.mean = np.asarray(arrays["obs_mean"], dtype=np.float64)
        std = np.asarray(arrays["obs_std"], dtype=np.float64)
        if np.any(~np.isfinite(std)) or np.any(std <= 0):
            raise BundleError(f"{path}: obs_std must be positive and finite")
        self.inv_std = 1.0 / std
        if self.mean.shape != (self.layers[0][0].shape[0],) or std.shape != self.mean.shape:
            raise BundleError(
                f"{path}: obs_mean/obs_std do not match W0's {self.layers[0][0].shape[0]} inputs"
            )
        self.obs_size = self.mean.shape[0]
        self.action_size = self.layers[-1][0].shape[1]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action means of observations (N,) or (B, N)."""
        x = (np.asarray(obs, dtype=np.float64) - self.mean) * self.inv_std
        last = len(self.layers) - 1
        for k, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if k < last:
                x = self._act(x)
        return x.astype(np.float32)


class OnnxPolicy:
    """``policy.onnx`` through onnxruntime (input ``obs`` (B, N) float32, output ``actions``).

    Args:
        path: the ``.onnx`` file.
    """

    backend = "onnxruntime"

    def __init__(self, path: str | Path) -> None:
        import onnxruntime as ort  # Optional on the robot; the caller falls back to numpy.

        options = ort.SessionOptions()
        # One small MLP per cycle: threads cost more than they save on the robot's cores.
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(
                str(path), options, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own exception types
            raise BundleError(f"{path}: onnxruntime cannot load it ({exc}); re-export") from exc
        names = [i.name for i in self.session.get_inputs()]
        if names != ["obs"]:
            raise BundleError(f"{path}: the network's input must be named 'obs', got {names}")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action means of observations (N,) or (B, N)."""
        x = np.asarray(obs, dtype=np.float32)
        batched = x.ndim == 2
        out = self.session.run(["actions"], {"obs": x if batched else x[None]})[0]
        return out if batched else out[0]


@dataclass(frozen=True)
class Bundle:
    """A loaded bundle: its directory, contract and policy evaluator."""

    path: Path
    contract: Contract
    policy: Policy

    @property
    def threshold_file(self) -> Path | None:
        """The learned strike thresholds' file, if the run fitted them."""
        name = self.contract.threshold_model
        return None if name is None else self.path / name

    @property
    def detector_file(self) -> Path | None:
        """The learned strike detector's file, if the run fitted one."""
        name = self.contract.strike_detector
        return None if name is None else self.path / name

    @property
    def calibration_file(self) -> Path | None:
        """The servo calibration the policy was trained on, if the run had one."""
        name = self.contract.servo_calibration
        return None if name is None else self.path / name


def load_bundle(path: str | Path, *, backend: str = "auto") -> Bundle:
    """Read and validate a bundle directory.

    Args:
        path: the bundle directory (holding ``contract.json``).
        backend: ``"auto"`` (onnxruntime when importable and the ONNX file exists, else numpy),
            ``"onnx"`` or ``"numpy"``.

    Raises:
        BundleError: the bundle is incomplete or inconsistent; says what to fix.
    """
    root = Path(path)
    file = root / CONTRACT_FILE
    if not file.is_file():
        raise BundleError(
            f"{root}: no contract.json; point --policy at an exported bundle directory"
        )
    try:
        contract = parse_contract(json.loads(file.read_text()))
    except json.JSONDecodeError as exc:
        raise BundleError(f"{file}: not valid JSON ({exc})") from exc
    if backend not in ("auto", "onnx", "numpy"):
        raise ValueError(f"backend must be 'auto', 'onnx' or 'numpy', got {backend!r}")
    policy: Policy | None = None
    onnx_name = contract.policy_files.get("onnx")
    if backend in ("auto", "onnx") and onnx_name and (root / onnx_name).is_file():
        try:
            policy = OnnxPolicy(root / onnx_name)
        except ImportError:
            if backend == "onnx":
                raise BundleError("onnxruntime is not installed: pip install onnxruntime") from None
    elif backend == "onnx":
        raise BundleError(f"{root}: the contract names no ONNX policy file that exists")
    if policy is None:
        npz = contract.policy_files.get("numpy")
        if not npz or not (root / npz).is_file():
            raise BundleError(f"{root}: the numpy policy {npz!r} named in contract.json is missing")
        policy = NumpyPolicy(root / npz)
    for what, name in (
        ("threshold model", contract.threshold_model),
        ("strike detector", contract.strike_detector),
        ("servo calibration", contract.servo_calibration),
    ):
        if name and not (root / name).is_file():
            raise BundleError(
                f"{root}: the {what} {name!r} named in contract.json is missing; export the "
                "bundle again"
            )
    probe = policy(np.zeros(contract.observation_size, dtype=np.float32))
    if np.shape(probe) != (contract.action_size,):
        raise BundleError(
            f"{root}: the policy maps {contract.observation_size} observations to"
            f" {np.shape(probe)} actions, the contract says {contract.action_size}"
        )
    return Bundle(root, contract, policy)
