"""Data parallelism over the visible devices through `jax.sharding`.

One mesh axis, `"data"`: parameters, optimiser state and the world tables are replicated on
every device, batches are sharded along their leading (episode) axis. The jitted train step and
evaluation read these placements from their inputs; XLA inserts the gradient all-reduce, so one
step on several devices computes what the single-device step computes (up to the order of the
float reductions).

Several GPUs on one host: `--devices 0` (all visible) or `--devices N`. Several hosts
(`egp_jax.training.distributed`, docs/distributed.md): after `jax.distributed.initialize()` in
every process, `jax.devices()` lists the devices of all of them and `make_mesh(0)` spans them;
each process then holds one block of every batch's rows (`process_rows`) and feeds only those
(`shard_process_batch`, through `jax.make_array_from_process_local_data`), while replicated
trees are passed whole by every process (`replicate`). On one process every function here
places what it places without these steps. Not jittable (placement).
"""
from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = [
    "DATA_AXIS", "batch_sharding", "check_batch_size", "is_multi_process", "local_mesh", "make_mesh",
    "process_local", "process_rows", "replicate", "replicated_sharding", "resolve_num_devices", "shard_batch",
    "shard_process_batch",
]

DATA_AXIS = "data"


def resolve_num_devices(requested: int) -> int:
    """The device count a config asks for: `0` means every visible device.

    Raises:
      ValueError: a negative count or more devices than are visible.
    """
    available = jax.device_count()
    if requested < 0:
        raise ValueError(f"devices must be >= 0 (0 = all visible), got {requested}")
    if requested > available:
        raise ValueError(
            f"devices={requested} asked for, but only {available} {jax.default_backend()} device(s) are visible"
        )
    if jax.process_count() > 1 and requested not in (0, available):
        raise ValueError(
            f"devices={requested}: with {jax.process_count()} processes the mesh spans every device of every "
            f"process; use devices=0 (all {available})"
        )
    return available if requested == 0 else requested


def make_mesh(num_devices: int = 0) -> Mesh:
    """A one-axis (`"data"`) mesh over the first `num_devices` devices (0 = all)."""
    n = resolve_num_devices(num_devices)
    return jax.make_mesh(
        (n,), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,), devices=jax.devices()[:n]
    )


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over `"data"`, the rest whole."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def check_batch_size(batch_size: int, mesh: Mesh, what: str = "batch_size") -> None:
    """Raises ValueError unless `batch_size` splits evenly over the mesh's devices."""
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(
            f"{what}={batch_size} is not divisible by the {n} data-parallel devices; "
            f"choose a multiple of {n} or change --devices"
        )


def is_multi_process(mesh: Mesh) -> bool:
    """Whether `mesh` holds devices of other processes (several hosts)."""
    return any(d.process_index != jax.process_index() for d in mesh.devices.flat)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places every leaf of `tree` whole on every device of `mesh` (on several processes each
    passes the same value, and places it on its own devices)."""
    return jax.device_put(tree, replicated_sharding(mesh))


def process_rows(batch_size: int, mesh: Mesh) -> slice:
    """The rows of a global batch of `batch_size` that this process's devices of `mesh` hold:
    one contiguous block (every row on a single process).

    Raises:
      ValueError: `batch_size` does not split over the devices; this process's devices are not
        neighbours in the mesh (their blocks would not be contiguous).
    """
    check_batch_size(batch_size, mesh)
    blocks = sorted({(index[0].start or 0, batch_size if index[0].stop is None else index[0].stop)
                     for index in batch_sharding(mesh).addressable_devices_indices_map((batch_size,)).values()})
    if any(stop != start for (_, stop), (start, _) in zip(blocks, blocks[1:])):
        raise ValueError(f"process {jax.process_index()}'s devices hold rows {blocks} of the batch, not one block: "
                         "list the mesh's devices process by process")
    return slice(blocks[0][0], blocks[-1][1])


def shard_process_batch(tree: Any, mesh: Mesh, batch_size: int) -> Any:
    """The global batch of `batch_size` rows, split along its leading axis over `mesh`'s devices,
    of which `tree` holds this process's rows (`process_rows(batch_size, mesh)`): each process
    feeds only its own part (`jax.make_array_from_process_local_data`). On one process `tree`
    is the whole batch and this is `shard_batch(tree, mesh)`.

    Raises:
      ValueError: a leaf whose leading axis is not this process's number of rows.
    """
    rows = process_rows(batch_size, mesh)
    for leaf in jax.tree.leaves(tree):
        if int(np.shape(leaf)[0]) != rows.stop - rows.start:
            raise ValueError(f"a leaf of {np.shape(leaf)[0]} rows, but this process feeds rows {rows.start}:"
                             f"{rows.stop} of a batch of {batch_size}")
    if not is_multi_process(mesh):
        return jax.device_put(tree, batch_sharding(mesh))
    sharding = batch_sharding(mesh)
    return jax.tree.map(lambda leaf: jax.make_array_from_process_local_data(
        sharding, leaf, (batch_size, *np.shape(leaf)[1:])), tree)


def shard_batch(tree: Any, mesh: Mesh) -> Any:
    """Splits every leaf of `tree` (the whole batch, the same on every process) along its
    leading axis over `mesh`'s devices; on several processes each passes its own rows on.

    Raises:
      ValueError: a leaf whose leading axis does not split evenly.
    """
    for leaf in jax.tree.leaves(tree):
        check_batch_size(int(np.shape(leaf)[0]), mesh, "leading batch axis")
    if not is_multi_process(mesh):
        return jax.device_put(tree, batch_sharding(mesh))
    return jax.tree.map(lambda leaf: shard_process_batch(
        leaf[process_rows(int(np.shape(leaf)[0]), mesh)], mesh, int(np.shape(leaf)[0])), tree)


def local_mesh(mesh: Mesh) -> Mesh:
    """The part of `mesh` on this process's devices (`mesh` itself on one process)."""
    if not is_multi_process(mesh):
        return mesh
    own = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
    return jax.make_mesh((len(own),), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,), devices=own)


def process_local(tree: Any, mesh: Mesh) -> Any:
    """This process's whole copy of a tree replicated over `mesh`, replicated over
    `local_mesh(mesh)` (for work that each process does alone, e.g. evaluation); `tree` itself
    on one process.

    Raises:
      ValueError: a leaf that is not replicated (no process holds all of it).
    """
    if not is_multi_process(mesh):
        return tree
    sharding = replicated_sharding(local_mesh(mesh))

    def local(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return x
        if not x.is_fully_replicated:
            raise ValueError(f"an array of shape {x.shape} sharded as {x.sharding} has no whole copy on this process")
        return jax.make_array_from_single_device_arrays(x.shape, sharding, [s.data for s in x.addressable_shards])

    return jax.tree.map(local, tree)
