"""Reference agents (stop, random, shortest, blind), rolled out with the jitted simulator.

They calibrate a benchmark: `stop` never moves; `shortest` follows the true shortest path to
the goal (SR 1, NE 0 by construction); `random` is the R2R paper's random baseline (a random
heading, then up to `num_hops` hops as straight as possible); `blind` is the same walk from the
episode's start heading, a heuristic that ignores the instruction.
"""
from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp

from egp_jax.env import simulator
from egp_jax.env import trajectory as trajectory_lib
from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.simulator import Observation, SimState
from egp_jax.env.world import SimParams
from egp_jax.errors import parse_enum

__all__ = ["RANDOM_HOPS", "reference_step", "ReferenceAgent", "rollout_reference", "straightest_candidate"]


RANDOM_HOPS = 5  # the R2R paper's random baseline: a random heading, then 5 hops


class ReferenceAgent(enum.Enum):
    STOP = "stop"
    RANDOM = "random"
    SHORTEST = "shortest"
    BLIND = "blind"

    @classmethod
    def parse(cls, name: str) -> "ReferenceAgent":
        return parse_enum(cls, name, "agent")


class _Carry(NamedTuple):
    sim_state: SimState
    trajectory: trajectory_lib.Trajectory
    previous: jax.Array  # [] int32 viewpoint before the last hop (-1 at the start)


def _wrap(angle: jax.Array) -> jax.Array:
    return jnp.mod(angle + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def straightest_candidate(obs: Observation, heading: jax.Array, previous: jax.Array) -> jax.Array:
    """[] int32: the candidate closest to `heading`, avoiding the way back when possible."""
    turn = jnp.abs(_wrap(obs.candidate_heading - heading))
    back = obs.candidates == previous
    cost = turn + jnp.where(back, 10.0, 0.0)
    cost = jnp.where(obs.candidate_mask, cost, jnp.inf)
    return obs.candidates[jnp.argmin(cost)]


def reference_step(
    agent: ReferenceAgent, num_hops: int, sim_params: SimParams, episode: EpisodeBatch, carry: _Carry, hop: jax.Array
) -> _Carry:
    """One hop of a reference agent; returns the carry unchanged once the episode ended."""
    sim_state = carry.sim_state
    obs = simulator.observe(sim_params, sim_state)
    has_move = jnp.any(obs.candidate_mask)
    if agent is ReferenceAgent.SHORTEST:
        target = simulator.shortest_next(sim_params, sim_state, episode.goal)
        stop = target == sim_state.viewpoint
    elif agent is ReferenceAgent.STOP:
        target, stop = sim_state.viewpoint, jnp.ones((), bool)
    else:
        target = straightest_candidate(obs, sim_state.heading, carry.previous)
        stop = (hop >= num_hops) | ~has_move
    stop = stop | sim_state.ended
    moved = simulator.step(sim_params, sim_state, target)
    sim_state = jax.tree.map(lambda s, m: jnp.where(stop, s, m), simulator.end(sim_state), moved)
    traj = jax.tree.map(
        lambda a, b: jnp.where(stop, a, b), carry.trajectory, trajectory_lib.append(carry.trajectory, sim_state)
    )
    previous = jnp.where(stop, carry.previous, carry.sim_state.viewpoint)
    return _Carry(sim_state, traj, previous)


def rollout_reference(
    agent: ReferenceAgent,
    sim_params: SimParams,
    episode: EpisodeBatch,
    key: jax.Array,
    *,
    max_hops: int,
    num_hops: int = RANDOM_HOPS,
) -> tuple[trajectory_lib.Trajectory, SimState]:
    """Rolls one episode out (unbatched; vmap over episodes and keys). Jittable.

    Args:
      agent: which reference agent.
      max_hops: scan length; the trajectory holds `max_hops + 1` entries.
      num_hops: hops of the random and blind walks.
    """
    sim_state = simulator.reset(sim_params, episode)
    if agent is ReferenceAgent.RANDOM:
        sim_state = sim_state.replace(heading=jax.random.uniform(key, (), minval=0.0, maxval=2.0 * jnp.pi))
    carry = _Carry(sim_state, trajectory_lib.start(sim_state, max_hops + 1), jnp.int32(-1))

    def body(carry, hop):
        return reference_step(agent, num_hops, sim_params, episode, carry, hop), None

    carry, _ = jax.lax.scan(body, carry, jnp.arange(max_hops + 1))
    return carry.trajectory, carry.sim_state
