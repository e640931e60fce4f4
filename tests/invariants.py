"""The reusable invariant checker for every graph op and model that reads a PlannerGraph
(docs/design.md, "Padding and masking rules").

  * `assert_padding_invariant`: more padding (larger N, E, filled with garbage) leaves outputs
    on the real slots unchanged;
  * `assert_no_leak`: garbage (NaN, out-of-range indices, colliding viewpoints) in the padded
    slots of the same graph never reaches the real outputs;
  * `assert_permutation_equivariant`: permuting node (and edge) slots permutes the outputs;
  * `assert_finite`, `assert_grads_reach_every_leaf`;
  * `assert_traces_once`: a jitted function traces once over repeated calls
    (`chex.assert_max_traces`).

Outputs are compared through a `restrict(output, num_nodes, num_edges)` function that returns
the part that must agree (e.g. the first `num_nodes` rows of a node array), so the same helpers
serve graph updates, the GNN, the planner and anything built on them. `random_planner_graph`
builds small graphs with all three edge types by running the real graph updates on a random
navigation graph.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from egp_jax.planning import graph as graph_lib
from egp_jax.planning.graph import PlannerGraph

Restrict = Callable[[Any, int, int], Any]


# ----------------------------------------------------------------------------- graph surgery


def _garbage_like(rng: np.random.Generator, array: np.ndarray, num_nodes: int) -> np.ndarray:
    """Values that would do damage if they leaked: NaN floats, indices out of range or colliding."""
    if array.dtype == bool:
        return rng.random(array.shape) < 0.5
    if np.issubdtype(array.dtype, np.integer):
        return rng.integers(-3, num_nodes + 3, size=array.shape).astype(array.dtype)
    out = rng.normal(size=array.shape).astype(array.dtype) * 1e3
    out[rng.random(array.shape) < 0.5] = np.nan
    return out


def fill_padding(graph: PlannerGraph, seed: int) -> PlannerGraph:
    """The same graph with garbage in every padded node slot, edge slot and route-table entry
    outside the real block (masks stay False there)."""
    rng = np.random.default_rng(seed)
    g = jax.tree.map(np.asarray, graph)
    n = g.viewpoint.shape[0]
    pad_n, pad_e = ~g.node_mask, ~g.edge_mask
    fields = {}
    for name in ("viewpoint", "visited", "node_embedding", "step_added"):
        value = getattr(g, name).copy()
        value[pad_n] = _garbage_like(rng, value[pad_n], n)
        fields[name] = value
    # Padded viewpoints copy real ones, so a lookup that forgets the mask finds a wrong slot.
    if pad_n.any() and g.node_mask.any():
        fields["viewpoint"][pad_n] = rng.choice(g.viewpoint[g.node_mask], size=int(pad_n.sum()))
    for name in ("edge_src", "edge_dst", "edge_type", "edge_feature", "edge_length"):
        value = getattr(g, name).copy()
        value[pad_e] = _garbage_like(rng, value[pad_e], n)
        fields[name] = value
    outside = ~(g.node_mask[:, None] & g.node_mask[None, :])
    distance, next_slot = g.route_distance.copy(), g.route_next.copy()
    distance[outside] = _garbage_like(rng, distance[outside], n)
    next_slot[outside] = _garbage_like(rng, next_slot[outside], n)
    fields.update(route_distance=distance, route_next=next_slot)
    return jax.tree.map(jnp.asarray, g.replace(**fields))


def pad_graph(graph: PlannerGraph, max_nodes: int, max_edges: int, seed: int | None = None) -> PlannerGraph:
    """`graph` with its capacities raised to (max_nodes, max_edges); the new slots are padding,
    clean (as `init` leaves them) or, with a seed, filled with garbage."""
    g = jax.tree.map(np.asarray, graph)
    n, e = g.viewpoint.shape[0], g.edge_src.shape[0]
    if max_nodes < n or max_edges < e:
        raise ValueError(f"pad_graph cannot shrink ({n}, {e}) to ({max_nodes}, {max_edges})")

    def grow(array, size, fill=0):
        width = [(0, size - array.shape[0])] + [(0, 0)] * (array.ndim - 1)
        return np.pad(array, width, constant_values=fill)

    slots = np.arange(max_nodes)
    distance = np.full((max_nodes, max_nodes), graph_lib.NO_ROUTE, np.float32)
    distance[:n, :n] = g.route_distance
    next_slot = np.broadcast_to(slots[:, None], (max_nodes, max_nodes)).astype(np.int32).copy()
    next_slot[:n, :n] = g.route_next
    padded = g.replace(
        viewpoint=grow(g.viewpoint, max_nodes),
        node_mask=grow(g.node_mask, max_nodes, False),
        visited=grow(g.visited, max_nodes, False),
        node_embedding=grow(g.node_embedding, max_nodes),
        step_added=grow(g.step_added, max_nodes),
        edge_src=grow(g.edge_src, max_edges),
        edge_dst=grow(g.edge_dst, max_edges),
        edge_type=grow(g.edge_type, max_edges),
        edge_feature=grow(g.edge_feature, max_edges),
        edge_length=grow(g.edge_length, max_edges),
        edge_mask=grow(g.edge_mask, max_edges, False),
        route_distance=distance,
        route_next=next_slot,
    )
    padded = jax.tree.map(jnp.asarray, padded)
    if seed is None:
        return padded
    # Only the new slots get garbage: the original padding stays as the op under test left it.
    garbage = fill_padding(padded, seed)
    new_n = jnp.arange(max_nodes) >= n
    new_e = jnp.arange(max_edges) >= e
    new_pair = new_n[:, None] | new_n[None, :]
    return padded.replace(
        viewpoint=jnp.where(new_n, garbage.viewpoint, padded.viewpoint),
        visited=jnp.where(new_n, garbage.visited, padded.visited),
        node_embedding=jnp.where(new_n[:, None], garbage.node_embedding, padded.node_embedding),
        step_added=jnp.where(new_n, garbage.step_added, padded.step_added),
        edge_src=jnp.where(new_e, garbage.edge_src, padded.edge_src),
        edge_dst=jnp.where(new_e, garbage.edge_dst, padded.edge_dst),
        edge_type=jnp.where(new_e, garbage.edge_type, padded.edge_type),
        edge_feature=jnp.where(new_e[:, None], garbage.edge_feature, padded.edge_feature),
        edge_length=jnp.where(new_e, garbage.edge_length, padded.edge_length),
        route_distance=jnp.where(new_pair, garbage.route_distance, padded.route_distance),
        route_next=jnp.where(new_pair, garbage.route_next, padded.route_next),
    )


def permute_graph(
    graph: PlannerGraph, node_perm: np.ndarray, edge_perm: np.ndarray | None = None
) -> PlannerGraph:
    """The same graph with slots reordered: new node slot s holds old slot `node_perm[s]`, new
    edge slot k holds old edge `edge_perm[k]`."""
    g = jax.tree.map(np.asarray, graph)
    node_perm = np.asarray(node_perm)
    n = node_perm.shape[0]
    edge_perm = np.arange(g.edge_src.shape[0]) if edge_perm is None else np.asarray(edge_perm)
    inverse = np.argsort(node_perm)

    def relabel(slot):  # garbage indices out of range stay as they are
        slot = np.asarray(slot)
        return np.where((slot >= 0) & (slot < n), inverse[np.clip(slot, 0, n - 1)], slot).astype(np.int32)

    permuted = g.replace(
        viewpoint=g.viewpoint[node_perm],
        node_mask=g.node_mask[node_perm],
        visited=g.visited[node_perm],
        node_embedding=g.node_embedding[node_perm],
        step_added=g.step_added[node_perm],
        edge_src=relabel(g.edge_src[edge_perm]),
        edge_dst=relabel(g.edge_dst[edge_perm]),
        edge_type=g.edge_type[edge_perm],
        edge_feature=g.edge_feature[edge_perm],
        edge_length=g.edge_length[edge_perm],
        edge_mask=g.edge_mask[edge_perm],
        route_distance=g.route_distance[np.ix_(node_perm, node_perm)],
        route_next=relabel(g.route_next[np.ix_(node_perm, node_perm)]),
        current=relabel(g.current),
    )
    return jax.tree.map(jnp.asarray, permuted)


def graph_prefix(graph: PlannerGraph, num_nodes: int, num_edges: int) -> PlannerGraph:
    """The first `num_nodes` node slots and `num_edges` edge slots of `graph`."""
    n, e = slice(0, num_nodes), slice(0, num_edges)
    return graph.replace(
        viewpoint=graph.viewpoint[n], node_mask=graph.node_mask[n], visited=graph.visited[n],
        node_embedding=graph.node_embedding[n], step_added=graph.step_added[n],
        edge_src=graph.edge_src[e], edge_dst=graph.edge_dst[e], edge_type=graph.edge_type[e],
        edge_feature=graph.edge_feature[e], edge_length=graph.edge_length[e], edge_mask=graph.edge_mask[e],
        route_distance=graph.route_distance[n, n], route_next=graph.route_next[n, n],
    )


def graph_real_part(graph: PlannerGraph) -> dict[str, np.ndarray]:
    """Every field with padded entries (and route entries outside the real block) zeroed."""
    g = jax.tree.map(np.asarray, graph)
    node, edge = g.node_mask, g.edge_mask
    block = node[:, None] & node[None, :]
    out = {}
    for name in ("viewpoint", "visited", "node_embedding", "step_added"):
        value = getattr(g, name)
        out[name] = np.where(node.reshape(node.shape + (1,) * (value.ndim - 1)), value, 0)
    for name in ("edge_src", "edge_dst", "edge_type", "edge_feature", "edge_length"):
        value = getattr(g, name)
        out[name] = np.where(edge.reshape(edge.shape + (1,) * (value.ndim - 1)), value, 0)
    out.update(
        node_mask=node, edge_mask=edge,
        route_distance=np.where(block, g.route_distance, 0), route_next=np.where(block, g.route_next, 0),
        current=g.current, overflow=g.overflow, num_dropped=g.num_dropped,
    )
    return out


def restrict_graph(graph: PlannerGraph, num_nodes: int, num_edges: int) -> dict[str, np.ndarray]:
    """A `Restrict` for ops that return a graph: its real part within the first slots, after
    checking that no slot beyond them became real."""
    assert not np.any(np.asarray(graph.node_mask)[num_nodes:]), "a node was written past the original capacity"
    assert not np.any(np.asarray(graph.edge_mask)[num_edges:]), "an edge was written past the original capacity"
    return graph_real_part(graph_prefix(graph, num_nodes, num_edges))


def permute_graph_output(
    graph: PlannerGraph, node_perm: np.ndarray, edge_perm: np.ndarray | None = None
) -> dict:
    """The real part of a graph output permuted as `permute_graph` permutes its input."""
    return graph_real_part(permute_graph(graph, node_perm, edge_perm))


# ----------------------------------------------------------------------------- assertions


def assert_trees_close(
    actual: Any, expected: Any, atol: float = 1e-5, rtol: float = 1e-5, what: str = ""
) -> None:
    """Leaf-wise allclose (exact for ints and bools), naming the first leaf that differs."""
    actual_leaves, actual_tree = jax.tree_util.tree_flatten_with_path(actual)
    expected_leaves, expected_tree = jax.tree_util.tree_flatten_with_path(expected)
    assert actual_tree == expected_tree, f"{what}: structures differ: {actual_tree} vs {expected_tree}"
    for (path, a), (_, b) in zip(actual_leaves, expected_leaves):
        a, b = np.asarray(a), np.asarray(b)
        name = f"{what}{jax.tree_util.keystr(path)}"
        assert a.shape == b.shape, f"{name}: shape {a.shape} != {b.shape}"
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, atol=atol, rtol=rtol, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)


def assert_finite(tree: Any) -> None:
    """Every float leaf is finite."""
    floats = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    chex.assert_tree_all_finite(floats)


def assert_padding_invariant(
    fn: Callable[[PlannerGraph], Any], graph: PlannerGraph, restrict: Restrict, *,
    extra_nodes: int = 5, extra_edges: int = 7, seed: int = 0, atol: float = 1e-5, rtol: float = 1e-5,
) -> None:
    """fn on `graph` and on the graph padded with garbage slots agree on the real slots."""
    n, e = graph.max_nodes, graph.max_edges
    small = fn(graph)
    big = fn(pad_graph(graph, n + extra_nodes, e + extra_edges, seed=seed))
    assert_trees_close(restrict(big, n, e), restrict(small, n, e), atol, rtol, "padding invariance")


def assert_no_leak(
    fn: Callable[[PlannerGraph], Any], graph: PlannerGraph, restrict: Restrict, *,
    seeds: Sequence[int] = (1, 2), atol: float = 1e-5, rtol: float = 1e-5,
) -> None:
    """Garbage in the padded slots of `graph` changes nothing on the real outputs."""
    n, e = graph.max_nodes, graph.max_edges
    clean = restrict(fn(graph), n, e)
    for seed in seeds:
        assert_trees_close(restrict(fn(fill_padding(graph, seed)), n, e), clean, atol, rtol, f"leak (seed {seed})")


def assert_permutation_equivariant(
    fn: Callable[[PlannerGraph], Any], graph: PlannerGraph, node_perm: np.ndarray,
    permute_output: Callable[[Any, np.ndarray], Any], *, edge_perm: np.ndarray | None = None,
    view: Callable[[Any], Any] = lambda output: output, atol: float = 1e-5, rtol: float = 1e-5,
) -> None:
    """view(fn(permuted graph)) == permute_output(fn(graph), node_perm).

    `view` maps an output to what `permute_output` returns (e.g. `graph_real_part` when
    `permute_output` is `permute_graph_output`).
    """
    actual = view(fn(permute_graph(graph, node_perm, edge_perm)))
    expected = permute_output(fn(graph), node_perm)
    assert_trees_close(actual, expected, atol, rtol, "permutation equivariance")


def assert_traces_once(fn: Callable, arg_sets: Sequence[tuple]) -> list:
    """Jits `fn` under `chex.assert_max_traces(n=1)` and calls it on every argument tuple
    (which must share shapes and dtypes); returns the results."""
    chex.clear_trace_counter()

    # A named wrapper: chex refuses functions whose repr mentions a transform (e.g. "vmap.").
    def traced(*args):
        return fn(*args)

    jitted = jax.jit(chex.assert_max_traces(traced, n=1))
    return [jax.block_until_ready(jitted(*args)) for args in arg_sets]


def random_params(init_fn: Callable, *args: Any, seed: int = 0, scale: float = 0.3) -> Any:
    """Parameters shaped as `init_fn(key, *args)` returns them, drawn N(0, scale^2) in numpy.

    Skips compiling the module's initialisers (the GRU's orthogonal init alone costs seconds
    of XLA compile on CPU); every leaf, biases included, is nonzero so gradient checks bite.
    """
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(init_fn, jax.random.key(0), *args)
    return jax.tree.map(lambda s: jnp.asarray(rng.normal(scale=scale, size=s.shape), s.dtype), shapes)


def assert_grads_reach_every_leaf(grads: Any) -> None:
    """Every gradient leaf is finite and has at least one nonzero entry (names the culprits)."""
    assert_finite(grads)
    dead = [
        jax.tree_util.keystr(path)
        for path, leaf in jax.tree_util.tree_flatten_with_path(grads)[0]
        if not np.any(np.asarray(leaf) != 0)
    ]
    assert not dead, f"no gradient reaches {dead}"


# ----------------------------------------------------------------------------- random graphs


def random_navigation_graph(seed: int, num_viewpoints: int = 40, k: int = 3, max_degree: int = 10):
    """A random planar navigation graph: positions [V, 2], neighbours [V, D], mask [V, D] with
    D = max_degree (each viewpoint joined to its k nearest, symmetrised)."""
    rng = np.random.default_rng(seed)
    positions = rng.uniform(0.0, 10.0, size=(num_viewpoints, 2))
    gap = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    np.fill_diagonal(gap, np.inf)
    adjacent = np.zeros((num_viewpoints, num_viewpoints), bool)
    nearest = np.argsort(gap, axis=1)[:, :k]
    adjacent[np.arange(num_viewpoints)[:, None], nearest] = True
    adjacent |= adjacent.T
    degree = adjacent.sum(1)
    if degree.max() > max_degree:
        raise ValueError(f"random navigation graph {seed} has degree {degree.max()} > {max_degree}")
    neighbors = np.tile(np.arange(num_viewpoints)[:, None], (1, max_degree))
    mask = np.zeros_like(neighbors, bool)
    for v in range(num_viewpoints):
        row = np.flatnonzero(adjacent[v])
        neighbors[v, : len(row)] = row
        mask[v, : len(row)] = True
    return positions, neighbors, mask


# `init` runs dozens of tiny ops; jitted, it compiles once per shape instead of once per op.
init_graph = jax.jit(graph_lib.init, static_argnums=(0, 1, 2, 3))


@functools.lru_cache(maxsize=None)
def jitted_graph_ops(top_k: int):
    """(expand with this top_k, visit), jitted once per process so test files share compiles."""
    expand = jax.jit(functools.partial(graph_lib.expand, top_k=top_k))
    visit = jax.jit(graph_lib.visit)
    return expand, visit


def random_planner_graph(
    seed: int, *, max_nodes: int = 20, max_edges: int = 40, node_dim: int = 8, edge_dim: int = 4,
    num_decisions: int = 3, top_k: int = 16, num_viewpoints: int = 40,
) -> PlannerGraph:
    """A graph built by the real updates: expand at the start, then `num_decisions` times jump to
    a random frontier node, visit and expand. Has FORWARD, BACKWARD and FRONTIER edges once
    `num_decisions >= 1`."""
    rng = np.random.default_rng(seed)
    positions, neighbors, mask = random_navigation_graph(seed, num_viewpoints)
    location = rng.normal(size=(num_viewpoints, node_dim)).astype(np.float32)
    candidate = rng.normal(size=(num_viewpoints, node_dim)).astype(np.float32)
    direction = rng.normal(size=(2, edge_dim)).astype(np.float32)
    expand, visit = jitted_graph_ops(top_k)
    start = int(rng.integers(num_viewpoints))
    g = init_graph(max_nodes, max_edges, node_dim, edge_dim, start, jnp.asarray(location[start]))

    def observe(g, step):
        here = int(np.asarray(g.viewpoint)[int(g.current)])
        nbrs = neighbors[here]
        offset = positions[nbrs] - positions[here]
        length = np.linalg.norm(offset, axis=-1).astype(np.float32)
        feature = (offset / np.maximum(length, 1e-6)[:, None]) @ direction
        return expand(
            g, jnp.asarray(nbrs, jnp.int32), jnp.asarray(mask[here]), jnp.asarray(candidate[nbrs]),
            jnp.asarray(feature, jnp.float32), jnp.asarray(length),
            jnp.asarray(rng.normal(size=len(nbrs)), jnp.float32),
            step=step,
        )

    g = observe(g, 0)
    for step in range(1, num_decisions + 1):
        frontier = np.flatnonzero(np.asarray(g.node_mask) & ~np.asarray(g.visited))
        if len(frontier) == 0:
            break
        target = int(rng.choice(frontier))
        g = visit(g, target, jnp.asarray(location[int(np.asarray(g.viewpoint)[target])]))
        g = observe(g, step)
    return g
