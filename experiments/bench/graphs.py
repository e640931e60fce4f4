"""Random planner graphs filled to capacity, for the scaling benchmark and the profiler."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from egp_jax.planning.graph import NUM_EDGE_TYPES, PlannerGraph

__all__ = ["planner_graph", "random_graph_arrays"]


def random_graph_arrays(num_graphs: int, n: int, e: int, node_dim: int, edge_dim: int, seed: int = 0) -> dict:
    """Random graphs filled to capacity ([B, ...] NumPy): half the nodes visited, every edge real."""
    rng = np.random.default_rng(seed)
    src = rng.integers(0, n, size=(num_graphs, e))
    dst = (src + rng.integers(1, n, size=(num_graphs, e))) % n  # no self loops
    visited = np.zeros((num_graphs, n), bool)
    visited[:, : n // 2] = True
    return {
        "node_mask": np.ones((num_graphs, n), bool), "visited": visited,
        "node_embedding": rng.normal(size=(num_graphs, n, node_dim)).astype(np.float32),
        "edge_src": src.astype(np.int32), "edge_dst": dst.astype(np.int32),
        "edge_type": rng.integers(0, NUM_EDGE_TYPES, size=(num_graphs, e)).astype(np.int32),
        "edge_feature": rng.normal(size=(num_graphs, e, edge_dim)).astype(np.float32),
        "edge_mask": np.ones((num_graphs, e), bool), "current": np.zeros((num_graphs,), np.int32),
    }


def planner_graph(a: dict) -> PlannerGraph:
    """One graph from the arrays (the planner ignores the route tables: built here, compiled away)."""
    a = {k: jnp.asarray(v) for k, v in a.items()}
    n, e = a["node_mask"].shape[-1], a["edge_src"].shape[-1]
    return PlannerGraph(
        viewpoint=jnp.zeros((n,), jnp.int32), node_mask=a["node_mask"], visited=a["visited"],
        node_embedding=a["node_embedding"], step_added=jnp.zeros((n,), jnp.int32), edge_src=a["edge_src"],
        edge_dst=a["edge_dst"], edge_type=a["edge_type"], edge_feature=a["edge_feature"],
        edge_length=jnp.zeros((e,), jnp.float32), edge_mask=a["edge_mask"],
        route_distance=jnp.zeros((n, n), jnp.float32), route_next=jnp.zeros((n, n), jnp.int32),
        current=a["current"], overflow=jnp.zeros((), bool), num_dropped=jnp.zeros((), jnp.int32),
    )
