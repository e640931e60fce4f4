"""Example: EGPPlanner composed inside another Flax linen model, trained with optax.

`GoalFinder` encodes raw node features with its own Dense layer, writes them into the
PlannerGraph, plans with EGPPlanner on a context vector built from a query, and is trained to
pick the frontier node whose raw feature the query describes. The graphs are explored grids built
with the pure graph updates of egp_jax.planning.graph.

Run: python -m experiments.compose_planner [--steps 60] [--batch 16]
"""
from __future__ import annotations

import argparse
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from egp_jax.planning import graph as graph_lib
from egp_jax.planning.graph import PlannerGraph
from egp_jax.planning.masking import masked_log_softmax
from egp_jax.planning.planner import EGPPlanner, PlannerConfig
from egp_jax.xla_setup import single_threaded_eigen

__all__ = ["explored_grid", "GoalFinder", "main"]

FEATURE_DIM, EDGE_DIM, SIDE = 8, 2, 6
MAX_NODES, MAX_EDGES = graph_lib.default_capacity(max_decisions=4, max_degree=4)


class GoalFinder(nn.Module):
    """Raw node features + query -> logits over the planner's valid actions."""

    planner: PlannerConfig
    node_dim: int = 16

    @nn.compact
    def __call__(self, graph: PlannerGraph, query: jax.Array) -> tuple[jax.Array, jax.Array]:
        encoded = nn.relu(nn.Dense(self.node_dim, name="node_encoder")(graph.node_embedding))
        context = nn.tanh(nn.Dense(self.node_dim, name="query_encoder")(query))
        out = EGPPlanner(self.planner, name="planner")(graph.replace(node_embedding=encoded), context)
        return out.logits, out.action_mask


def explored_grid(rng: np.random.Generator) -> tuple[PlannerGraph, int, np.ndarray]:
    """A 6x6 grid explored for 4 decisions; returns (graph, goal frontier slot, query)."""
    features = rng.normal(size=(SIDE * SIDE, FEATURE_DIM)).astype(np.float32)
    init, expand, visit = _graph_ops()
    start = int(rng.integers(SIDE * SIDE))
    graph = init(MAX_NODES, MAX_EDGES, FEATURE_DIM, EDGE_DIM, start, jnp.asarray(features[start]))
    for step in range(5):
        here = int(np.asarray(graph.viewpoint)[int(graph.current)])
        row, col = divmod(here, SIDE)
        moves = [(row - 1, col), (row + 1, col), (row, col - 1), (row, col + 1)]
        valid = np.array([0 <= r < SIDE and 0 <= c < SIDE for r, c in moves])
        cand = np.array([r * SIDE + c if ok else here for (r, c), ok in zip(moves, valid)], np.int32)
        direction = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], np.float32)
        score = jnp.asarray(rng.normal(size=4), jnp.float32)
        graph = expand(graph, jnp.asarray(cand), jnp.asarray(valid), jnp.asarray(features[cand]),
                       jnp.asarray(direction), jnp.ones(4), score, step=step)
        frontier = np.flatnonzero(np.asarray(graph.node_mask & ~graph.visited))
        if step < 4:
            target = int(rng.choice(frontier))
            graph = visit(graph, target, jnp.asarray(features[int(np.asarray(graph.viewpoint)[target])]))
    goal = int(rng.choice(np.flatnonzero(np.asarray(graph.node_mask & ~graph.visited))))
    query = np.asarray(graph.node_embedding)[goal] + 0.1 * rng.normal(size=FEATURE_DIM).astype(np.float32)
    return graph, goal, query


@functools.lru_cache(maxsize=None)
def _graph_ops():
    """The graph updates, jitted once (init's sizes are static)."""
    init = jax.jit(graph_lib.init, static_argnums=(0, 1, 2, 3))
    return init, jax.jit(functools.partial(graph_lib.expand, top_k=4)), jax.jit(graph_lib.visit)


def main(argv: list[str] | None = None) -> list[float]:
    """Trains GoalFinder for `--steps` Adam steps cycling over 4 batches; prints and returns the losses."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--batch", type=int, default=16)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    planner = PlannerConfig(num_proxies=4, pool_dim=16, plan_dim=32, pool_steps=2, plan_steps=2, num_channels=2)
    model = GoalFinder(planner)
    batch_apply = jax.vmap(model.apply, in_axes=(None, 0, 0))

    def sample_batch():
        graphs, goals, queries = zip(*(explored_grid(rng) for _ in range(args.batch)))
        stacked = jax.tree.map(lambda *x: jnp.stack(x), *graphs)
        return stacked, jnp.asarray(goals), jnp.asarray(np.stack(queries))

    graphs, goals, queries = sample_batch()
    params = jax.jit(model.init)(jax.random.key(0), jax.tree.map(lambda x: x[0], graphs), queries[0])
    optimizer = optax.adam(3e-3)
    opt_state = optimizer.init(params)

    def loss_fn(params, graphs, goals, queries):
        logits, mask = batch_apply(params, graphs, queries)
        logp = masked_log_softmax(logits, mask)
        return -jnp.mean(jnp.take_along_axis(logp, goals[:, None], axis=1))

    @jax.jit
    def train_step(params, opt_state, graphs, goals, queries):
        loss, grads = jax.value_and_grad(loss_fn)(params, graphs, goals, queries)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    batches = [(graphs, goals, queries)] + [sample_batch() for _ in range(3)]
    losses = []
    for step in range(args.steps):
        params, opt_state, loss = train_step(params, opt_state, *batches[step % len(batches)])
        losses.append(float(loss))
        if step % 10 == 0 or step == args.steps - 1:
            print(f"step {step:3d}  loss {losses[-1]:.3f}")
    return losses


if __name__ == "__main__":
    single_threaded_eigen()
    main()
