"""Run folders: the files a training run leaves and the readers every other part uses.

A run folder holds

* `config.json`: the effective `Config` (`read_run_config`);
* `metrics.jsonl`: one JSON object per event (`read_events`): `compile`, `train` (the mean
  step metrics of a log window, with `s_per_step` measured without compilation, evaluation and
  checkpointing) and `eval` (whole-split summaries, keyed by split);
* the orbax checkpoints (`egp_jax.checkpoint`), `learning_curves.png` and `eval/`.

Nothing here is jittable.
"""
from __future__ import annotations

import json
import pathlib

from egp_jax import config as config_lib
from egp_jax.config import Config

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CURVES_FILE = "learning_curves.png"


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


def read_events(path: str | pathlib.Path) -> list[dict]:
    """The events of a `metrics.jsonl` file (a run folder or the file itself), in order.

    A line cut by a kill ends the log: what follows it was never written completely.
    """
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    if not path.is_file():
        return []
    events = []
    for line in path.read_text().splitlines():
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:
            break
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
