"""egp_jax: the Evolving Graphical Planner (Deng, Narasimhan, Russakovsky, NeurIPS 2020) in JAX/Flax.

The planner composes into other JAX models:

    from egp_jax import EGPPlanner, PlannerConfig, PlannerGraph

Everything else (world and simulator, rollout, training, evaluation) lives in its own module;
see the README for the map. Importing the package sets nothing global; the project's own
entry points configure XLA (`egp_jax.xla_setup`).
"""
from egp_jax.planning.graph import PlannerGraph
from egp_jax.planning.planner import EGPPlanner, PlannerConfig, PlannerOutput, PoolNorm

__all__ = ["EGPPlanner", "PlannerConfig", "PlannerGraph", "PlannerOutput", "PoolNorm"]
__version__ = "0.1.0"
