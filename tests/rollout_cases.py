"""The tiny agent, rollout settings and batch of the rollout tests, on the grid world."""
import dataclasses

import jax
import numpy as np

from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.networks import Agent, AgentConfig, PolicyKind
from egp_jax.agent.rollout import RolloutConfig
from egp_jax.planning.planner import PlannerConfig
from tests.grid_world import grid_dataset

TINY_AGENT = AgentConfig(
    embed_dim=8, hidden_dim=16, visual_dim=16, node_dim=8,
    planner=PlannerConfig(num_proxies=3, pool_dim=8, plan_dim=8, pool_steps=1, plan_steps=1, num_channels=2),
)
CONFIG = RolloutConfig(max_decisions=5, top_k=16)
BATCH = 6


def make_case(policy=PolicyKind.EGP, config=CONFIG):
    world, sim_params, vocab, episodes = grid_dataset()
    agent = Agent(dataclasses.replace(TINY_AGENT, vocab_size=len(vocab), policy=policy))
    batch = episodes.batch(np.arange(BATCH))
    params = rollout_lib.init_params(agent, config, sim_params, jax.tree.map(lambda x: x[0], batch), jax.random.key(0))
    return world, sim_params, agent, params, batch


