"""What a sampled rollout (as training runs it) computes, and how much of it is real work: what
the `train` and `presets` sections share. Not jittable.
"""
from __future__ import annotations

from typing import Callable

import jax
import numpy as np

from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.rollout import Mode

__all__ = ["first_step_key", "real_work", "sampler"]


def real_work(config: rollout_lib.RolloutConfig, max_degree: int, rolled) -> dict[str, float]:
    """How much of what a sampled rollout computes is real: the decisions of running episodes
    among all scanned, and the node slots holding real nodes of running episodes among all the
    planner reads, at full capacity (`real_node_slots`) and in the slots each decision's capacity
    group actually holds (`real_node_slots_scanned`, equal with one group)."""
    active = np.asarray(rolled.active, np.float64)  # [B, T]
    nodes = np.asarray(rolled.num_nodes, np.float64)
    real = float((active * nodes).sum())
    scanned = np.zeros(config.max_decisions)
    for first, end, max_nodes, _ in config.decision_chunks(max_degree):
        scanned[first:end] = max_nodes
    return {"active_decisions": float(active.mean()),
            "real_node_slots": real / (active.size * config.capacity(max_degree)[0]),
            "real_node_slots_scanned": real / (active.shape[0] * scanned.sum())}


def sampler(agent, config: rollout_lib.RolloutConfig, sim_params) -> Callable:
    """`agent`'s sampled rollout (`Mode.SAMPLE`, as training runs it), jitted once:
    (params, batch, key) -> its outputs on the host."""
    rollout = jax.jit(lambda params, batch, key: rollout_lib.rollout(
        agent, params, config, sim_params, batch, key, Mode.SAMPLE))
    return lambda params, batch, key: jax.device_get(rollout(params, batch, key))


def first_step_key(state) -> jax.Array:
    """The rollout key of the first train step from `state`, as `egp_jax.training.state.train_step`
    splits it."""
    return jax.random.split(state.key)[1]
