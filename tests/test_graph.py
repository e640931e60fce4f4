"""Tests for egp_jax.planning.graph: a pure-Python reference model, networkx routes, overflow, invariants."""
from __future__ import annotations

import functools

import invariants
import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

from egp_jax.planning import graph as graph_lib
from egp_jax.planning.graph import NO_ROUTE, EdgeType

FWD, BWD, FRO = int(EdgeType.FORWARD), int(EdgeType.BACKWARD), int(EdgeType.FRONTIER)


ops = invariants.jitted_graph_ops
init = invariants.init_graph
route = jax.jit(graph_lib.route, static_argnums=3)
find_slot = jax.jit(graph_lib.find_slot)


def dist(g, i, j):
    return float(np.asarray(g.route_distance)[i, j])


class ReferenceGraph:
    """The graph semantics written with dicts keyed by viewpoint (independent of slots)."""

    def __init__(self, start, embedding):
        self.nodes = {start: dict(visited=True, embedding=np.asarray(embedding), step=0)}
        self.edges = {}  # (src viewpoint, dst viewpoint) -> (type, feature, length)
        self.current = start

    def expand(self, viewpoint, mask, embedding, feature, length, score, top_k, step):
        valid = [i for i in range(len(viewpoint)) if mask[i] and viewpoint[i] != self.current]
        kept, seen = [], set()
        for i in sorted(valid, key=lambda i: (-score[i], i)):
            if viewpoint[i] not in seen:
                seen.add(viewpoint[i])
                kept.append(i)
        c = self.current
        for i in kept[:top_k]:
            x, edge = int(viewpoint[i]), (np.asarray(feature[i]), float(length[i]))
            if x not in self.nodes:
                self.nodes[x] = dict(visited=False, embedding=np.asarray(embedding[i]), step=step)
                self.edges[(c, x)] = (FRO,) + edge
            elif self.nodes[x]["visited"]:
                if (c, x) not in self.edges and (x, c) not in self.edges:
                    self.edges[(c, x)] = (FWD,) + edge
                    self.edges[(x, c)] = (BWD,) + edge
            elif (c, x) not in self.edges:
                self.edges[(c, x)] = (FRO,) + edge

    def visit(self, x, embedding):
        node = self.nodes[x]
        node["embedding"] = np.asarray(embedding)
        if not node["visited"]:
            node["visited"] = True
            for (s, d), (kind, feature, length) in list(self.edges.items()):
                if d == x and kind == FRO:
                    self.edges[(s, d)] = (FWD, feature, length)
                    self.edges[(d, s)] = (BWD, feature, length)
        self.current = x


def assert_matches_reference(g, ref):
    g = jax.tree.map(np.asarray, g)
    real = np.flatnonzero(g.node_mask)
    vps = g.viewpoint[real]
    assert sorted(vps.tolist()) == sorted(ref.nodes), "node sets differ (or a viewpoint has two slots)"
    for s in real:
        node = ref.nodes[int(g.viewpoint[s])]
        assert bool(g.visited[s]) == node["visited"]
        assert int(g.step_added[s]) == node["step"]
        np.testing.assert_allclose(g.node_embedding[s], node["embedding"], rtol=1e-6)
    edges = {}
    for k in np.flatnonzero(g.edge_mask):
        key = (int(g.viewpoint[g.edge_src[k]]), int(g.viewpoint[g.edge_dst[k]]))
        assert key not in edges, f"duplicate edge {key}"
        assert g.node_mask[g.edge_src[k]] and g.node_mask[g.edge_dst[k]], "edge to a padded slot"
        edges[key] = (int(g.edge_type[k]), g.edge_feature[k], float(g.edge_length[k]))
    assert set(edges) == set(ref.edges)
    for key, (kind, feature, length) in ref.edges.items():
        assert edges[key][0] == kind, f"edge {key} has type {edges[key][0]}, expected {kind}"
        np.testing.assert_allclose(edges[key][1], feature, rtol=1e-6)
        assert edges[key][2] == pytest.approx(length, rel=1e-6)
    assert int(g.viewpoint[g.current]) == ref.current
    assert g.visited[g.current]


