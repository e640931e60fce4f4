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
import math
import re
import types
import typing
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from egp_jax.agent.networks import AgentConfig, PolicyKind
from egp_jax.agent.rollout_config import ExecutionConfig, RolloutConfig
from egp_jax.agent.supervision import Supervision
from egp_jax.env.dataset import DataConfig
from egp_jax.errors import ConfigError
from egp_jax.planning.planner import PlannerConfig, PoolNorm

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": nn.relu, "gelu": nn.gelu, "tanh": nn.tanh, "silu": nn.silu,
}


# The valid `Config.select_metric`s (summary keys of an evaluation) and their printed names.
SELECT_METRICS = {"spl": "SPL", "ndtw": "nDTW", "sdtw": "SDTW", "cls": "CLS", "success_rate": "SR"}
# `data.features` of a preset meant for image features until the user names them: training and
# evaluation refuse it (`validate`), so that no run trains on random features unawares.
REQUIRED_FEATURES = "required"

# The fields that change how a run is scheduled, placed and computed, never what it computes:
# the schedule, the hardware and the rollout's `execution` (each setting gives the same outputs
# and gradients, tested). A resumed run may change them (`training.train`), and a result
# record's fingerprint leaves them out (`experiments.results.records`); a new execution setting
# belongs in `ExecutionConfig`, and both rules then follow. A dotted name covers its subfields.
RUN_SETTINGS = (
    "num_iterations", "eval_every", "log_every", "checkpoint_every", "max_checkpoints", "devices",
    "eval_batch_size", "data.max_eval_episodes", "data.eval_splits", "rollout.execution",
)
# Fields that moved, by their old dotted names: config.json files written before the move load,
# and `--set` accepts the old names.
MOVED_FIELDS = {f"rollout.{name}": f"rollout.execution.{name}"
                for name in ("early_exit", "remat_decisions", "capacity_chunks", "compaction")}


def covers(fields: tuple[str, ...], path: str) -> bool:
    """Whether dotted `path` is one of `fields` or a subfield of one."""
    return any(path == f or path.startswith(f + ".") for f in fields)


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

    def validate(self) -> "Config":
        """Checks every range and name rule (positive sizes and counts, `eval_every >= 1`, a
        known `select_metric`, `name` a plain folder name, plain split names, image features
        named where the preset needs them); returns self.

        Raises:
          ConfigError: every problem found, each naming its field.
        """
        return validate(self)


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


def _label(where: str) -> str:
    return where.removeprefix("config.") if where != "config" else "config"


def _describe(tp: Any) -> str:
    if typing.get_origin(tp) is tuple:
        return "a list"
    return {int: "an integer", float: "a number", bool: "true/false", str: "a string"}.get(tp, getattr(tp, "__name__", str(tp)))


