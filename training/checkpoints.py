"""Checkpoint files that load without running code, and the one-off upgrade of older ones.

A run directory may come from anyone, so loading its checkpoints must not execute what they
carry. Python's pickle (and ``torch.load(weights_only=False)``, which is pickle) calls whatever
the file names while it loads. Both formats here load with readers that build only data:

- rsl_rl, ``checkpoints/model_<k>.pt``: ``torch.save`` of tensors, numbers, strings and plain
  containers only, read with ``torch.load(weights_only=True)``. rsl_rl's models and optimizer
  are such already; the backend's state (numpy arrays, a ``GaitState`` named tuple, Python
  numbers) is stored by :func:`tree_to_torch` as a JSON description of its tree and tensors.
- Brax, ``checkpoints/params_<k>.npz``: the ``(normalizer, policy, value)`` arrays and a JSON
  description of their tree in one ``.npz``, read with ``np.load(allow_pickle=False)``
  (:func:`save_brax_params`, :func:`load_brax_params`).

Both describe a tree the same way (:func:`pack_tree`); the reader (:func:`unpack_tree`) builds
containers, arrays, numbers and the few classes it is given by name (``GaitState``; Brax's
``RunningStatisticsState`` and ``UInt64``), from their fields, and nothing else.

Runs of earlier versions wrote ``model_<k>.pt`` with pickled numpy objects and
``params_<k>.pkl`` with pickle. Loading one raises :class:`CheckpointError`, which says so. For a
file one trusts (one's own run), ``python -m training.checkpoints --trust PATH``
unpickles it once and rewrites it in the safe format (``params_<k>.pkl`` becomes
``params_<k>.npz``, the original kept as ``params_<k>.pkl.pickle-backup``).
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import pickle
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from hantr_rl.atomic import atomic_path
from hantr_rl.gait import GaitState
from training.rundir import CHECKPOINT_DIR

__all__ = [
    "BRAX_FORMAT",
    "ENV_STATE_TYPES",
    "CheckpointError",
    "load_brax_params",
    "load_torch",
    "main",
    "pack_tree",
    "save_brax_params",
    "tree_from_torch",
    "tree_to_torch",
    "unpack_tree",
    "upgrade",
]

BRAX_FORMAT: Final = "hantr-brax-params-1"
"""``__format__`` of a Brax parameter file: its layout, checked on load."""
ENV_STATE_TYPES = (GaitState,)
"""The classes in the rsl_rl backend's ``state_dict`` (the residual gait's state), by name in a
checkpoint; loading builds no other."""
_BACKUP_SUFFIX: Final = ".pickle-backup"
_UPGRADE: Final = "python -m training.checkpoints --trust"


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded safely; the message says why and what to do."""


def _pickled(path: Path, what: str) -> CheckpointError:
    return CheckpointError(
        f"{path} is {what}: loading it means unpickling it, and a pickle runs whatever code the "
        "file carries, so hantr-rl does not. If you trust the file (it comes from your own run),"
        f" rewrite it once in the safe format with: {_UPGRADE} {path}"
    )


# --------------------------------------------------------------------------------------------
# Trees of arrays as a JSON description plus named arrays
# --------------------------------------------------------------------------------------------
def pack_tree(tree: Any, types: Sequence[type] = ()) -> tuple[str, dict[str, np.ndarray]]:
    """``tree`` as a JSON description and its arrays, which loading turns back into ``tree``.

    Dicts (string keys), tuples and lists are described as such, ``None``, Python numbers and
    strings inline; every other leaf becomes a numpy array (dtype kept) under a key ``a<n>``. Named
    tuples and dataclasses (Brax's flax structs) must be among ``types``: they are stored by
    class name and field, and :func:`unpack_tree` builds only the classes it is given.

    Raises:
        TypeError: a named tuple or dataclass not in ``types``, or a leaf that is no array.
    """
    registry = {cls.__name__: cls for cls in types}
    arrays: dict[str, np.ndarray] = {}

    def encode(node: Any) -> Any:
        if isinstance(node, Mapping):
            return {"dict": {str(k): encode(v) for k, v in node.items()}}
        is_record = hasattr(node, "_fields") or (
            dataclasses.is_dataclass(node) and not isinstance(node, type)
        )
        if is_record:
            name = type(node).__name__
            if registry.get(name) is not type(node):
                raise TypeError(f"cannot store a {type(node).__qualname__}: not in {list(types)}")
            return {"type": name, **_record_fields(node, encode)}
        if isinstance(node, (tuple, list)):
            return {"tuple" if isinstance(node, tuple) else "list": [encode(v) for v in node]}
        if node is None or (
            isinstance(node, (bool, int, float, str)) and not isinstance(node, enum.Enum)
        ):
            return {"value": node}
        array = np.array(node)
        if array.dtype == object:  # np.savez would pickle it, and loading would refuse it
            raise TypeError(f"cannot store a {type(node).__qualname__} as an array")
        key = f"a{len(arrays)}"
        arrays[key] = array
        return {"array": key}

    return json.dumps(encode(tree)), arrays


