"""Tests for egp_jax.planning.gnn: a loop-by-loop numpy reference, sparse == dense, directions, invariants."""
from __future__ import annotations

import functools

import invariants
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egp_jax.planning import gnn as gnn_lib
from egp_jax.planning.gnn import GNN, edges_from_graph, fully_connected_edges
from egp_jax.planning.graph import NUM_EDGE_TYPES, EdgeType

CONTEXT_DIM = 6


def relu(x):
    return np.maximum(x, 0.0)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def reference_gnn(params, nodes, node_mask, src, dst, weight, feature, edge_mask, context, num_steps):
    """The paper's update written with explicit loops over edges, types and receiving ends."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params["params"])
    dense = lambda name, x: x @ p[name]["kernel"] + p[name].get("bias", 0.0)
    nodes = np.where(node_mask[:, None], nodes, 0.0)
    h = relu(dense("node_input", nodes) + context @ p["node_context"]["kernel"])
    if num_steps:
        num_types = weight.shape[1]
        feature = np.where(edge_mask[:, None], feature, 0.0)
        e1 = relu(dense("edge_input", feature) + context @ p["edge_context"]["kernel"])
        edge_term = np.einsum("ed,dtk->etk", e1, p["message_edge"]["kernel"]) + p["message_edge"]["bias"]
        gru = p["aggregator"]
        for _ in range(num_steps):
            as_receiver = np.einsum("nd,dtk->ntk", h, p["message_receiver"]["kernel"])
            as_sender = np.einsum("nd,dtk->ntk", h, p["message_sender"]["kernel"])
            message = np.zeros_like(h)
            for k in np.flatnonzero(edge_mask):
                i, j = src[k], dst[k]
                for t in range(num_types):
                    message[j] += weight[k, t] * relu(as_receiver[j, t] + as_sender[i, t] + edge_term[k, t])
                    u = num_types + t  # the transposed type: received at the source
                    message[i] += weight[k, t] * relu(as_receiver[i, u] + as_sender[j, u] + edge_term[k, u])
            gi = lambda name: message @ gru[name]["kernel"] + gru[name]["bias"]
            r = sigmoid(gi("ir") + h @ gru["hr"]["kernel"])
            z = sigmoid(gi("iz") + h @ gru["hz"]["kernel"])
            n = np.tanh(gi("in") + r * (h @ gru["hn"]["kernel"] + gru["hn"]["bias"]))
            h = (1.0 - z) * n + z * h
    out = dense("output", h)
    return np.where(node_mask[:, None], out, 0.0)


@pytest.fixture(scope="module")
def graph():
    return invariants.random_planner_graph(0, num_decisions=3)


@functools.lru_cache(maxsize=None)
def make(num_steps, hidden=16, out=8, seed=0):
    """(module, params, context, jitted apply on a PlannerGraph), built once per setting."""
    graph = invariants.random_planner_graph(0, num_decisions=3)
    module = GNN(hidden, out, num_steps)
    context = jnp.asarray(np.random.default_rng(seed).normal(size=CONTEXT_DIM), jnp.float32)
    edges = jax.jit(edges_from_graph)(graph)
    params = invariants.random_params(module.init, graph.node_embedding, graph.node_mask, edges, context, seed=seed)
    apply = jax.jit(lambda p, g, c: module.apply(p, g.node_embedding, g.node_mask, edges_from_graph(g), c))
    return module, params, context, apply


def test_graph_fixture_has_every_edge_type(graph):
    types = set(np.asarray(graph.edge_type)[np.asarray(graph.edge_mask)].tolist())
    assert types == {int(t) for t in EdgeType}


@pytest.mark.parametrize("num_steps", [0, 1, 2])
def test_matches_numpy_reference(graph, num_steps):
    _, params, context, apply = make(num_steps)
    edges = jax.tree.map(np.asarray, jax.jit(edges_from_graph)(graph))
    want = reference_gnn(
        params, np.asarray(graph.node_embedding, np.float64), np.asarray(graph.node_mask), edges.src, edges.dst,
        edges.weight, edges.feature, edges.mask, np.asarray(context, np.float64), num_steps,
    )
    np.testing.assert_allclose(apply(params, graph, context), want, rtol=2e-4, atol=2e-5)


def test_sparse_and_dense_edge_lists_agree(graph):
    """The proxy path (all N^2 pairs, dense weights) equals the sparse path on the same graph."""
    module, params, context, apply = make(2)
    g = jax.tree.map(np.asarray, graph)
    n = g.viewpoint.shape[0]
    connectivity = np.zeros((NUM_EDGE_TYPES, n, n), np.float32)
    feature = np.zeros((n, n, g.edge_feature.shape[1]), np.float32)
    for k in np.flatnonzero(g.edge_mask):
        connectivity[g.edge_type[k], g.edge_src[k], g.edge_dst[k]] = 1.0
        feature[g.edge_src[k], g.edge_dst[k]] = g.edge_feature[k]
    dense = jax.jit(fully_connected_edges)(jnp.asarray(connectivity), jnp.asarray(feature))
    got = jax.jit(module.apply)(params, graph.node_embedding, graph.node_mask, dense, context)
    np.testing.assert_allclose(got, apply(params, graph, context), rtol=1e-5, atol=1e-5)


def test_messages_reach_both_ends_of_an_edge():
    """A single FRONTIER edge a -> b: with K = 1, b hears a and a hears b; c (isolated) hears nobody."""
    nodes = jnp.asarray(np.random.default_rng(0).normal(size=(3, 4)), jnp.float32)
    connectivity = np.zeros((NUM_EDGE_TYPES, 3, 3), np.float32)
    connectivity[int(EdgeType.FRONTIER), 0, 1] = 1.0
    edges = jax.jit(fully_connected_edges)(jnp.asarray(connectivity), jnp.ones((3, 3, 2)))
    module = GNN(16, 5, 1)
    mask = jnp.ones(3, bool)
    context = jnp.ones(CONTEXT_DIM)
    params = invariants.random_params(module.init, nodes, mask, edges, context, seed=1)
    jacobian = jax.jit(jax.jacobian(lambda v: module.apply(params, v, mask, edges, context)))(nodes)  # [3, 5, 3, 4]
    moved = np.abs(np.asarray(jacobian)).sum(axis=(1, 3))  # [receiver, sender]
    assert np.all(np.diag(moved) > 0)  # no dead unit hides a dependence
    assert moved[1, 0] > 0 and moved[0, 1] > 0
    assert moved[2, 0] == 0 and moved[2, 1] == 0 and moved[0, 2] == 0 and moved[1, 2] == 0


def test_padding_leak_and_permutation_invariants(graph):
    _, params, context, apply = make(2)
    fn = lambda g: apply(params, g, context)
    restrict = lambda out, n, e: out[:n]
    invariants.assert_padding_invariant(fn, graph, restrict)
    invariants.assert_no_leak(fn, graph, restrict)
    perm = np.random.default_rng(1).permutation(graph.max_nodes)
    edge_perm = np.random.default_rng(2).permutation(graph.max_edges)
    invariants.assert_permutation_equivariant(fn, graph, perm, lambda out, p: np.asarray(out)[p], edge_perm=edge_perm)
    invariants.assert_finite(fn(invariants.fill_padding(graph, 3)))


def test_gradients_finite_and_reach_every_parameter(graph):
    module, params, context, _ = make(2)
    target = jnp.asarray(np.random.default_rng(0).normal(size=(graph.max_nodes, 8)), jnp.float32)
    noisy = invariants.fill_padding(graph, 4)  # NaN in padding must not poison gradients

    def loss(p):
        out = module.apply(p, noisy.node_embedding, noisy.node_mask, edges_from_graph(noisy), context)
        return jnp.sum(out * target)

    invariants.assert_grads_reach_every_leaf(jax.jit(jax.grad(loss))(params))


def test_traces_once(graph):
    module, params, context, _ = make(1)
    fn = lambda p, g, c: module.apply(p, g.node_embedding, g.node_mask, edges_from_graph(g), c)
    others = [invariants.random_planner_graph(s, num_decisions=2) for s in (1, 2)]
    outs = invariants.assert_traces_once(fn, [(params, g, context) for g in [graph] + others])
    for out in outs:
        invariants.assert_finite(out)


def test_fully_connected_edges_rejects_bad_shapes():
    with pytest.raises(ValueError, match="connectivity"):
        fully_connected_edges(jnp.zeros((3, 4, 5)), jnp.zeros((4, 5, 2)))


@pytest.mark.parametrize("one_hot", [True, False], ids=["one_hot", "index"])
@pytest.mark.parametrize("typed", [True, False], ids=["typed", "weighted"])
@pytest.mark.parametrize("on_edges", [True, False], ids=["project_on_edges", "project_on_nodes"])
def test_every_message_path_matches_the_reference(graph, monkeypatch, one_hot, typed, on_edges):
    """One-hot or index gathers, per-type or all-type messages, either projection side: the
    same numbers (the choice between them is only about speed)."""
    monkeypatch.setattr(gnn_lib, "ONE_HOT_MAX_PAIRS", 1 << 30 if one_hot else 0)
    monkeypatch.setattr(gnn_lib, "_project_on_edges", lambda *args: on_edges)
    module, params, context, _ = make(2)
    edges = jax.jit(edges_from_graph)(graph)
    if not typed:
        edges = edges.replace(edge_type=None)
    got = jax.jit(module.apply)(params, graph.node_embedding, graph.node_mask, edges, context)
    e = jax.tree.map(np.asarray, edges)
    want = reference_gnn(
        params, np.asarray(graph.node_embedding, np.float64), np.asarray(graph.node_mask), e.src, e.dst,
        e.weight, e.feature, e.mask, np.asarray(context, np.float64), 2,
    )
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-5)

