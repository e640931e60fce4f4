"""Run folders: the files a training run leaves and the readers every other part uses.

A run folder holds

* `config.json`: the effective `Config` (`read_run_config`);
* `metrics.jsonl`: one JSON object per event (`read_events`): `start` (each time training
  starts or resumes: the step and `egp_jax.provenance`: commit, libraries, CPU), `compile`, `train` (the mean
  step metrics of a log window, with `s_per_step` measured without compilation, evaluation and
  checkpointing) and `eval` (whole-split summaries, keyed by split);
* the orbax checkpoints (`egp_jax.training.checkpoint`: `checkpoints/`, the latest
  `max_checkpoints`; `checkpoints_best/`, the best by the validation `select_metric`, SPL
  unless set), `learning_curves.png`, and `eval/` with submission and metrics files;
* `tensorboard/`: the same events as TensorBoard scalars (`egp_jax.training.tensorboard`);
* `metrics.bad.jsonl` (only after a torn write): log lines that were not events, kept aside;
* `restarted/<time>/` (only after `train --restart`): each earlier run, moved aside whole.

`load_run` restores a run for evaluation and pictures. Nothing here is jittable.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import warnings
from typing import NamedTuple

import jax

from egp_jax import config as config_lib
from egp_jax.agent.networks import Agent
from egp_jax.config import Config
from egp_jax.env.dataset import Dataset, load_dataset
from egp_jax.errors import DataError
from egp_jax.training import checkpoint as checkpoint_lib
from egp_jax import parallel
from egp_jax.training.state import TrainState, fresh_train_state, make_agent

__all__ = [
    "BAD_LINES_FILE", "CONFIG_FILE", "CURVES_FILE", "METRICS_FILE", "RESTARTED_DIR", "eval_key", "load_run",
    "LoadedRun", "MetricsLogWarning", "read_events", "read_run_config", "run_files", "scan_events",
    "training_seconds",
]

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CURVES_FILE = "learning_curves.png"
BAD_LINES_FILE = "metrics.bad.jsonl"  # log lines that were not events (torn writes), kept aside
RESTARTED_DIR = "restarted"  # `train --restart` moves the previous run here, one folder per restart


def run_files(run_dir: str | pathlib.Path) -> list[str]:
    """What of a run a folder holds (config, log, checkpoint stores with steps), by name; empty
    for a folder that holds no run (or does not exist)."""
    run_dir = pathlib.Path(run_dir)
    found = [name for name in (CONFIG_FILE, METRICS_FILE) if (run_dir / name).is_file()]
    found += [f"{name}/ (steps {', '.join(map(str, steps))})"
              for name, steps in checkpoint_lib.checkpoint_steps(run_dir).items()]
    return found


def read_run_config(run_dir: str | pathlib.Path) -> Config:
    """The run's config.

    Raises:
      FileNotFoundError: not a run folder. ValueError: the file is not a valid config (naming it).
    """
    path = pathlib.Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a run folder (no {CONFIG_FILE})")
    try:
        return config_lib.from_json(path.read_text())
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err


class MetricsLogWarning(UserWarning):
    """A line of a run's `metrics.jsonl` is not a JSON event (a torn write); it is skipped."""