def _record_fields(node: Any, encode: Any) -> dict[str, Any]:
    """A named tuple's or dataclass's fields, encoded.

    A dataclass's static fields (not pytree nodes, e.g. Brax's normaliser ``mode``) are kept
    apart, as plain numbers.
    """
    if hasattr(node, "_fields"):
        return {"fields": {k: encode(v) for k, v in node._asdict().items()}, "static": {}}
    fields, static = {}, {}
    for f in dataclasses.fields(node):
        value = getattr(node, f.name)
        if f.metadata.get("pytree_node", True):
            fields[f.name] = encode(value)
        else:
            static[f.name] = value.value if isinstance(value, enum.Enum) else value
    return {"fields": fields, "static": static}


def unpack_tree(
    description: str, arrays: Mapping[str, np.ndarray], types: Sequence[type] = ()
) -> Any:
    """The tree :func:`pack_tree` described; builds no class but ``types`` and containers.

    Raises:
        CheckpointError: the description names a class not in ``types``, or is malformed.
    """
    registry = {cls.__name__: cls for cls in types}

    def decode(desc: Any) -> Any:
        kind = next(iter(desc), None) if isinstance(desc, dict) else None
        if kind == "array" and desc["array"] in arrays:
            return np.asarray(arrays[desc["array"]])
        if kind == "value":
            return desc["value"]
        if kind == "dict":
            return {k: decode(v) for k, v in desc["dict"].items()}
        if kind in ("tuple", "list"):
            items = [decode(v) for v in desc[kind]]
            return tuple(items) if kind == "tuple" else items
        if kind == "type" and desc["type"] in registry:
            cls = registry[desc["type"]]
            kwargs = {k: decode(v) for k, v in desc["fields"].items()}
            if desc["static"]:
                defaults = {f.name: f.default for f in dataclasses.fields(cls)}
                for k, v in desc["static"].items():
                    default = defaults.get(k)
                    kwargs[k] = type(default)(v) if isinstance(default, enum.Enum) else v
            return cls(**kwargs)
        raise CheckpointError(f"unknown entry in a checkpoint's tree: {str(desc)[:80]}")

    try:
        return decode(json.loads(description))
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"malformed checkpoint tree: {exc}") from exc


# --------------------------------------------------------------------------------------------
# rsl_rl: torch files of tensors and plain containers
# --------------------------------------------------------------------------------------------
def tree_to_torch(tree: Any, types: Sequence[type] = ()) -> dict[str, Any]:
    """``tree`` as ``{"tree": JSON, "arrays": {key: tensor}}``, for ``torch.save``.

    What ``torch.load(weights_only=True)`` reads back; :func:`tree_from_torch` inverts it.
    """
    import torch

    description, arrays = pack_tree(tree, types)
    return {"tree": description, "arrays": {k: torch.from_numpy(v) for k, v in arrays.items()}}


def tree_from_torch(packed: Mapping[str, Any], types: Sequence[type] = ()) -> Any:
    """The tree of :func:`tree_to_torch`, its arrays numpy again (dtypes kept)."""
    try:
        arrays = {k: t.numpy() for k, t in packed["arrays"].items()}
        return unpack_tree(packed["tree"], arrays, types)
    except (KeyError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"the checkpoint's backend state is not packed: {exc}") from exc


def load_torch(path: str | Path, map_location: str | None = None) -> dict[str, Any]:
    """A ``model_<k>.pt`` of this version, loaded with ``torch.load(weights_only=True)``.

    Raises:
        CheckpointError: the file needs more than tensors and plain containers (an earlier
            version's checkpoint, or a file that is not a checkpoint).
    """
    import torch

    path = Path(path)
    try:
        return torch.load(path, weights_only=True, map_location=map_location)
    except pickle.UnpicklingError as exc:
        what = "not a checkpoint of this version (it pickles Python objects)"
        raise _pickled(path, what) from exc