def restricted_distances(g):
    """networkx all pairs: shortest path over the undirected edges with visited intermediates."""
    g = jax.tree.map(np.asarray, g)
    real = np.flatnonzero(g.node_mask)
    full = nx.Graph()
    full.add_nodes_from(real.tolist())
    for k in np.flatnonzero(g.edge_mask):
        u, v, w = int(g.edge_src[k]), int(g.edge_dst[k]), float(g.edge_length[k])
        if not full.has_edge(u, v) or full[u][v]["weight"] > w:
            full.add_edge(u, v, weight=w)
    visited = set(np.flatnonzero(g.node_mask & g.visited).tolist())
    out = {}
    for i in real:
        for j in real:
            sub = full.subgraph(visited | {int(i), int(j)})
            try:
                out[int(i), int(j)] = nx.dijkstra_path_length(sub, int(i), int(j))
            except nx.NetworkXNoPath:
                out[int(i), int(j)] = None
    return out, full, visited


@functools.partial(jax.jit, static_argnums=2)
def all_routes(g, pairs, max_hops):
    return jax.vmap(lambda s, t: graph_lib.route(g, s, t, max_hops))(pairs[:, 0], pairs[:, 1])


def assert_routes_match_networkx(g):
    expected, full, visited = restricted_distances(g)
    pairs = np.array(sorted(expected), dtype=np.int32)
    max_hops = g.max_nodes
    hops, hop_mask = jax.tree.map(np.asarray, all_routes(g, jnp.asarray(pairs), max_hops))
    table = np.asarray(g.route_distance)
    for (i, j), row_hops, row_mask in zip(pairs, hops, hop_mask):
        want = expected[int(i), int(j)]
        if want is None:
            assert table[i, j] == NO_ROUTE, f"route {i}->{j} should be unknown"
            assert not row_mask.any()
            continue
        assert table[i, j] == pytest.approx(want, rel=1e-5, abs=1e-5), f"distance {i}->{j}"
        path = [int(i)] + row_hops[row_mask].tolist()
        if i == j:
            assert not row_mask.any()
            continue
        assert path[-1] == j, f"route {i}->{j} does not end at the target: {path}"
        assert np.all(row_mask[: row_mask.sum()]), "hop mask must be a prefix"
        assert all(p in visited for p in path[1:-1]), f"route {path} passes a frontier node"
        walked = sum(full[a][b]["weight"] for a, b in zip(path[:-1], path[1:]))  # KeyError: no edge
        assert walked == pytest.approx(want, rel=1e-5, abs=1e-5)


EPISODE_NODES, EPISODE_EDGES = 48, 96  # one shape for every episode case (one compile per top_k)


def drive_episode(seed, num_decisions, top_k, num_viewpoints=40, node_dim=8, edge_dim=4, revisits=True):
    """Runs the same random episode on the JAX graph and the reference; checks after every op."""
    rng = np.random.default_rng(seed)
    positions, neighbors, mask = invariants.random_navigation_graph(seed, num_viewpoints)
    max_degree = int(mask.sum(1).max())
    bound_nodes, bound_edges = graph_lib.default_capacity(num_decisions, max_degree, top_k)
    assert bound_nodes <= EPISODE_NODES and bound_edges <= EPISODE_EDGES
    expand, visit = ops(top_k)
    location = rng.normal(size=(num_viewpoints, node_dim)).astype(np.float32)
    start = int(rng.integers(num_viewpoints))
    g = init(EPISODE_NODES, EPISODE_EDGES, node_dim, edge_dim, start, jnp.asarray(location[start]))
    ref = ReferenceGraph(start, location[start])
    for step in range(num_decisions + 1):
        here = ref.current
        nbrs = neighbors[here]
        args = dict(
            cand_viewpoint=nbrs.astype(np.int32),
            cand_mask=mask[here],
            cand_embedding=rng.normal(size=(len(nbrs), node_dim)).astype(np.float32),
            cand_edge_feature=rng.normal(size=(len(nbrs), edge_dim)).astype(np.float32),
            cand_length=np.linalg.norm(positions[nbrs] - positions[here], axis=-1).astype(np.float32),
            cand_score=rng.normal(size=len(nbrs)).astype(np.float32),
        )
        g = expand(g, **{key: jnp.asarray(v) for key, v in args.items()}, step=step)
        ref.expand(*args.values(), top_k=top_k, step=step)
        assert_matches_reference(g, ref)
        if step == num_decisions:
            break
        frontier = [x for x, node in ref.nodes.items() if not node["visited"]]
        seen = [x for x, node in ref.nodes.items() if node["visited"]]
        pool = frontier + (seen if revisits else [])
        target = int(rng.choice(pool if pool else seen))
        slot = int(np.flatnonzero(np.asarray(g.node_mask) & (np.asarray(g.viewpoint) == target))[0])
        g = visit(g, slot, jnp.asarray(location[target]))
        ref.visit(target, location[target])
        assert_matches_reference(g, ref)
    assert not bool(g.overflow) and int(g.num_dropped) == 0
    # default_capacity's bound holds even with revisits and re-expansions.
    assert int(g.num_nodes) <= bound_nodes and int(g.num_edges) <= bound_edges
    return g


