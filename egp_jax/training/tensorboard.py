"""TensorBoard event files of a run folder: the scalars of its `metrics.jsonl`, as they are logged.

Training writes, beside `metrics.jsonl`, one event file in `<run>/tensorboard/`
(`TENSORBOARD_DIR`), so that `tensorboard --logdir runs/` lists every run folder below `runs/`
(a results table's rows and seeds side by side: `<row>/seed<k>/tensorboard`). The scalars
(`event_scalars`) are every number of the log's `train`, `compile` and `eval` events:

* `train/<field>` for a log window's means (`train/loss`, `train/grad_norm`,
  `train/learning_rate`, `train/s_per_step`, `train/episodes_per_s`, ...), and
  `train/compile_s` (the first step's compile);
* `eval/<split>/<metric>` for each evaluated split (`eval/val_unseen/spl`,
  `eval/val_seen/success_rate`, ...);
* nested numbers under their path (`train/compaction_variants/<rows>`); strings, booleans and
  missing values are left out. Each event's step is its `step`, its wall time its `time`.

The event files are a view of the log, never more: `EventWriter` rewrites them at every start
from the log as training left it (a resumed run's log is first cut back to the restored step,
`egp_jax.training.train`), then deletes the older files, so a resumed run shows each step once
with the value the log holds, whichever reader opens the folder (TensorBoard's Python loader,
its Rust data server, or a script), and a run folder from before TensorBoard logging gets its
whole history at its next resume. Each event is written and flushed (fsync) when it is logged,
synchronously (tensorboardX's `RecordWriter`, TFRecord framing with CRCs, and its bundled
protocol buffers; no background thread). A kill between the rewrite and the deletion leaves a
second copy of the same values until the next start. Not jittable.
"""
from __future__ import annotations

import math
import os
import pathlib
import socket
import time
from typing import Iterable

from tensorboardX import RecordWriter
from tensorboardX.proto import event_pb2, summary_pb2

__all__ = ["TENSORBOARD_DIR", "EventWriter", "event_files", "event_scalars"]

TENSORBOARD_DIR = "tensorboard"  # inside a run folder
_SKIPPED = ("event", "step", "time")  # the event's kind, its x axis and its wall time


def event_files(folder: str | pathlib.Path) -> list[pathlib.Path]:
    """The event files of a folder, in the order TensorBoard reads them (by name)."""
    folder = pathlib.Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and "tfevents" in p.name) if folder.is_dir() else []


def _numbers(prefix: str, value) -> Iterable[tuple[str, float]]:
    if isinstance(value, dict):
        for key, item in sorted(value.items()):
            yield from _numbers(f"{prefix}/{key}", item)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield prefix, float(value)


def event_scalars(event: dict) -> dict[str, float]:
    """The TensorBoard scalars of one `metrics.jsonl` event, `{tag: value}` (see the module
    docstring); empty for the events that hold none (`start`)."""
    kind = event.get("event")
    if kind == "eval":
        out = dict(_numbers("eval", event.get("eval", {})))
        out.update(_numbers("eval", {k: v for k, v in event.items() if k not in (*_SKIPPED, "eval")}))
        return out
    if kind in ("train", "compile"):
        return dict(_numbers("train", {k: v for k, v in event.items() if k not in _SKIPPED}))
    return {}


class EventWriter:
    """The event file of a run folder's `tensorboard/` (see the module docstring).

    Args:
      folder: the event files' folder (created), `<run>/TENSORBOARD_DIR`.
      replay: the events the log holds already; they are written first, and the folder's older
        event files are deleted once they are.
    """

    def __init__(self, folder: str | pathlib.Path, replay: Iterable[dict] = ()):
        self.folder = pathlib.Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        older = event_files(self.folder)
        self.path = self._new_path()
        self._writer = RecordWriter(str(self.path))
        self._write(event_pb2.Event(wall_time=time.time(), file_version="brain.Event:2"))
        for event in replay:
            self._add(event)
        self.flush()
        for path in older:
            path.unlink(missing_ok=True)

    def _new_path(self) -> pathlib.Path:
        # tensorboardX's name, `events.out.tfevents.<time>.<host>`, and a suffix that no file
        # of the folder has yet (two writers in one second would otherwise share the name).
        stem = f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}"
        n = 0
        while (self.folder / f"{stem}.{n}").exists():
            n += 1
        return self.folder / f"{stem}.{n}"

    def _write(self, event: event_pb2.Event) -> None:
        self._writer.write(event.SerializeToString())

    def _add(self, event: dict) -> bool:
        scalars = event_scalars(event)
        if not scalars:
            return False
        wall_time = event.get("time")
        summary = summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag=tag, simple_value=value)
                                             for tag, value in sorted(scalars.items())])
        self._write(event_pb2.Event(
            wall_time=float(wall_time) if isinstance(wall_time, (int, float)) and math.isfinite(wall_time)
            else time.time(),
            step=int(event["step"]), summary=summary))
        return True

    def write(self, event: dict) -> None:
        """Adds one logged event's scalars (nothing for an event without any) and flushes them
        to disk."""
        if self._add(event):
            self.flush()

    def flush(self) -> None:
        """Flushes what was written to disk (fsync)."""
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()