# --------------------------------------------------------------------------------------------
# Brax: arrays and a JSON tree in one .npz
# --------------------------------------------------------------------------------------------
def _brax_types() -> tuple[type, ...]:
    """The only classes a Brax parameter file may name (built from their fields)."""
    from brax.training import types
    from brax.training.acme import running_statistics

    return (running_statistics.RunningStatisticsState, types.UInt64)


def save_brax_params(path: str | Path, params: Any, iteration: int) -> None:
    """Write Brax's ``(normalizer, policy, value)`` and the completed iterations atomically."""
    import jax

    description, arrays = pack_tree(jax.tree.map(np.asarray, params), _brax_types())
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(
            f,
            __format__=np.array(BRAX_FORMAT),
            __tree__=np.array(description),
            __iteration__=np.array(iteration),
            **arrays,
        )


def load_brax_params(path: str | Path) -> tuple[int, Any]:
    """``(completed iterations, (normalizer, policy, value))`` of :func:`save_brax_params`.

    Raises:
        CheckpointError: an earlier version's pickled ``params_<k>.pkl``, or not such a file.
    """
    path = Path(path)
    if path.suffix == ".pkl":
        raise _pickled(path, "a Brax checkpoint of an earlier version, written with pickle")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "__format__" not in z.files or str(z["__format__"]) != BRAX_FORMAT:
                raise CheckpointError(f"{path} is not a {BRAX_FORMAT} file")
            arrays = {k: z[k] for k in z.files}
    except CheckpointError:
        raise
    except ValueError as exc:  # np.load: "Object arrays cannot be loaded when allow_pickle=False"
        raise _pickled(path, "not a Brax checkpoint of this version") from exc
    tree = unpack_tree(str(arrays["__tree__"]), arrays, _brax_types())
    return int(arrays["__iteration__"]), tree


# --------------------------------------------------------------------------------------------
# Upgrading a trusted checkpoint of an earlier version
# --------------------------------------------------------------------------------------------
def upgrade(path: str | Path) -> Path:
    """Rewrite a *trusted* earlier-version checkpoint in the safe format; returns the new file.

    This unpickles ``path``, which runs any code it carries: call it only on files you trust.
    ``model_<k>.pt`` is rewritten in place; ``params_<k>.pkl`` becomes ``params_<k>.npz`` and
    the original is renamed ``params_<k>.pkl.pickle-backup`` (so only the new file counts as
    the run's checkpoint). A file that loads safely already is left as it is.
    """
    path = Path(path)
    if path.suffix == ".pkl":
        with open(path, "rb") as f:
            state = pickle.load(f)  # trusted by the caller
        new = path.with_suffix(".npz")
        save_brax_params(new, state["params"], state["iteration"])
        path.rename(path.with_name(path.name + _BACKUP_SUFFIX))
        return new
    try:
        load_torch(path)
        return path
    except CheckpointError:
        pass
    import torch

    state = torch.load(path, weights_only=False, map_location="cpu")  # trusted by the caller
    state["env_state"] = tree_to_torch(state["env_state"], ENV_STATE_TYPES)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    load_torch(path)  # what it wrote loads safely
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m training.checkpoints --trust PATH...``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m training.checkpoints",
        description="Rewrite checkpoints of an earlier hantr-rl (pickled) in the format that "
        "loads without running code. Unpickling runs the code a file carries: only for files "
        "you trust.",
    )
    parser.add_argument(
        "--trust",
        action="store_true",
        required=True,
        help="confirm that you trust these files (they are unpickled once)",
    )
    parser.add_argument("paths", nargs="+", type=Path, help="checkpoint files or run directories")
    args = parser.parse_args(argv)
    files: list[Path] = []
    for p in args.paths:
        if p.is_dir():
            folder = p / CHECKPOINT_DIR if (p / CHECKPOINT_DIR).is_dir() else p
            files += sorted([*folder.glob("model_*.pt"), *folder.glob("params_*.pkl")])
        elif p.is_file():
            files.append(p)
        else:
            print(f"error: {p} does not exist", file=sys.stderr)
            return 2
    for f in files:
        print(f"{f} -> {upgrade(f)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