@pytest.mark.parametrize(
    "max_decisions, max_degree, top_k, expected",
    [
        (10, 13, 16, (134, 266)),  # R2R: 1 + 13 + 10 * 12
        (20, 13, 16, (254, 506)),  # R4R's 20 decisions
        (10, 13, 3, (34, 66)),  # 1 + 3 + 10 * 3
        (0, 13, 16, (14, 26)),
        (5, 4, 4, (20, 38)),  # 1 + 4 + 5 * 3
    ],
)
def test_default_capacity(max_decisions, max_degree, top_k, expected):
    assert graph_lib.default_capacity(max_decisions, max_degree, top_k) == expected


def test_default_capacity_rejects_bad_arguments():
    with pytest.raises(ValueError, match="top_k"):
        graph_lib.default_capacity(10, 13, 0)


@pytest.mark.parametrize(
    "seed, num_decisions, top_k, revisits",
    [(0, 6, 16, True), (1, 6, 3, True), (2, 8, 3, False), (3, 5, 16, False)],
)
def test_episode_matches_reference_and_networkx(seed, num_decisions, top_k, revisits):
    g = drive_episode(seed, num_decisions, top_k, revisits=revisits)
    assert_routes_match_networkx(g)


HAND = dict(max_nodes=8, max_edges=16, node_dim=2, edge_dim=1)  # the shape of the hand-made cases


def candidates(vps, scores=None, d=2, de=1, lengths=None, mask=None, width=4):
    """Expand arguments for viewpoints `vps`, padded with masked candidates to `width`."""
    n = len(vps)
    pad = width - n
    scores = np.zeros(n) if scores is None else np.asarray(scores)
    lengths = np.ones(n) if lengths is None else np.asarray(lengths)
    mask = np.ones(n, bool) if mask is None else np.asarray(mask)
    return dict(
        cand_viewpoint=jnp.asarray(np.concatenate([vps, np.full(pad, 9999)]), jnp.int32),
        cand_mask=jnp.asarray(np.concatenate([mask, np.zeros(pad, bool)])),
        cand_embedding=jnp.arange(width * d, dtype=jnp.float32).reshape(width, d),
        cand_edge_feature=jnp.ones((width, de)),
        cand_length=jnp.asarray(np.concatenate([lengths, np.ones(pad)]), jnp.float32),
        cand_score=jnp.asarray(np.concatenate([scores, np.zeros(pad)]), jnp.float32),
    )


def test_routes_on_hand_graph():
    # A(0) -1- B -2- C, A -5- C; D frontier off C (1). After visiting B: A->C is 3 through B.
    expand, visit = ops(16)
    g = init(**HAND, start_viewpoint=10, start_embedding=jnp.zeros(2))
    g = expand(g, **candidates([11, 12], scores=[1, 0], lengths=[1.0, 5.0]), step=0)  # B slot 1, C slot 2
    assert dist(g, 1, 2) == 6.0  # B - A - C: A is visited
    g = visit(g, 1, jnp.ones(2))
    g = expand(g, **candidates([10, 12], lengths=[1.0, 2.0]), step=1)
    assert dist(g, 0, 2) == 3.0
    hops, hop_mask = route(g, 0, 2, 4)
    np.testing.assert_array_equal(hops, [1, 2, 2, 2])
    np.testing.assert_array_equal(hop_mask, [True, True, False, False])
    g = visit(g, 2, jnp.ones(2))
    g = expand(g, **candidates([13], lengths=[1.0]), step=2)
    assert dist(g, 0, 3) == 4.0 and dist(g, 3, 0) == 4.0
    hops, hop_mask = route(g, 0, 3, 2)  # truncated: 3 hops needed
    np.testing.assert_array_equal(np.asarray(hops)[np.asarray(hop_mask)], [1, 2])
    for source, target in [(0, 0), (0, 7), (-1, 2), (0, 99)]:
        assert not np.any(route(g, source, target, 4)[1]), (source, target)


