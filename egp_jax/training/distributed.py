"""Several processes (hosts) training one run: start-up, the one process that writes, barriers.

One JAX process per host, every one running the same command (`egp train --distributed`, see
docs/distributed.md). `initialize` calls `jax.distributed.initialize()` before anything touches
a device; `jax.devices()` then lists the devices of every process, the data-parallel mesh
(`egp_jax.parallel.make_mesh`) spans them, and each process feeds the rows of each
batch that its own devices hold (`parallel.process_rows`, `parallel.shard_process_batch`).

Process 0 (`is_primary`) alone writes the run folder's files (config, log, TensorBoard events,
evaluation files, integrity records); the checkpoint saves, restores and deletions are
collective (orbax's `CheckpointManager` has every process take part and process 0 write), so
every process calls them in the same order. Where a process must not go on before the others
have read or written, the code says so with `barrier(name)`; where one decision must be the
same everywhere, `primary_decides(flag)` hands out process 0's. On a single process every
function here is a no-op (or the identity) and touches no collective.

CPU processes connect through gloo (`jax_cpu_collectives_implementation`, the default of
jax 0.10); GPUs and TPUs through their own collectives. Not jittable.
"""
from __future__ import annotations

import contextlib
from typing import Iterator

import jax
import numpy as np
from jax.experimental import multihost_utils

__all__ = ["barrier", "initialize", "is_primary", "primary_decides", "primary_first", "process_count"]


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """Joins this process to the others of the run (`jax.distributed.initialize`); call it
    before anything touches a JAX device.

    Args:
      coordinator_address: `host:port` of process 0, where it serves the coordination service
        (the port must be free there and reachable from every host).
      num_processes: how many processes take part.
      process_id: this process's number, 0 ... `num_processes - 1`.
      Each argument left None is detected by JAX from the cluster (SLURM, Open MPI, Kubernetes,
      a Cloud TPU pod; the address also from `JAX_COORDINATOR_ADDRESS`).

    Raises:
      ValueError: a value is neither given nor detected, or `process_id` is out of range.
      RuntimeError: called twice, or after JAX's backend started.
    """
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                               process_id=process_id)
    # The first collective over a set of devices connects them, and gloo (CPU) waits only 30 s
    # there for a late peer; connecting all of them now, while the processes start in step,
    # spares the first step's all-reduce that wait (later ones wait as long as XLA lets them).
    barrier("egp_jax:initialize")


def process_count() -> int:
    """The processes taking part (1 without `initialize`)."""
    return jax.process_count()


def is_primary() -> bool:
    """Whether this process is process 0, the one that writes the run folder."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process has reached `barrier(name)` (the same name everywhere; a
    mismatch raises). A no-op on a single process."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


@contextlib.contextmanager
def primary_first(name: str = "egp_jax:primary_first") -> Iterator[None]:
    """Runs the block on process 0 first and on the others once it is done there (e.g. the
    generation of missing data, which the others then find). Process 0 reaches the barrier
    even when its block raises, so the others never wait for ever."""
    if jax.process_count() == 1:
        yield
        return
    if is_primary():
        try:
            yield
        finally:
            barrier(name)
    else:
        barrier(name)
        yield


def primary_decides(flag: bool) -> bool:
    """Process 0's `flag`, on every process (a collective: every process calls it); `flag`
    itself on a single process."""
    if jax.process_count() == 1:
        return bool(flag)
    return bool(multihost_utils.broadcast_one_to_all(np.int32(bool(flag))))
