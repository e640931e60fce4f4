"""egp_jax: the Evolving Graphical Planner (Deng, Narasimhan, Russakovsky, NeurIPS 2020) in JAX/Flax.

The planner composes into other JAX models:

    from egp_jax import EGPPlanner, PlannerConfig, PlannerGraph

Everything else (world and simulator, rollout, training, evaluation) lives in its own module;
see the README for the map.
"""
import os as _os

# XLA:CPU's multi-threaded Eigen pool can wedge forever on large vmapped graphs (every worker
# idle, the host blocked in block_until_ready; seen here intermittently on jaxlib 0.10.2, and
# reported upstream, e.g. PyAutoLabs/PyAutoFit#1528). Single-threaded Eigen avoids it at a small
# cost on CPU. XLA reads the flag when the first backend starts, so this must run before any
# computation; set EGP_KEEP_XLA_FLAGS=1 to leave XLA_FLAGS alone (e.g. on GPU).
if _os.environ.get("EGP_KEEP_XLA_FLAGS") != "1" and "xla_cpu_multi_thread_eigen" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()

from egp_jax.graph import PlannerGraph  # noqa: E402
from egp_jax.planner import EGPPlanner, PlannerConfig, PlannerOutput, PoolNorm  # noqa: E402

__all__ = ["EGPPlanner", "PlannerConfig", "PlannerGraph", "PlannerOutput", "PoolNorm"]
__version__ = "0.1.0"
