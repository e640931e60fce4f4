"""The XLA settings of the project's own entry points, kept out of `import egp_jax`.

XLA:CPU's multi-threaded Eigen pool can wedge forever on large vmapped graphs (every worker
idle, the host blocked in `block_until_ready`; seen here intermittently on jaxlib 0.10.2, and
reported upstream, e.g. PyAutoLabs/PyAutoFit#1528). Single-threaded Eigen avoids it at a small
cost on CPU. The CLI (`egp`, `python -m egp_jax`), the experiment and benchmark scripts and the
test suite call `single_threaded_eigen()` first; a program that composes the planner into its
own model decides for itself (importing the library changes nothing global). The same entry
points turn on JAX's persistent compilation cache (`enable_compilation_cache`).
"""
from __future__ import annotations

import os
import pathlib

__all__ = ["FLAG", "enable_compilation_cache", "enable_default_compilation_cache", "single_threaded_eigen"]

FLAG = "--xla_cpu_multi_thread_eigen=false"


def single_threaded_eigen() -> bool:
    """Appends `FLAG` to the `XLA_FLAGS` environment variable (not jittable).

    XLA reads the variable when its first backend starts, so call this before the first JAX
    computation of the process; child processes inherit it. Nothing changes when the variable
    already sets the option, or when `EGP_KEEP_XLA_FLAGS=1` (e.g. on a GPU).

    Returns:
      Whether the flag was added.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("EGP_KEEP_XLA_FLAGS") == "1" or "xla_cpu_multi_thread_eigen" in flags:
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True


def enable_compilation_cache(cache_dir: str | pathlib.Path) -> None:
    """Turns on JAX's persistent compilation cache in `cache_dir` (not jittable).

    The rollout's compile takes tens of seconds on a CPU; with the cache, a resumed run, an
    evaluation or a second process compiling the same program loads it from disk instead.
    Call before the first compile of the process.
    """
    import jax

    pathlib.Path(cache_dir).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache_dir))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def enable_default_compilation_cache() -> str | None:
    """The persistent compilation cache of the project's entry points: `$EGP_COMPILATION_CACHE`
    (empty: off), by default `~/.cache/egp_jax/xla`, so that a resumed run, `egp eval` and
    `egp viz` reuse the training compile. Returns the folder, or None when off.

    Only the command-line entry points call this (a library import never does); the test suite
    points `EGP_COMPILATION_CACHE` at a private folder of its own (tests/conftest.py)."""
    cache = os.environ.get("EGP_COMPILATION_CACHE", os.path.expanduser("~/.cache/egp_jax/xla"))
    if cache:
        enable_compilation_cache(cache)
    return cache or None