def assert_well_formed(g):
    g = jax.tree.map(np.asarray, g)
    real = g.edge_mask
    assert np.all(g.node_mask[g.edge_src[real]]) and np.all(g.node_mask[g.edge_dst[real]])
    pairs = list(zip(g.edge_src[real].tolist(), g.edge_dst[real].tolist()))
    assert len(pairs) == len(set(pairs))
    vps = g.viewpoint[g.node_mask]
    assert len(vps) == len(set(vps.tolist()))
    frontier = g.node_mask & ~g.visited
    # Every frontier node is reachable: it has an incoming FRONTIER edge.
    for s in np.flatnonzero(frontier):
        assert np.any(real & (g.edge_dst == s) & (g.edge_type == FRO)), f"orphan frontier node {s}"


def real_viewpoints(g):
    return sorted(np.asarray(g.viewpoint)[np.asarray(g.node_mask)].tolist())


def test_node_overflow_keeps_the_best_and_counts_the_rest():
    expand, visit = ops(16)
    g = init(**HAND, start_viewpoint=0, start_embedding=jnp.zeros(2))
    g = expand(g, **candidates([1, 2, 3, 4]), step=0)  # 5 of 8 node slots
    g = visit(g, find_slot(g, 1)[0], jnp.ones(2))
    g = expand(g, **candidates([10, 11, 12, 13], scores=[0, 3, 1, 2]), step=1)  # 3 slots left
    assert bool(g.overflow) and int(g.num_dropped) == 2  # node 10 and its edge
    assert real_viewpoints(g) == [0, 1, 2, 3, 4, 11, 12, 13]
    assert_well_formed(g)
    g = visit(g, find_slot(g, 11)[0], jnp.ones(2))
    g = expand(g, **candidates([20, 21, 1, 12]), step=2)  # full: 2 new dropped; 12 gains an edge
    assert int(g.num_dropped) == 2 + 4
    assert int(g.num_nodes) == 8
    slot_11, slot_12 = find_slot(g, 11)[0], find_slot(g, 12)[0]
    assert np.any(np.asarray(g.edge_mask & (g.edge_src == slot_11) & (g.edge_dst == slot_12)))
    assert_well_formed(g)


@pytest.mark.parametrize(
    "first, second, scores, kept, dropped",
    [
        ([1, 2, 3, 4], [5, 6], [0, 1], [0, 1, 2, 3, 4], 1 + 4),  # twin, then 2 nodes + 2 edges
        ([1, 2], [5, 6, 7], [0, 2, 1], [0, 1, 2, 6], 4),  # 1 edge slot left: the best candidate
    ],
)
def test_edge_overflow_admits_no_orphan_node(first, second, scores, kept, dropped):
    expand, visit = ops(16)
    g = init(8, 4, 2, 1, 0, jnp.zeros(2))
    g = expand(g, **candidates(first), step=0)
    assert not bool(g.overflow)
    g = visit(g, find_slot(g, 1)[0], jnp.ones(2))
    g = expand(g, **candidates(second, scores=scores), step=1)
    assert bool(g.overflow) and int(g.num_dropped) == dropped
    assert real_viewpoints(g) == kept
    assert_well_formed(g)


def test_visit_overflow_drops_twins_but_retypes():
    expand, visit = ops(16)
    g = init(8, 4, 2, 1, 0, jnp.zeros(2))
    g = expand(g, **candidates([1, 2, 3, 4]), step=0)  # fills all 4 edge slots
    g = visit(g, 1, jnp.ones(2))
    assert bool(g.overflow) and int(g.num_dropped) == 1
    edge = int(np.flatnonzero(np.asarray(g.edge_dst) == 1)[0])
    assert int(g.edge_type[edge]) == FWD
    assert int(g.num_edges) == 4
    assert dist(g, 2, 3) == 2.0
    assert_well_formed(g)