def _decode(tp: Any, value: Any, where: str) -> Any:
    """`value` (JSON-like) as type `tp`; a `ConfigError` naming the field (`where`) else."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _decode(args[0], value, where)
    if value is None:
        raise ConfigError(f"{_label(where)}: null is not allowed here (expected {_describe(tp)})")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{_label(where)}: expected an object for {tp.__name__}")
        hints = _field_types(tp)
        names = {f.name for f in dataclasses.fields(tp)}
        unknown = set(value) - names
        if unknown:
            raise ConfigError(f"{_label(where)}: unknown fields {sorted(unknown)} for {tp.__name__}; valid: {sorted(names)}")
        kwargs = {}
        for k, v in value.items():
            if k.endswith("dtype"):
                try:  # the jnp scalar type, as the presets write it: equal and of equal hash
                    kwargs[k] = getattr(jnp, jnp.dtype(v).name)
                except (TypeError, AttributeError):
                    raise ConfigError(f"{_label(f'{where}.{k}')}: {v!r} is not a dtype") from None
            else:
                kwargs[k] = _decode(hints[k], v, f"{where}.{k}")
        try:
            return tp(**kwargs)
        except (TypeError, ValueError) as err:  # a dataclass's own checks (__post_init__)
            raise ConfigError(f"{_label(where)}: {err}") from None
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{_label(where)}: {value!r} is not one of {[m.value for m in tp]}") from None
    if origin is tuple:
        (inner, *_rest) = typing.get_args(tp)
        if isinstance(value, str):  # a bare string is one element, not its characters
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{_label(where)}: expected a list, got {value!r}")
        return tuple(_decode(inner, v, where) for v in value)
    if origin is Callable or (origin is not None and getattr(origin, "__name__", "") == "Callable"):
        if value not in ACTIVATIONS:
            raise ConfigError(f"{_label(where)}: unknown activation {value!r}; valid: {sorted(ACTIVATIONS)}")
        return ACTIVATIONS[value]
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{_label(where)}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{_label(where)}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or int(value) != value:
            raise ConfigError(f"{_label(where)}: expected an integer, got {value!r}")
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{_label(where)}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{_label(where)}: expected a string, got {value!r}")
        return value
    return value


def _moved(data: dict) -> dict:
    """`data` with the fields of `MOVED_FIELDS` at their new places (a copy where any moved)."""
    out = data
    for old, new in MOVED_FIELDS.items():
        *old_parents, old_key = old.split(".")
        node = out
        for k in old_parents:
            node = node.get(k) if isinstance(node, dict) else None
        if not isinstance(node, dict) or old_key not in node:
            continue
        if out is data:
            out = json.loads(json.dumps(data))
            node = out
            for k in old_parents:
                node = node[k]
        value = node.pop(old_key)
        *new_parents, new_key = new.split(".")
        target = out
        for k in new_parents:
            target = target.setdefault(k, {})
        target.setdefault(new_key, value)
    return out


def from_dict(data: dict) -> Config:
    return _decode(Config, _moved(data) if isinstance(data, dict) else data, "config")


def from_json(text: str) -> Config:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"not valid JSON: {err}") from None
    return from_dict(data)


def _field_type(path: list[str]) -> Any:
    """The declared type of a dotted field (None when a step is not a dataclass field)."""
    tp: Any = Config
    for key in path:
        if not dataclasses.is_dataclass(tp):
            return None
        tp = _field_types(tp).get(key)
    return tp


def _is_stringy(tp: Any) -> bool:
    """Whether a field holds a string (possibly optional): its value is taken verbatim."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return len(args) == 1 and args[0] is str
    return tp is str


def _parse_scalar(text: str, tp: Any = None) -> Any:
    """A `--set` value: verbatim for a string field (`null` clears an optional one), else
    JSON, else the bare text (an enum value, a bare split name)."""
    if _is_stringy(tp):
        return None if text == "null" else text  # null on a plain string field: refused by `_decode`
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def override(config: Config, assignments: list[str]) -> Config:
    """Applies `a.b.c=value` assignments (values parsed as JSON, else as strings; a string
    field takes the text as it is) and validates the result.

    Raises:
      ConfigError: an unknown field (listing the valid ones), a value of the wrong type or out
        of range (`Config.validate`), each naming the field.
    """
    data = to_dict(config)
    for item in assignments:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like field.path=value")
        path, raw = item.split("=", 1)
        path = MOVED_FIELDS.get(path, path)
        node = data
        keys = path.split(".")
        for k in keys[:-1]:
            if not isinstance(node.get(k), dict):
                raise ConfigError(f"override {item!r}: {k!r} is not a config section (valid: {sorted(node)})")
            node = node[k]
        if keys[-1] not in node or isinstance(node[keys[-1]], dict):
            raise ConfigError(f"override {item!r}: unknown field {keys[-1]!r} (valid: {sorted(node)})")
        node[keys[-1]] = _parse_scalar(raw, _field_type(keys))
    out = from_dict(data)
    out.validate()
    return out


