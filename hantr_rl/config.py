"""Typed, validated configuration trees built from frozen dataclasses.

A configuration is a frozen dataclass whose fields are scalars, tuples or nested config
dataclasses. This module turns plain mappings (from YAML or ``key=value`` overrides) into such
trees and back, and rejects what does not fit with an error that names the key and lists what is
valid. Configs are immutable: every update returns a new tree, the caller's is never mutated.

    cfg = override(default_config(), {"reward.tracking_lin_vel": 2.0, "ctrl_dt": 0.04})
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

C = TypeVar("C")


class ConfigError(ValueError):
    """A configuration key or value is invalid; the message says which and what is valid."""


def to_dict(cfg: Any) -> dict[str, Any]:
    """A nested plain ``dict`` of ``cfg`` (tuples become lists), e.g. for YAML or JSON."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            v = to_dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


def from_dict(cls: type[C], data: Mapping[str, Any], *, base: C | None = None, path: str = "") -> C:
    """Build a ``cls`` config from a nested mapping; missing keys keep ``base``'s (or defaults).

    Raises:
        ConfigError: for an unknown key (listing the valid ones) or a value of the wrong type.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or 'config'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f" in '{path}'" if path else ""
        raise ConfigError(
            f"unknown config key{'s' if len(unknown) > 1 else ''} {unknown}{where}; "
            f"valid keys: {sorted(fields)}"
        )
    base = base if base is not None else cls()
    values = {}
    for name, value in data.items():
        key = f"{path}.{name}" if path else name
        current = getattr(base, name)
        if dataclasses.is_dataclass(current):
            values[name] = from_dict(type(current), value, base=current, path=key)
        else:
            values[name] = _coerce(key, value, hints[name])
    try:
        return dataclasses.replace(base, **values)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{path or 'config'}: {e}") from e


def override(cfg: C, overrides: Mapping[str, Any]) -> C:
    """A copy of ``cfg`` with dotted-path overrides, ``{"reward.torques": -1e-4}``."""
    nested: dict[str, Any] = {}
    for dotted, value in overrides.items():
        node = nested
        parts = dotted.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"'{dotted}' conflicts with another override")
        node[parts[-1]] = value
    return from_dict(type(cfg), nested, base=cfg)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """Parse ``key=value`` strings; values are YAML scalars or lists (``a.b=[1, 2]``)."""
    import yaml

    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like key=value, e.g. ctrl_dt=0.04")
        out[key.strip()] = yaml.safe_load(raw)
    return out


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """Check ``value`` against the field's type hint, converting only lossless cases."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(hint):
            try:
                return _coerce(key, value, option)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: {value!r} matches none of {hint}")
    if hint is type(None):
        if value is None:
            return None
        raise ConfigError(f"{key}: expected None, got {value!r}")
    if origin is typing.Literal:
        if value in typing.get_args(hint):
            return value
        raise ConfigError(f"{key}: {value!r} is not one of {list(typing.get_args(hint))}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{key}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
        return tuple(
            _coerce(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected an integer, got {value!r}")
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    raise ConfigError(f"{key}: unsupported config type {hint}")