def test_known_viewpoint_gets_no_second_slot():
    expand, _ = ops(16)
    g0 = init(**HAND, start_viewpoint=7, start_embedding=jnp.zeros(2))
    g1 = expand(g0, **candidates([1, 2, 3]), step=0)
    g2 = expand(g1, **candidates([3, 2, 1], scores=[5.0, 1.0, 2.0]), step=1)
    invariants.assert_trees_close(invariants.graph_real_part(g2), invariants.graph_real_part(g1))
    # Repeats within one observation and the current viewpoint itself are ignored.
    g3 = expand(g0, **candidates([4, 4, 7, 5], scores=[0.0, 1.0, 9.0, 0.0]), step=0)
    assert sorted(np.asarray(g3.viewpoint)[np.asarray(g3.node_mask)].tolist()) == [4, 5, 7]
    assert int(g3.num_edges) == 2
    slot, found = find_slot(g3, 4)
    assert bool(found)
    np.testing.assert_array_equal(g3.node_embedding[slot], [2.0, 3.0])  # the higher-scored copy


def test_visit_retypes_edges():
    expand, visit = ops(16)
    g = init(**HAND, start_viewpoint=0, start_embedding=jnp.zeros(2))
    g = expand(g, **candidates([1, 2], scores=[1, 0]), step=0)  # slots 1 (vp 1), 2 (vp 2)
    g = visit(g, 1, jnp.full(2, 9.0))
    g = expand(g, **candidates([0, 2, 3]), step=1)  # vp 0: already joined; vp 2: FRONTIER 1 -> 2; vp 3 new
    g = visit(g, 2, jnp.full(2, 8.0))

    def typed(g):
        g = jax.tree.map(np.asarray, g)
        vp = g.viewpoint
        rows = zip(g.edge_src, g.edge_dst, g.edge_type, g.edge_mask)
        return {(int(vp[s]), int(vp[d]), int(t)) for s, d, t, m in rows if m}

    assert typed(g) == {(0, 1, FWD), (1, 0, BWD), (0, 2, FWD), (2, 0, BWD), (1, 2, FWD), (2, 1, BWD), (1, 3, FRO)}
    np.testing.assert_array_equal(g.node_embedding[2], [8.0, 8.0])
    assert int(g.current) == 2
    before = g
    g = visit(g, 0, jnp.full(2, -1.0))  # already visited: `current` moves, the embedding is refreshed
    assert int(g.current) == 0
    np.testing.assert_array_equal(g.node_embedding[0], [-1.0, -1.0])
    moved = ("current", "node_embedding")
    unchanged = lambda g: {k: v for k, v in invariants.graph_real_part(g).items() if k not in moved}
    invariants.assert_trees_close(unchanged(g), unchanged(before))
    g = visit(g, 7, jnp.zeros(2))  # padding slot: no-op
    assert int(g.current) == 0 and int(g.num_nodes) == 4


@pytest.mark.parametrize(
    "scores, mask, top_k, kept",
    [
        ([0.1, 0.9, 0.5, 0.3], None, 2, [2, 3]),
        ([0.1, 0.9, 0.5, 0.3], None, 16, [1, 2, 3, 4]),
        ([0.1, 0.9, 0.5, 0.3], [True, False, True, True], 2, [3, 4]),
        ([0.5, 0.5, 0.5, 0.5], None, 2, [1, 2]),  # ties go to the lower index
    ],
)
def test_top_k_selection(scores, mask, top_k, kept):
    expand, _ = ops(top_k)
    g = init(**HAND, start_viewpoint=0, start_embedding=jnp.zeros(2))
    g = expand(g, **candidates([1, 2, 3, 4], scores=scores, mask=mask), step=0)
    assert sorted(np.asarray(g.viewpoint)[np.asarray(g.node_mask)][1:].tolist()) == kept


