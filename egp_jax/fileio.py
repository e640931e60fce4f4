"""Writing files so that a kill, a full disk or a power cut never leaves half a file.

Every file the project writes whole goes through `atomic_write_text` / `atomic_write_bytes` /
`atomic_path`: the bytes go to a temporary file in the same folder, which is flushed to disk
(`fsync`) and then renamed over the target, so a reader sees the old file or the new one, never
a mixture. Logs that grow line by line (`metrics.jsonl`) use `append_line`, and are made durable
with `fsync_path` at the points that must survive a crash (before a checkpoint is written).

Fault injection (the tests' SIGKILL at each write point): with `EGP_FAULT_AT=<point>[:<n>]` in
the environment, the process kills itself (SIGKILL, no clean-up) the `n`-th time (default the
first) it reaches `fault_point(<point>)`. The points are named where they are called: every
atomic write is `write:<file name>` (after the temporary file is complete, before the rename),
and the checkpoint stores add `save:<store folder>` (after orbax committed a step, before its
integrity record). Nothing here is jittable.
"""
from __future__ import annotations

import contextlib
import os
import pathlib
import signal
import tempfile
from typing import Iterator

__all__ = [
    "append_line", "atomic_path", "atomic_write_bytes", "atomic_write_text", "fault_point", "fsync_path",
    "stale_temporaries",
]

FAULT_ENV = "EGP_FAULT_AT"
_fault_hits: dict[str, int] = {}


def fault_point(name: str) -> None:
    """Kills the process with SIGKILL when `EGP_FAULT_AT` names this point (see the module
    docstring); does nothing otherwise."""
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    point, _, count = spec.rpartition(":")
    if not count.isdigit():  # no count: the whole spec names the point (names hold colons)
        point, count = spec, ""
    if point != name:
        return
    _fault_hits[name] = _fault_hits.get(name, 0) + 1
    if _fault_hits[name] == int(count or 1):
        os.kill(os.getpid(), signal.SIGKILL)


def _fsync_dir(folder: pathlib.Path) -> None:
    """Makes a rename in `folder` durable (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | pathlib.Path) -> Iterator[pathlib.Path]:
    """Yields a temporary path beside `path` to write the file to (by any writer that takes a
    path, e.g. `Figure.savefig`); on a clean exit the file is fsynced and renamed over `path`,
    on an exception it is removed and `path` is untouched.

    Raises:
      OSError: the folder does not exist or is not writable, the disk is full.
    """
    path = pathlib.Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = pathlib.Path(tmp_name)
    try:
        yield tmp
        with tmp.open("rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        fault_point(f"write:{path.name}")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def stale_temporaries(folder: str | pathlib.Path) -> list[pathlib.Path]:
    """The temporary files `atomic_path` left in `folder` when its process was killed before the
    rename (`.<name>.<random>.tmp`): never part of any file, safe to remove."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob(".*.tmp") if p.is_file() and p.name.count(".") >= 3)


def atomic_write_bytes(path: str | pathlib.Path, data: bytes) -> None:
    """Writes `data` to `path` atomically (see `atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | pathlib.Path, text: str, encoding: str = "utf-8") -> None:
    """Writes `text` to `path` atomically (see `atomic_path`)."""
    atomic_write_bytes(path, text.encode(encoding))


def append_line(path: str | pathlib.Path, line: str) -> None:
    """Appends one line (a newline is added) in a single write; durable after `fsync_path`."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(line.rstrip("\n") + "\n")


def fsync_path(path: str | pathlib.Path) -> None:
    """Flushes a file's written data to disk (no-op for a missing file)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