# ---------------------------------------------------------------------------------------------
# Validation: every range and name rule of a config, in one place (`Config.validate`).

_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def _is_plain_name(value: str) -> bool:
    return bool(_PLAIN_NAME.fullmatch(value)) and value not in (".", "..")


# (dotted field, smallest allowed value); an optional field may also be null.
_AT_LEAST: tuple[tuple[str, float], ...] = (
    ("batch_size", 1), ("eval_batch_size", 1), ("num_iterations", 1), ("eval_every", 1), ("log_every", 1),
    ("checkpoint_every", 1), ("max_checkpoints", 1), ("devices", 0), ("seed", 0),
    ("optim.grad_clip_norm", 0), ("optim.weight_decay", 0),
    ("data.min_word_count", 1), ("data.max_tokens", 1), ("data.feature_size", 1),
    ("data.max_train_episodes", 1), ("data.max_eval_episodes", 1),
    ("agent.vocab_size", 1), ("agent.embed_dim", 1), ("agent.hidden_dim", 1), ("agent.visual_dim", 1),
    ("agent.node_dim", 1), ("agent.edge_dim", 1), ("agent.dropout_rate", 0),
    ("rollout.max_decisions", 1), ("rollout.top_k", 1), ("rollout.max_nodes", 2), ("rollout.max_edges", 1),
    ("rollout.max_route_hops", 1), ("rollout.max_route_updates", 0), ("rollout.execution.capacity_chunks", 1),
    ("rollout.max_jump_hops", 1), ("rollout.ranker_loss", 0),
)


def validate(config: Config) -> Config:
    """Checks every range and name rule of `config` (see `Config.validate`); returns it."""
    flat = flatten(config)
    problems = []
    for field, low in _AT_LEAST:
        value = flat[field]
        if value is not None and value < low:
            problems.append(f"{field} must be >= {low:g}, got {value}")
    if not config.optim.learning_rate > 0:
        problems.append(f"optim.learning_rate must be > 0, got {config.optim.learning_rate}")
    if not config.agent.dropout_rate < 1:
        problems.append(f"agent.dropout_rate must be < 1, got {config.agent.dropout_rate}")
    if config.select_metric not in SELECT_METRICS:
        problems.append(f"select_metric must be one of {', '.join(SELECT_METRICS)}, got {config.select_metric!r}")
    if not _is_plain_name(config.name):
        problems.append(f"name must be a plain folder name (letters, digits, '.', '_', '-'), got {config.name!r}")
    for field in ("data.train_split", "data.dataset"):
        if not _is_plain_name(flat[field]):
            problems.append(f"{field} must be a plain name, got {flat[field]!r}")
    if not config.data.eval_splits:
        problems.append("data.eval_splits must name at least one split")
    for split in config.data.eval_splits:
        if not _is_plain_name(split):
            problems.append(f"data.eval_splits: {split!r} is not a plain split name")
    if len(set(config.data.eval_splits)) != len(config.data.eval_splits):
        problems.append(f"data.eval_splits names a split twice: {list(config.data.eval_splits)}")
    if config.data.features == REQUIRED_FEATURES:
        problems.append(
            f"data.features: the {config.name} preset is meant for image features; name them with "
            "--set data.features=PATH (.tsv, .npz or .h5), or say --set data.features=synthetic (random, "
            "for timing) or --set data.features=none (angle features only)")
    if problems:
        raise ConfigError("; ".join(problems))
    return config


__all__ = [
    "ACTIVATIONS", "MOVED_FIELDS", "REQUIRED_FEATURES", "RUN_SETTINGS", "SELECT_METRICS", "AgentConfig", "Config",
    "ConfigError", "DataConfig", "ExecutionConfig", "OptimConfig", "PlannerConfig", "PolicyKind",
    "PoolNorm", "RolloutConfig", "Supervision", "covers", "flatten", "from_dict", "from_json", "override", "to_dict", "to_json", "validate",
]