def scan_events(path: str | pathlib.Path) -> tuple[list[dict], list[tuple[int, str]]]:
    """The events of a `metrics.jsonl` file (a run folder or the file itself), in order, and
    the lines that are not JSON events, as (1-based line number, text). Nothing is dropped
    silently: the caller reports the bad lines (`read_events` warns; a resume keeps them aside
    in `metrics.bad.jsonl`)."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    if not path.is_file():
        return [], []
    events, bad = [], []
    for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            event = None
        if isinstance(event, dict) and isinstance(event.get("step"), int) and "event" in event:
            events.append(event)
        else:
            bad.append((number, line))
    return events, bad


def read_events(path: str | pathlib.Path) -> list[dict]:
    """The events of a `metrics.jsonl` file (a run folder or the file itself), in order; a line
    that is not an event (a write torn by a kill or a full disk) is skipped with a
    `MetricsLogWarning` naming the file and the line."""
    events, bad = scan_events(path)
    for number, line in bad:
        warnings.warn(f"{path}: line {number} is not a metrics event, skipped: {line[:80]!r}", MetricsLogWarning,
                      stacklevel=2)
    return events


def training_seconds(events: list[dict]) -> dict[int, float]:
    """Cumulative training time (s) at the end of each logged window, keyed by step.

    Each `train` event covers the steps since the previous one at its measured `s_per_step`
    (the compiling step counts at that rate too), so evaluation, checkpointing and compilation
    are left out, and a resumed run continues the sum where the log was cut.
    """
    out, total, last = {}, 0.0, 0
    for event in events:
        if event.get("event") != "train":
            continue
        total += event["s_per_step"] * (event["step"] - last)
        last = event["step"]
        out[last] = total
    return out


def eval_key(cfg: Config) -> jax.Array:
    """The key of a run's evaluations (the same at every evaluation, so they are comparable)."""
    return jax.random.fold_in(jax.random.key(cfg.seed), 1)


class LoadedRun(NamedTuple):
    """A run folder's config, data, agent and restored train state (see `load_run`)."""

    config: Config
    dataset: Dataset
    agent: Agent
    train_state: TrainState
    step: int
    mesh: jax.sharding.Mesh


def load_run(
    run_dir: str | pathlib.Path, splits: list[str], checkpoint: str | int = "best", devices: int | None = None,
    fallback_to_latest: bool = True,
) -> LoadedRun:
    """Reads a run folder's config, loads `splits` and restores a checkpoint (not jittable).

    Args:
      checkpoint: "best" (falls back to the latest, with a warning, when the run has none and
        `fallback_to_latest`), "latest", or a step number.
      devices: data-parallel devices; None takes the run's config.
      fallback_to_latest: off, a run without an intact best checkpoint is an error (what a
        result record needs: the step it calls "best" must be the best).

    Raises:
      FileNotFoundError: not a run folder. ValueError: no intact checkpoint of that kind.
      DataError: the data no longer matches the run (another vocabulary).
    """
    run_dir = pathlib.Path(run_dir)
    cfg = read_run_config(run_dir)
    if devices is not None:
        cfg = dataclasses.replace(cfg, devices=devices)
    dataset = load_dataset(cfg.data, list(splits))
    if len(dataset.vocab) != cfg.agent.vocab_size:
        raise DataError(
            f"{cfg.data.data_dir}: vocabulary has {len(dataset.vocab)} words, the run {run_dir} was trained "
            f"with {cfg.agent.vocab_size}"
        )
    mesh = parallel.make_mesh(cfg.devices)
    target = fresh_train_state(cfg, dataset, mesh)
    ckpts = checkpoint_lib.RunCheckpoints(run_dir, cfg.max_checkpoints)
    try:
        restored = None
        if checkpoint == "best":
            restored = ckpts.best.restore_newest(target)
            if restored is None and not fallback_to_latest:
                raise ValueError(f"{run_dir}: no intact best checkpoint")
            if restored is None:
                warnings.warn(f"{run_dir}: no intact best checkpoint; using the latest", checkpoint_lib.CheckpointWarning)
        if restored is None and checkpoint in ("best", "latest"):
            restored = ckpts.latest.restore_newest(target)
        elif checkpoint not in ("best", "latest"):
            try:
                step = int(checkpoint)
            except ValueError:
                raise ValueError(f"checkpoint must be 'best', 'latest' or a step number, got {checkpoint!r}") from None
            if step not in ckpts.latest.steps():
                raise ValueError(f"{ckpts.latest.directory}: no checkpoint at step {step} (have {ckpts.latest.steps()})")
            restored = ckpts.latest.restore(step, target)
    finally:
        ckpts.close()
    if restored is None:
        raise ValueError(f"{run_dir}: no intact checkpoint to restore")
    return LoadedRun(cfg, dataset, make_agent(cfg), restored.tree, restored.step, mesh)