def update_sequence(seed):
    """fn(graph) -> graph: one expand (with known and new viewpoints) then a visit and a route."""
    rng = np.random.default_rng(seed)
    scores, lengths = rng.normal(size=6), rng.uniform(0.5, 2.0, size=6)
    expand, visit = ops(16)

    def fn(g):
        known = np.asarray(g.viewpoint)[np.asarray(g.node_mask)][:3].tolist()
        vps = known + [100, 101, 102]
        args = candidates(vps, scores=scores, d=g.node_embedding.shape[-1],
                          de=g.edge_feature.shape[-1], lengths=lengths, width=10)
        g = expand(g, **args, step=5)
        slot, _ = find_slot(g, 101)
        return visit(g, slot, jnp.ones(g.node_embedding.shape[-1]))

    return fn


def test_graph_ops_padding_invariant_and_leak_free():
    g = invariants.random_planner_graph(3, num_decisions=2)
    assert int(g.num_nodes) <= 14  # room for the 3 new nodes below, so nothing overflows
    invariants.assert_padding_invariant(update_sequence(0), g, invariants.restrict_graph, extra_nodes=6, extra_edges=9)
    invariants.assert_no_leak(update_sequence(0), g, invariants.restrict_graph)


def test_graph_ops_permutation_equivariant():
    g = invariants.random_planner_graph(4, num_decisions=2)
    n, real = g.max_nodes, int(g.num_nodes)
    rng = np.random.default_rng(0)
    perm = np.concatenate([rng.permutation(real), np.arange(real, n)])  # padding stays put
    fn = update_sequence(1)
    invariants.assert_permutation_equivariant(
        fn, g, perm, invariants.permute_graph_output, view=invariants.graph_real_part
    )
    target = int(np.flatnonzero(np.asarray(g.frontier_mask))[0])
    hops, hop_mask = route(g, g.current, target, n)
    inverse = np.argsort(perm)
    p_hops, p_mask = route(invariants.permute_graph(g, perm), inverse[int(g.current)], inverse[target], n)
    np.testing.assert_array_equal(p_mask, hop_mask)
    p_hops, hops = np.asarray(p_hops), np.asarray(hops)
    np.testing.assert_array_equal(p_hops[np.asarray(p_mask)], inverse[hops[np.asarray(hop_mask)]])


def test_graph_ops_trace_once_and_batch():
    graphs = [invariants.random_planner_graph(s) for s in range(4)]
    cand = candidates([1, 2, 50], scores=[0.3, 0.2, 0.1], d=8, de=4, width=10)
    expand, visit = ops(16)
    step = jax.vmap(lambda g: graph_lib.visit(graph_lib.expand(g, **cand, top_k=16, step=1), 1, jnp.ones(8)))
    stack = lambda gs: jax.tree.map(lambda *x: jnp.stack(x), *gs)
    batches = invariants.assert_traces_once(step, [(stack(graphs[:2]),), (stack(graphs[2:]),)])
    for i, single in enumerate(graphs):
        invariants.assert_trees_close(
            invariants.graph_real_part(jax.tree.map(lambda x: x[i % 2], batches[i // 2])),
            invariants.graph_real_part(visit(expand(single, **cand, step=1), 1, jnp.ones(8))),
        )


def test_find_slot_ignores_padding():
    g = invariants.random_planner_graph(5)
    garbage = invariants.fill_padding(g, 0)
    for s in np.flatnonzero(np.asarray(g.node_mask)):
        slot, found = find_slot(garbage, g.viewpoint[s])
        assert bool(found) and int(slot) == s
    assert not bool(find_slot(g, 10_000)[1])


def test_default_capacity_never_overflows_on_degree_13_graph():
    """Worst case for R2R: every location has 13 neighbours; jump to random frontier nodes."""
    nav = nx.random_regular_graph(13, 400, seed=0)
    rng = np.random.default_rng(0)
    max_nodes, max_edges = graph_lib.default_capacity(10, 13, 16)
    expand, visit = ops(16)
    g = init(max_nodes, max_edges, 2, 1, 0, jnp.zeros(2))
    for step in range(11):
        here = int(np.asarray(g.viewpoint)[int(g.current)])
        nbrs = sorted(nav.neighbors(here))
        g = expand(g, **candidates(nbrs, scores=rng.normal(size=13), width=13), step=step)
        if step < 10:
            frontier = np.flatnonzero(np.asarray(g.frontier_mask))
            g = visit(g, int(rng.choice(frontier)), jnp.ones(2))
    assert not bool(g.overflow)
    assert int(g.num_nodes) > 0.8 * max_nodes  # the bound is nearly tight here
    assert_well_formed(g)
