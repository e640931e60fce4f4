"""Per-model caches of jitted programs, and their release.

The package builds one jitted function per model description (agent, rollout and optimiser
configs, mesh), so that every run of one model in a process compiles once. Those functions,
and the programs XLA compiled for them, live as long as their cache entry. That is what a
process training one model wants, and what one training a table of models in turn must undo:
XLA's CPU backend maps every compiled program into thousands of memory regions (about 7,000
for a `synth` train step) and Linux caps a process at `vm.max_map_count` regions (65,530 by
default), so a dozen models compiled side by side fail with "LLVM compilation error: Cannot
allocate memory". `release_compiled_programs` drops them between models.
"""
from __future__ import annotations

import functools
import gc
from typing import Callable, TypeVar

import jax

__all__ = ["F", "per_model_cache", "release_compiled_programs"]

F = TypeVar("F", bound=Callable)
_CACHES: list = []


def per_model_cache(maxsize: int | None = None) -> Callable[[F], F]:
    """`functools.lru_cache(maxsize)`, registered with `release_compiled_programs`."""
    def wrap(fn: F) -> F:
        cached = functools.lru_cache(maxsize=maxsize)(fn)
        _CACHES.append(cached)
        return cached  # type: ignore[return-value]
    return wrap


def release_compiled_programs(*, jax_caches: bool = True) -> None:
    """Empties every `per_model_cache` and, with `jax_caches`, jax's own caches. A jitted
    function still referenced elsewhere stays alive with its programs (keep a reference to
    keep one model's compile)."""
    for cached in _CACHES:
        cached.cache_clear()
    gc.collect()
    if jax_caches:
        jax.clear_caches()
