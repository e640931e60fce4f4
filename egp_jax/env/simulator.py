"""A pure-function navigation simulator over the padded World tables.

Written for one episode (unbatched) and vmapped by the caller; every function is jittable and
safe inside `lax.scan`. Scans of different sizes mix in one batch because every table in
`SimParams` is padded to one capacity and each episode carries its scan index.

Conventions (Matterport3D simulator, see shared/data/README.md): heading 0 faces +y and grows
clockwise seen from above; a step (dx, dy, dz) has heading atan2(dx, dy) and elevation
atan2(dz, hypot(dx, dy)). The 36 discretised views are indexed 12 * e + h with elevation
e = 0, 1, 2 for -30, 0, +30 degrees and heading h = 0..11 for 0, 30, ..., 330 degrees.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.world import SimParams

__all__ = [
    "ANGLE_FEATURE_SIZE", "NUM_VIEWS", "angle_features", "end", "heading_to", "is_neighbor", "Observation",
    "observe", "reset", "shortest_next", "SimState", "step", "view_index",
]

ANGLE_FEATURE_SIZE = 128  # sin/cos of relative heading and elevation, each tiled 32 times
_ANGLE_TILE = ANGLE_FEATURE_SIZE // 4
NUM_VIEWS = 36
_VIEW_STEP = math.radians(30.0)


@struct.dataclass
class SimState:
    """Where one agent stands (unbatched)."""

    scan: jax.Array  # [] int32
    viewpoint: jax.Array  # [] int32 local viewpoint index
    heading: jax.Array  # [] float32 radians in [0, 2 pi)
    elevation: jax.Array  # [] float32 radians
    ended: jax.Array  # [] bool the episode has finished; further steps are no-ops
    num_steps: jax.Array  # [] int32 hops taken
    num_invalid_steps: jax.Array  # [] int32 steps refused (not a neighbour, or after the end)
    last_step_valid: jax.Array  # [] bool whether the most recent `step` moved the agent


@struct.dataclass
class Observation:
    """What the agent perceives at its viewpoint. D = max degree, F = feature size."""

    viewpoint: jax.Array  # [] int32
    candidates: jax.Array  # [D] int32 neighbouring viewpoints (padded with the current one)
    candidate_mask: jax.Array  # [D] bool
    candidate_features: jax.Array  # [D, F] float32 feature of the view containing each candidate
    candidate_angles: jax.Array  # [D, 128] float32 direction features relative to the agent
    candidate_heading: jax.Array  # [D] float32 absolute heading towards each candidate
    candidate_distance: jax.Array  # [D] float32 metres to each candidate
    view_features: jax.Array  # [36, F] float32 the panorama
    view_angles: jax.Array  # [36, 128] float32 direction features of the 36 views


def angle_features(heading: jax.Array, elevation: jax.Array) -> jax.Array:
    """[..., 128] = [sin h]*32 ++ [cos h]*32 ++ [sin e]*32 ++ [cos e]*32, as the original code."""
    parts = [jnp.sin(heading), jnp.cos(heading), jnp.sin(elevation), jnp.cos(elevation)]
    return jnp.concatenate([jnp.repeat(p[..., None], _ANGLE_TILE, axis=-1) for p in parts], axis=-1)


def heading_to(sim_params: SimParams, scan: jax.Array, src: jax.Array, dst: jax.Array):
    """Absolute (heading, elevation, distance) of the step src -> dst; broadcasts over dst."""
    src = jnp.broadcast_to(src, jnp.shape(dst))
    delta = sim_params.positions[scan, dst] - sim_params.positions[scan, src]
    horizontal = jnp.hypot(delta[..., 0], delta[..., 1])
    heading = jnp.mod(jnp.arctan2(delta[..., 0], delta[..., 1]), 2.0 * jnp.pi)
    elevation = jnp.arctan2(delta[..., 2], horizontal)
    return heading, elevation, jnp.linalg.norm(delta, axis=-1)


def view_index(heading: jax.Array, elevation: jax.Array) -> jax.Array:
    """The discretised view (12 * e + h) whose centre is nearest to an absolute direction."""
    h = jnp.mod(jnp.round(heading / _VIEW_STEP).astype(jnp.int32), 12)
    e = jnp.clip(jnp.round(elevation / _VIEW_STEP).astype(jnp.int32) + 1, 0, 2)
    return 12 * e + h


def reset(sim_params: SimParams, episode: EpisodeBatch) -> SimState:
    """Places the agent at the episode's start with its start heading, level gaze."""
    del sim_params  # the start state needs no table; kept for a uniform signature
    return SimState(
        scan=jnp.asarray(episode.scan, jnp.int32),
        viewpoint=jnp.asarray(episode.start, jnp.int32),
        heading=jnp.mod(jnp.asarray(episode.heading, jnp.float32), 2.0 * jnp.pi),
        elevation=jnp.zeros((), jnp.float32),
        ended=jnp.zeros((), bool),
        num_steps=jnp.zeros((), jnp.int32),
        num_invalid_steps=jnp.zeros((), jnp.int32),
        last_step_valid=jnp.ones((), bool),
    )


