"""Which code, libraries and machine produced a result (not jittable).

`provenance()` is stamped into every training start (the `start` event of `metrics.jsonl`), every
result record and every benchmark file, so that a number can be traced to the commit that made
it: the git commit of the checkout the package was imported from and whether that tree had
uncommitted changes to tracked files, the versions of the libraries that compute (jax, jaxlib,
flax, optax, orbax-checkpoint, numpy), the CPU and the time. Outside a git checkout (an
installed wheel) the commit is "unknown".
"""
from __future__ import annotations

import datetime
import functools
import importlib.metadata
import os
import pathlib
import platform
import subprocess
from typing import Any

__all__ = ["UNKNOWN", "cpu_model", "git_state", "library_versions", "machine", "provenance", "timestamp"]

UNKNOWN = "unknown"
LIBRARIES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy")
_SOURCE = pathlib.Path(__file__).resolve().parents[1]  # the checkout holding egp_jax/


def timestamp() -> str:
    """Now, ISO 8601 with the local offset, to the second."""
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(_SOURCE), *args], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def git_state() -> dict[str, Any]:
    """`{"commit": sha or "unknown", "dirty": bool or None}`; `dirty` is whether tracked files
    differ from the commit (untracked files are not the code that ran)."""
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": UNKNOWN, "dirty": None}
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit.strip(), "dirty": None if status is None else bool(status.strip())}


@functools.cache
def library_versions() -> dict[str, str]:
    out = {}
    for name in LIBRARIES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = UNKNOWN
    return out


@functools.cache
def cpu_model() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or UNKNOWN


def machine() -> dict[str, Any]:
    """The CPU model, core count, platform and Python version."""
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version()}


def provenance() -> dict[str, Any]:
    """The commit (and whether the tree was dirty), the library versions, the machine and the time."""
    return {**git_state(), "versions": library_versions(), "machine": machine(), "time": timestamp()}
