"""Typed, frozen run configurations, their JSON form and command-line overrides.

A run is described by one `Config` (data, agent, rollout, optimisation). Presets live in
`egp_jax/presets.py` as named `dataclasses.replace` variants; `--set a.b=value` overrides
any field. Configs round-trip through JSON exactly (`to_json` / `from_json`), which is how a
run folder records what produced it.
"""
from __future__ import annotations

import dataclasses
import enum
import json
import types
import typing
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from egp_jax.agent.networks import AgentConfig, PolicyKind
from egp_jax.agent.rollout import RolloutConfig
from egp_jax.agent.supervision import Supervision
from egp_jax.env.dataset import DataConfig
from egp_jax.planning.planner import PlannerConfig, PoolNorm

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": nn.relu, "gelu": nn.gelu, "tanh": nn.tanh, "silu": nn.silu,
}


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    learning_rate: float = 1e-4
    grad_clip_norm: float = 1.0
    weight_decay: float = 0.0


@dataclasses.dataclass(frozen=True)
class Config:
    """One training/evaluation run."""

    name: str = "synth"
    data: DataConfig = DataConfig()
    agent: AgentConfig = AgentConfig()
    rollout: RolloutConfig = RolloutConfig()
    optim: OptimConfig = OptimConfig()
    batch_size: int = 64
    eval_batch_size: int = 128
    num_iterations: int = 3000
    eval_every: int = 500
    log_every: int = 50
    checkpoint_every: int = 500
    max_checkpoints: int = 2
    seed: int = 0
    devices: int = 1  # data-parallel devices (0 = all visible)
    # The validation metric (a summary key of the score split) that picks the best checkpoint:
    # SPL for R2R-style goal reaching, nDTW for R4R, whose paths are judged by their fidelity.
    select_metric: str = "spl"


def _encode(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _encode(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (type, np.dtype)) and _is_dtype(value):
        return np.dtype(value).name
    if callable(value):
        for name, fn in ACTIVATIONS.items():
            if fn is value:
                return name
        raise ValueError(f"cannot serialise callable {value!r}; register it in egp_jax.config.ACTIVATIONS")
    if isinstance(value, tuple):
        return list(value)
    return value


def _is_dtype(value: Any) -> bool:
    try:
        np.dtype(value)
    except TypeError:
        return False
    return True


def to_dict(config: Config) -> dict:
    return _encode(config)


def flatten(config: Config) -> dict[str, Any]:
    """Every field as `{"a.b.c": value}` (the JSON form's leaves, keyed by dotted path)."""
    out: dict[str, Any] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        else:
            out[prefix[:-1]] = node

    walk(to_dict(config), "")
    return out


def to_json(config: Config) -> str:
    return json.dumps(to_dict(config), indent=2, sort_keys=True)


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _decode(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _decode(args[0], value, where)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected an object for {tp.__name__}")
        hints = _field_types(tp)
        names = {f.name for f in dataclasses.fields(tp)}
        unknown = set(value) - names
        if unknown:
            raise ValueError(f"{where}: unknown fields {sorted(unknown)} for {tp.__name__}; valid: {sorted(names)}")
        return tp(**{
            k: jnp.dtype(v) if k.endswith("dtype") and isinstance(v, str) else _decode(hints[k], v, f"{where}.{k}")
            for k, v in value.items()
        })
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ValueError(f"{where}: {value!r} is not one of {[m.value for m in tp]}") from None
    if origin is tuple:
        (inner, *_rest) = typing.get_args(tp)
        return tuple(_decode(inner, v, where) for v in value)
    if origin is Callable or (origin is not None and getattr(origin, "__name__", "") == "Callable"):
        if value not in ACTIVATIONS:
            raise ValueError(f"{where}: unknown activation {value!r}; valid: {sorted(ACTIVATIONS)}")
        return ACTIVATIONS[value]
    if tp is float:
        return float(value)
    if tp is int:
        if isinstance(value, bool) or int(value) != value:
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true/false, got {value!r}")
        return value
    return value


def from_dict(data: dict) -> Config:
    return _decode(Config, data, "config")


def from_json(text: str) -> Config:
    return from_dict(json.loads(text))


def _parse_scalar(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # a bare string such as a path or an enum value


def override(config: Config, assignments: list[str]) -> Config:
    """Applies `a.b.c=value` assignments (values parsed as JSON, else as strings).

    Raises:
      ValueError: an unknown field (listing the valid ones) or a value of the wrong type.
    """
    data = to_dict(config)
    for item in assignments:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like field.path=value")
        path, raw = item.split("=", 1)
        node = data
        keys = path.split(".")
        for k in keys[:-1]:
            if not isinstance(node.get(k), dict):
                raise ValueError(f"override {item!r}: {k!r} is not a config section (valid: {sorted(node)})")
            node = node[k]
        if keys[-1] not in node:
            raise ValueError(f"override {item!r}: unknown field {keys[-1]!r} (valid: {sorted(node)})")
        node[keys[-1]] = _parse_scalar(raw)
    return from_dict(data)


__all__ = [
    "ACTIVATIONS", "AgentConfig", "Config", "DataConfig", "OptimConfig", "PlannerConfig", "PolicyKind",
    "PoolNorm", "RolloutConfig", "Supervision", "flatten", "from_dict", "from_json", "override", "to_dict", "to_json",
]
