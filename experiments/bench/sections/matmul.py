"""The `matmul` section: FLOP/s of a large jitted float32 matmul, the roofline's reference. Not jittable."""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from experiments.bench.harness import compile_timed, repeat
from experiments.bench.workload import BenchSettings

__all__ = ["measure_matmul"]


def measure_matmul(settings: BenchSettings) -> dict[str, Any]:
    """A `matmul_size`-square matmul: its time (at least 5 repetitions) and FLOP/s."""
    n = settings.matmul_size
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    compiled, _ = compile_timed(jnp.matmul, a, b)
    t = repeat({"matmul": lambda: compiled(a, b)}, dataclasses.replace(settings, min_reps=max(settings.min_reps, 5),
                                                                         max_reps=max(settings.max_reps, 5)))["matmul"]
    flops = 2.0 * n ** 3
    return {"size": n, "flops": flops, **t, "flops_per_s": flops / t["median_s"]}
