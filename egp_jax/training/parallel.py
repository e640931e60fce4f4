"""Data parallelism over the visible devices through `jax.sharding`.

One mesh axis, `"data"`: parameters, optimiser state and the world tables are replicated on
every device, batches are sharded along their leading (episode) axis. The jitted train step and
evaluation read these placements from their inputs; XLA inserts the gradient all-reduce, so one
step on several devices computes what the single-device step computes (up to the order of the
float reductions).

Several GPUs on one host: `--devices 0` (all visible) or `--devices N`. Several hosts: call
`jax.distributed.initialize()` in every process before anything else touches JAX; `jax.devices()`
then lists the devices of all hosts and `make_mesh(0)` spans them. Not jittable (placement).
"""
from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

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


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places every leaf of `tree` whole on every device of `mesh`."""
    return jax.device_put(tree, replicated_sharding(mesh))


def shard_batch(tree: Any, mesh: Mesh) -> Any:
    """Splits every leaf of `tree` along its leading axis over `mesh`'s devices.

    Raises:
      ValueError: a leaf whose leading axis does not split evenly.
    """
    for leaf in jax.tree.leaves(tree):
        check_batch_size(int(np.shape(leaf)[0]), mesh, "leading batch axis")
    return jax.device_put(tree, batch_sharding(mesh))