def is_neighbor(sim_params: SimParams, sim_state: SimState, viewpoint: jax.Array) -> jax.Array:
    """[] bool: `viewpoint` is a navigable neighbour of the agent's viewpoint."""
    row = sim_params.neighbors[sim_state.scan, sim_state.viewpoint]
    mask = sim_params.neighbor_mask[sim_state.scan, sim_state.viewpoint]
    return jnp.any(mask & (row == viewpoint))


def step(sim_params: SimParams, sim_state: SimState, next_viewpoint: jax.Array) -> SimState:
    """Moves one hop to a neighbour and turns to face it (elevation back to level).

    A step to a viewpoint that is not a neighbour, or any step after the episode ended, is a
    no-op: the state is unchanged except `last_step_valid = False` and `num_invalid_steps`
    grows by one. Staying in place (next_viewpoint == current) is also refused, since it is not
    a move; callers that want to wait simply do not step.
    """
    next_viewpoint = jnp.asarray(next_viewpoint, jnp.int32)
    valid = is_neighbor(sim_params, sim_state, next_viewpoint) & ~sim_state.ended
    heading, _, _ = heading_to(sim_params, sim_state.scan, sim_state.viewpoint, next_viewpoint)
    return sim_state.replace(
        viewpoint=jnp.where(valid, next_viewpoint, sim_state.viewpoint),
        heading=jnp.where(valid, heading, sim_state.heading),
        elevation=jnp.where(valid, 0.0, sim_state.elevation),
        num_steps=sim_state.num_steps + valid.astype(jnp.int32),
        num_invalid_steps=sim_state.num_invalid_steps + (~valid).astype(jnp.int32),
        last_step_valid=valid,
    )


def end(sim_state: SimState) -> SimState:
    """Marks the episode finished (the agent chose STOP or ran out of decisions)."""
    return sim_state.replace(ended=jnp.ones((), bool))


def observe(sim_params: SimParams, sim_state: SimState) -> Observation:
    """The candidates at the agent's viewpoint and the panorama, relative to its heading."""
    scan, here = sim_state.scan, sim_state.viewpoint
    candidates = sim_params.neighbors[scan, here]
    candidate_mask = sim_params.neighbor_mask[scan, here]
    heading, elevation, distance = heading_to(sim_params, scan, here, candidates)
    panorama = sim_params.features[sim_params.feature_rows[scan, here]]  # [36, F]
    candidate_features = panorama[view_index(heading, elevation)]
    view_heading = jnp.tile(jnp.arange(12, dtype=jnp.float32) * _VIEW_STEP, 3) - sim_state.heading
    view_elevation = jnp.repeat(jnp.arange(-1, 2, dtype=jnp.float32) * _VIEW_STEP, 12) - sim_state.elevation
    mask_f = candidate_mask[:, None]
    return Observation(
        viewpoint=here,
        candidates=candidates,
        candidate_mask=candidate_mask,
        candidate_features=jnp.where(mask_f, candidate_features, 0.0),
        candidate_angles=jnp.where(
            mask_f, angle_features(heading - sim_state.heading, elevation - sim_state.elevation), 0.0
        ),
        candidate_heading=jnp.where(candidate_mask, heading, 0.0),
        candidate_distance=jnp.where(candidate_mask, distance, 0.0),
        view_features=panorama,
        view_angles=angle_features(view_heading, view_elevation),
    )


def shortest_next(sim_params: SimParams, sim_state: SimState, target: jax.Array) -> jax.Array:
    """[] int32: the first hop of a shortest path to `target` (the current viewpoint if there)."""
    return sim_params.next_hop[sim_state.scan, sim_state.viewpoint, target]
