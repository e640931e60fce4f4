"""Checkpoints of a run folder: orbax `CheckpointManager`s with an integrity record per step.

This is the only module that imports orbax. A run folder holds two managers:

* `checkpoints/`       the latest train states, `max_to_keep` of them;
* `checkpoints_best/`  the best one by the validation score (one kept).

Retention is this module's, not orbax's: an older step is deleted only after the newer one's
integrity record is written, so a kill at any instant leaves at least one intact step of each
store that had one (the old best stays until the new best is whole).

Saves are synchronous (`StandardSave`) and restores always go against an abstract target built
from a live pytree (`StandardRestore(jax.tree.map(to_shape_dtype_struct, target))`), so the
restored pytree has the target's types (dataclasses, optax NamedTuples, typed PRNG keys) and
shardings, never orbax's dicts and lists.

After orbax has committed a step, `egp_integrity.json` is written into the step folder: every
file's size and SHA-256, and free-form `info` (the score, the wall time). A step whose record is
missing (the process died during the save), whose files are missing, truncated or altered, or
that orbax cannot read (a changed array shape, another library version), is reported with a
`CheckpointWarning` naming its folder and skipped: `restore_newest` falls back to the previous
good step, never loads a damaged one, and can list each skipped step and why.

Several processes (`egp_jax.training.distributed`): every process calls each save, restore and
deletion (orbax's are collective, process 0 writes), process 0 alone writes the integrity
records, and every process decides what to delete from the same folder state: a barrier
stands between reading the folder and the first deletion, and after each record. Not jittable.
"""
from __future__ import annotations

import hashlib
import json
import pathlib
import warnings
from typing import Any, NamedTuple

import jax
import orbax.checkpoint as ocp

from egp_jax import fileio
from egp_jax.training import distributed

__all__ = [
    "BEST_DIR", "INTEGRITY_FILE", "LATEST_DIR", "abstract_target", "checkpoint_steps", "CheckpointStore",
    "CheckpointWarning", "has_checkpoints", "Restored", "RunCheckpoints", "verify", "write_integrity",
]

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
    fileio.atomic_write_text(step_dir / INTEGRITY_FILE, json.dumps(record, indent=1, sort_keys=True))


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
    """One orbax `CheckpointManager` (synchronous saves) plus integrity records and retention.

    Args:
      directory: the manager's folder (created).
      max_to_keep: intact steps kept; after a save (its integrity record written) older steps
        beyond the newest `max_to_keep` intact ones are deleted, damaged older ones too.
    """

    def __init__(self, directory: str | pathlib.Path, max_to_keep: int):
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
        self.directory = pathlib.Path(directory).absolute()
        self.max_to_keep = max_to_keep
        # orbax keeps every step: it would delete the old one before our integrity record of
        # the new one exists (`_prune` deletes afterwards).
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=None, enable_async_checkpointing=False, create=True),
        )

    def step_dir(self, step: int) -> pathlib.Path:
        return self.directory / str(step)

    def steps(self) -> list[int]:
        """Steps present on disk (intact or not), ascending."""
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def save(self, step: int, tree: Any, info: dict | None = None) -> pathlib.Path:
        """Saves `tree` as `step`, records its integrity, then applies the retention; returns
        the step folder.

        A damaged step folder already at `step` (left by a killed run) is replaced, with a
        warning; an intact one is kept as it is.
        """
        step = int(step)
        if step in self.steps():
            problem, _ = verify(self.step_dir(step))
            distributed.barrier(f"egp_jax:checkpoint:{self.directory.name}:checked")  # all read before any deletes
            if problem is None:
                self._prune(step)
                return self.step_dir(step)
            warnings.warn(f"{self.step_dir(step)}: replacing a damaged checkpoint ({problem})", CheckpointWarning, stacklevel=2)
            self._manager.delete(step)
        self._manager.save(step, args=ocp.args.StandardSave(tree), force=True)
        self._manager.wait_until_finished()
        fileio.fault_point(f"save:{self.directory.name}")
        if distributed.is_primary():
            write_integrity(self.step_dir(step), dict(info or {}))
        distributed.barrier(f"egp_jax:checkpoint:{self.directory.name}:recorded")  # every process sees the record
        self._prune(step)
        return self.step_dir(step)

    def _prune(self, newest: int) -> None:
        """Deletes the steps before `newest` that the retention does not keep: every one but
        the newest `max_to_keep - 1` intact ones. `newest` itself is intact (just recorded)."""
        older = [s for s in self.steps() if s < newest]
        intact = [s for s in reversed(older) if verify(self.step_dir(s))[0] is None]
        keep = set(intact[: self.max_to_keep - 1])
        distributed.barrier(f"egp_jax:checkpoint:{self.directory.name}:pruning")  # all read before any deletes
        for s in older:
            if s not in keep:
                self._manager.delete(s)

    def drop_after(self, step: int) -> list[int]:
        """Deletes the steps after `step` (a resumed run's lost part, which it replays); returns them."""
        dropped = [s for s in self.steps() if s > step]
        distributed.barrier(f"egp_jax:checkpoint:{self.directory.name}:dropping")  # all read before any deletes
        for s in dropped:
            self._manager.delete(s)
        return dropped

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
            first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ValueError(f"{step_dir}: orbax cannot restore this checkpoint: {first_line}") from err
        return Restored(tree, int(step), info)

    def restore_newest(self, target: Any, problems: list[str] | None = None) -> Restored | None:
        """The newest intact step restored against `target`; damaged ones are warned about
        (`CheckpointWarning` naming the folder) and skipped, and each is appended to `problems`
        ("step S: why") when given. None when no step is intact."""
        for step in reversed(self.steps()):
            try:
                return self.restore(step, target)
            except ValueError as err:
                warnings.warn(f"skipping checkpoint: {err}", CheckpointWarning, stacklevel=2)
                if problems is not None:
                    problems.append(f"step {step}: {err}")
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


def checkpoint_steps(run_dir: str | pathlib.Path) -> dict[str, list[int]]:
    """The step folders (intact or not) of each store of a run folder, `{folder: steps}` for
    the stores that hold any (not jittable; does not open orbax)."""
    out = {}
    for name in (LATEST_DIR, BEST_DIR):
        d = pathlib.Path(run_dir) / name
        steps = sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit()) if d.is_dir() else []
        if steps:
            out[name] = steps
    return out


def has_checkpoints(run_dir: str | pathlib.Path) -> bool:
    """Whether either store of a run folder holds any step folder (not jittable)."""
    return bool(checkpoint_steps(run_dir))
