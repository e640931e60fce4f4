"""Padded trajectories recorded inside `lax.scan`, and their conversion to submission entries.

A trajectory holds every hop the agent made (a graph jump contributes one entry per hop), the
start viewpoint first, as the official R2R evaluation expects.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from egp_jax.env.simulator import SimState

__all__ = ["append", "start", "to_submission", "Trajectory"]


@struct.dataclass
class Trajectory:
    """One episode's path (unbatched). H = max_len, the start included."""

    viewpoint: jax.Array  # [H] int32 local viewpoint indices
    heading: jax.Array  # [H] float32 radians
    elevation: jax.Array  # [H] float32 radians
    mask: jax.Array  # [H] bool real entries (a prefix)
    overflow: jax.Array  # [] bool a hop did not fit (it still happened in the simulator)

    @property
    def max_len(self) -> int:
        return int(self.viewpoint.shape[-1])

    @property
    def length(self) -> jax.Array:
        """[] int32 number of real entries."""
        return jnp.sum(self.mask.astype(jnp.int32), axis=-1)

    @property
    def final_viewpoint(self) -> jax.Array:
        """[] int32 last real entry (unbatched use)."""
        return self.viewpoint[jnp.maximum(self.length - 1, 0)]


def start(sim_state: SimState, max_len: int) -> Trajectory:
    """A trajectory holding only the start viewpoint."""
    zeros_f = jnp.zeros((max_len,), jnp.float32)
    return Trajectory(
        viewpoint=jnp.zeros((max_len,), jnp.int32).at[0].set(sim_state.viewpoint),
        heading=zeros_f.at[0].set(sim_state.heading),
        elevation=zeros_f.at[0].set(sim_state.elevation),
        mask=jnp.zeros((max_len,), bool).at[0].set(True),
        overflow=jnp.zeros((), bool),
    )


def append(trajectory: Trajectory, sim_state: SimState) -> Trajectory:
    """Records the agent's position if its last simulator step moved it.

    A hop past capacity sets `overflow` instead of writing (a JAX scatter would silently drop
    it, leaving a trajectory that ends somewhere the agent is not).
    """
    n = trajectory.length
    fits = n < trajectory.max_len
    write = sim_state.last_step_valid & fits
    at = jnp.where(write, n, trajectory.max_len)  # out-of-range index: the scatter is dropped
    return Trajectory(
        viewpoint=trajectory.viewpoint.at[at].set(sim_state.viewpoint, mode="drop"),
        heading=trajectory.heading.at[at].set(sim_state.heading, mode="drop"),
        elevation=trajectory.elevation.at[at].set(sim_state.elevation, mode="drop"),
        mask=trajectory.mask.at[at].set(True, mode="drop"),
        overflow=trajectory.overflow | (sim_state.last_step_valid & ~fits),
    )


def to_submission(
    viewpoint_ids: Sequence[Sequence[str]],
    instr_ids: Sequence[str],
    scans: np.ndarray,
    trajectory: Trajectory,
) -> list[dict]:
    """Batched trajectories -> `[{instr_id, trajectory: [[viewpoint_id, heading, elevation]]}]`.

    Not jittable. Args:
      viewpoint_ids: `World.viewpoint_ids`, per scan the id of each local index.
      instr_ids: [B] the episodes' instruction ids.
      scans: [B] int scan indices.
      trajectory: batched, leading [B].
    """
    vp = np.asarray(trajectory.viewpoint)
    hd = np.asarray(trajectory.heading, dtype=np.float64)
    el = np.asarray(trajectory.elevation, dtype=np.float64)
    mask = np.asarray(trajectory.mask)
    out = []
    for b, instr_id in enumerate(instr_ids):
        ids = viewpoint_ids[int(scans[b])]
        steps = [[ids[int(vp[b, h])], float(hd[b, h]), float(el[b, h])] for h in np.flatnonzero(mask[b])]
        out.append({"instr_id": str(instr_id), "trajectory": steps})
    return out
