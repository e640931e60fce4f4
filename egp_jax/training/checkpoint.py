"""Checkpoints of a run folder: orbax `CheckpointManager`s with an integrity record per step.

This is the only module that imports orbax. A run folder holds two managers:

* `checkpoints/`       the latest train states, `max_to_keep` of them;
* `checkpoints_best/`  the best one by the validation score (one kept).

Saves are synchronous (`StandardSave`) and restores always go against an abstract target built
from a live pytree (`StandardRestore(jax.tree.map(to_shape_dtype_struct, target))`), so the
restored pytree has the target's types (dataclasses, optax NamedTuples, typed PRNG keys) and
shardings, never orbax's dicts and lists.

After orbax has committed a step, `egp_integrity.json` is written into the step folder: every
file's size and SHA-256, and free-form `info` (the score, the wall time). A step whose record is
missing (the process died during the save), whose files are missing, truncated or altered, or
that orbax cannot read, is reported with a `CheckpointWarning` naming its folder and skipped:
`restore_newest` falls back to the previous good step and never loads a damaged one. Not
jittable.
"""
from __future__ import annotations

import hashlib
import json
import pathlib
import warnings
from typing import Any, NamedTuple

import jax
import orbax.checkpoint as ocp

INTEGRITY_FILE = "egp_integrity.json"
LATEST_DIR = "checkpoints"
BEST_DIR = "checkpoints_best"


class CheckpointWarning(UserWarning):
    """A checkpoint was found damaged or incomplete and was skipped."""


class Restored(NamedTuple):
    """A restored pytree, its step and the info saved with it."""

    tree: Any
    step: int
    info: dict


def abstract_target(tree: Any) -> Any:
    """`tree` with every array replaced by a ShapeDtypeStruct (shape, dtype, sharding)."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


def _sha256(path: pathlib.Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _files(step_dir: pathlib.Path) -> list[pathlib.Path]:
    return sorted(p for p in step_dir.rglob("*") if p.is_file() and p.name != INTEGRITY_FILE)


def write_integrity(step_dir: pathlib.Path, info: dict) -> None:
    """Records size and SHA-256 of every file of a committed step folder, and `info`."""
    record = {
        "files": {str(p.relative_to(step_dir)): {"size": p.stat().st_size, "sha256": _sha256(p)} for p in _files(step_dir)},
        "info": info,
    }
    tmp = step_dir / (INTEGRITY_FILE + ".tmp")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
    tmp.replace(step_dir / INTEGRITY_FILE)  # atomic: a record is either whole or absent


def verify(step_dir: pathlib.Path) -> tuple[str | None, dict]:
    """Checks a step folder against its integrity record.

    Returns:
      (problem, info): `problem` is None for an intact step, else what is wrong; `info` is the
      saved info ({} when the record is unusable).
    """
    record_path = step_dir / INTEGRITY_FILE
    if not step_dir.is_dir():
        return "the step folder is missing", {}
    if not record_path.is_file():
        return f"no {INTEGRITY_FILE} (the save did not finish)", {}
    try:
        record = json.loads(record_path.read_text())
        files, info = record["files"], record["info"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        return f"{INTEGRITY_FILE} is unreadable ({err})", {}
    if not files:
        return f"{INTEGRITY_FILE} lists no files", {}
    for rel, expected in sorted(files.items()):
        path = step_dir / rel
        if not path.is_file():
            return f"file {rel} is missing", info
        size = path.stat().st_size
        if size != expected["size"]:
            return f"file {rel} has {size} bytes, {expected['size']} were written (truncated or altered)", info
        if _sha256(path) != expected["sha256"]:
            return f"file {rel} does not match its checksum (corrupted)", info
    return None, info


class CheckpointStore:
    """One orbax `CheckpointManager` (synchronous saves) plus integrity records.

    Args:
      directory: the manager's folder (created).
      max_to_keep: steps kept; older ones are deleted by orbax.
    """

    def __init__(self, directory: str | pathlib.Path, max_to_keep: int):
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
        self.directory = pathlib.Path(directory).absolute()
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, enable_async_checkpointing=False, create=True
            ),
        )

    def step_dir(self, step: int) -> pathlib.Path:
        return self.directory / str(step)

    def steps(self) -> list[int]:
        """Steps present on disk (intact or not), ascending."""
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def save(self, step: int, tree: Any, info: dict | None = None) -> pathlib.Path:
        """Saves `tree` as `step` and records its integrity; returns the step folder.

        A damaged step folder already at `step` (left by a killed run) is replaced, with a
        warning; an intact one is kept as it is.
        """
        step = int(step)
        if step in self.steps():
            problem, _ = verify(self.step_dir(step))
            if problem is None:
                return self.step_dir(step)
            warnings.warn(f"{self.step_dir(step)}: replacing a damaged checkpoint ({problem})", CheckpointWarning, stacklevel=2)
            self._manager.delete(step)
        self._manager.save(step, args=ocp.args.StandardSave(tree), force=True)
        self._manager.wait_until_finished()
        write_integrity(self.step_dir(step), dict(info or {}))
        return self.step_dir(step)

    def restore(self, step: int, target: Any) -> Restored:
        """Restores `step` against `target`'s structure, types and shardings.

        Raises:
          ValueError: the step is missing, damaged or unreadable (naming its folder).
        """
        step_dir = self.step_dir(step)
        problem, info = verify(step_dir)
        if problem is not None:
            raise ValueError(f"{step_dir}: checkpoint is damaged or incomplete: {problem}")
        try:
            tree = self._manager.restore(int(step), args=ocp.args.StandardRestore(abstract_target(target)))
        except Exception as err:  # orbax/tensorstore raise many types; all mean "unreadable"
            raise ValueError(f"{step_dir}: orbax cannot restore this checkpoint: {err}") from err
        return Restored(tree, int(step), info)

    def restore_newest(self, target: Any) -> Restored | None:
        """The newest intact step restored against `target`; damaged ones are warned about
        (`CheckpointWarning` naming the folder) and skipped. None when no step is intact."""
        for step in reversed(self.steps()):
            try:
                return self.restore(step, target)
            except ValueError as err:
                warnings.warn(f"skipping checkpoint: {err}", CheckpointWarning, stacklevel=2)
        return None

    def close(self) -> None:
        self._manager.close()


class RunCheckpoints:
    """The latest and best checkpoint stores of a run folder."""

    def __init__(self, run_dir: str | pathlib.Path, max_to_keep: int):
        run_dir = pathlib.Path(run_dir)
        self.latest = CheckpointStore(run_dir / LATEST_DIR, max_to_keep)
        self.best = CheckpointStore(run_dir / BEST_DIR, 1)

    def close(self) -> None:
        self.latest.close()
        self.best.close()

    def __enter__(self) -> "RunCheckpoints":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def has_checkpoints(run_dir: str | pathlib.Path) -> bool:
    """Whether a run folder holds any step folder (not jittable; does not open orbax)."""
    d = pathlib.Path(run_dir) / LATEST_DIR
    return d.is_dir() and any(p.is_dir() and p.name.isdigit() for p in d.iterdir())
