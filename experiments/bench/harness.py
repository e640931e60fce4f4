"""What every measurement of the benchmark stands on: the watchdog that restarts a hung run,
repetition timing (`repeat`), compile timing, XLA's cost and memory analyses, and the machine a
result came from (`machine_info`). Not jittable.

XLA's CPU runtime occasionally wedges here (jax 0.10.2): every thread idle, the computation
never finishing, seen at the first call of a freshly compiled rollout in three of ~15 runs,
with and without --xla_cpu_multi_thread_eigen=false. The watchdog (`watching`) restarts the
benchmark, which resumes after the sections it had finished (`experiments.bench.run`); every
finished measurement (`repeat`, `compile_timed`, `tick`) tells it that the run is alive.
"""
from __future__ import annotations

import contextlib
import faulthandler
import os
import pathlib
import statistics
import sys
import threading
import time
from typing import Any, Callable, Iterator, Protocol

import jax

from egp_jax import provenance

__all__ = [
    "CPU_FLAGS", "MAX_ATTEMPTS", "Repetitions", "Watchdog", "active_watchdog", "compile_timed", "cpu_flags",
    "machine_info", "memory_bytes", "repeat", "tick", "watching", "xla_cost",
]

MAX_ATTEMPTS = 3  # runs of the benchmark, the first included, before the watchdog gives up
# CPU features that change matmul speed several-fold; hosts of one name differ in them.
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")


# ---------------------------------------------------------------------------------------------
# The watchdog


class Watchdog:
    """Restarts the process (`python -m <module> <restart_argv> --resume --attempt N+1`) when no
    measurement finishes for `timeout_s`: an XLA hang would otherwise wait forever. Without
    `restart_argv`, or after `MAX_ATTEMPTS`, it gives up (exit code 3)."""

    def __init__(self, timeout_s: float, restart_argv: list[str] | None, attempt: int,
                 module: str = "experiments.bench.run"):
        self.timeout_s, self.last = timeout_s, time.monotonic()
        self.restart_argv, self.attempt, self.module = restart_argv, attempt, module
        self._stopped = threading.Event()
        threading.Thread(target=self._watch, daemon=True).start()

    def tick(self) -> None:
        self.last = time.monotonic()

    def stop(self) -> None:
        """Ends the watch (when the benchmark returns: a caller such as a test suite runs on)."""
        self._stopped.set()

    def _watch(self) -> None:
        while not self._stopped.wait(min(10.0, self.timeout_s / 4)):
            if time.monotonic() - self.last > self.timeout_s:
                print(f"{self.module}: no progress for {self.timeout_s:.0f} s (an XLA CPU hang?), "
                      f"attempt {self.attempt} of {MAX_ATTEMPTS}", file=sys.stderr, flush=True)
                faulthandler.dump_traceback(all_threads=True)
                sys.stdout.flush()
                if self.restart_argv is not None and self.attempt < MAX_ATTEMPTS:
                    argv = [sys.executable, "-m", self.module, *self.restart_argv,
                            "--resume", "--attempt", str(self.attempt + 1)]
                    os.execv(sys.executable, argv)
                os._exit(3)


_active: Watchdog | None = None


@contextlib.contextmanager
def watching(timeout_s: float, restart_argv: list[str] | None, attempt: int,
             module: str = "experiments.bench.run") -> Iterator[Watchdog]:
    """A `Watchdog` over the block (see `Watchdog`); `tick` reaches it. Its watch ends with the
    block, however the block ends."""
    global _active
    _active = Watchdog(timeout_s, restart_argv, attempt, module)
    try:
        yield _active
    finally:
        _active.stop()
        _active = None


def active_watchdog() -> Watchdog | None:
    """The watchdog of the `watching` block running now, if any."""
    return _active


def tick() -> None:
    """A measurement finished: the run is alive (a no-op outside `watching`)."""
    if _active is not None:
        _active.tick()


# ---------------------------------------------------------------------------------------------
# Timing


class Repetitions(Protocol):
    """How often `repeat` runs a measurement (`experiments.bench.workload.BenchSettings` is one)."""

    @property
    def min_reps(self) -> int: ...

    @property
    def max_reps(self) -> int: ...

    @property
    def budget_s(self) -> float: ...


def repeat(fns: dict[str, Callable[[], Any]], settings: Repetitions, min_reps: int | None = None) -> dict[str, dict]:
    """Times each blocking callable, alternately, `min_reps`..`max_reps` times.

    Each callable first runs once untimed (first-call allocations), unless that call already
    took over a second: then it counts as the first repetition. Repetitions stop once
    `budget_s` is spent and `min_reps` (default `settings.min_reps`) are done.

    Returns:
      {name: {"median_s", "min_s", "times_s", "reps"}}.
    """
    min_reps = settings.min_reps if min_reps is None else min_reps
    times: dict[str, list[float]] = {k: [] for k in fns}
    spent = 0.0
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        dt = time.perf_counter() - t0
        tick()
        if dt > 1.0:
            times[name].append(dt)
            spent += dt
    while True:
        done = min(len(v) for v in times.values())
        if done >= settings.max_reps or (done >= min_reps and spent >= settings.budget_s):
            break
        for name, fn in fns.items():
            if len(times[name]) > done:
                continue
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            dt = time.perf_counter() - t0
            tick()
            times[name].append(dt)
            spent += dt
    return {k: {"median_s": statistics.median(v), "min_s": min(v), "times_s": v, "reps": len(v)}
            for k, v in times.items()}


def compile_timed(fn: Callable, *args) -> tuple[Any, dict[str, float]]:
    """`jax.jit(fn).lower(*args).compile()` with its trace+lower and compile seconds."""
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    tick()
    return compiled, {"lower_s": t1 - t0, "compile_s": t2 - t1, "total_s": t2 - t0}


# ---------------------------------------------------------------------------------------------
# XLA's analyses of a compiled program


def xla_cost(compiled) -> dict[str, float]:
    """XLA's cost analysis (a dict in this jax version; a one-element list in older ones)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return {k: float(cost.get(k, 0.0)) for k in ("flops", "transcendentals", "bytes accessed")}


def memory_bytes(compiled) -> dict[str, int]:
    """XLA's compiled memory analysis: temp, argument and output bytes and their sum."""
    m = compiled.memory_analysis()
    out = {"temp": int(m.temp_size_in_bytes), "argument": int(m.argument_size_in_bytes),
           "output": int(m.output_size_in_bytes), "alias": int(m.alias_size_in_bytes)}
    out["total"] = out["temp"] + out["argument"] + out["output"]
    return out


# ---------------------------------------------------------------------------------------------
# The machine


def cpu_flags() -> list[str]:
    """Which of `CPU_FLAGS` this CPU has (from /proc/cpuinfo; none where it cannot be read)."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                present = set(line.split(":", 1)[1].split())
                return [f for f in CPU_FLAGS if f in present]
    except OSError:
        pass
    return []


def machine_info() -> dict[str, Any]:
    """`egp_jax.provenance.machine()` (CPU model, cores, platform, Python) and what else changes a
    benchmark's numbers: the CPU's matmul flags, jax's version, backend and devices, the date,
    the 1/5/15-minute load averages now (`load_start`) and `XLA_FLAGS`."""
    return {
        **provenance.machine(), "cpu_flags": cpu_flags(),
        "jax": jax.__version__, "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
        "date": provenance.timestamp(), "load_start": os.getloadavg(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
