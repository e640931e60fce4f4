"""egp_jax: the Evolving Graphical Planner (Deng, Narasimhan, Russakovsky, NeurIPS 2020) in JAX/Flax.

The planner composes into other JAX models:

    from egp_jax import EGPPlanner, PlannerConfig, PlannerGraph

The names below are the public interface of the model side (planner, evolving graph, agent,
rollout, configs). The subpackages own the rest: `egp_jax.env` (the world, the simulator and the
data formats), `egp_jax.planning` (the evolving graph, message passing, the planner),
`egp_jax.agent` (the agent's networks, supervision, the decision step and its rollouts),
`egp_jax.evaluation` (metrics, the scorer, split evaluation) and `egp_jax.training` (the train
step and loop, run folders, checkpoints). Importing the package sets nothing global; the
project's own entry points configure XLA (`egp_jax.xla_setup`).
"""
from egp_jax.agent.networks import Agent, AgentConfig, PolicyKind
from egp_jax.agent.rollout import ExecutionConfig, Mode, RolloutConfig, RolloutOutput, imitation_loss, rollout, rollout_stream
from egp_jax.agent.supervision import Supervision
from egp_jax.config import Config, DataConfig, OptimConfig
from egp_jax.planning import graph
from egp_jax.planning.graph import EdgeType, PlannerGraph, capacity_at, default_capacity
from egp_jax.planning.planner import (
    EGPPlanner,
    PlannerConfig,
    PlannerOutput,
    PoolNorm,
    ProxyGraph,
    assignment,
    pool,
)

__all__ = [
    "Agent", "AgentConfig", "Config", "DataConfig", "EGPPlanner", "EdgeType", "ExecutionConfig", "Mode", "OptimConfig", "PlannerConfig",
    "PlannerGraph", "PlannerOutput", "PolicyKind", "PoolNorm", "ProxyGraph", "RolloutConfig", "RolloutOutput",
    "Supervision", "assignment", "capacity_at", "default_capacity", "graph", "imitation_loss", "pool", "rollout",
    "rollout_stream",
]
__version__ = "0.1.0"
