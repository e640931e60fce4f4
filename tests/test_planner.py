"""Tests for egp_jax.planning.planner: the dense pooling formulas, output contract, invariants, batching, NNX."""
from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import invariants
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from egp_jax.planning.gnn import edges_from_graph
from egp_jax.planning.graph import NUM_EDGE_TYPES, PlannerGraph
from egp_jax.planning.masking import LARGE_NEGATIVE, masked_log_softmax
from egp_jax.planning.planner import EGPPlanner, PlannerConfig, PlannerOutput, PoolNorm, assignment, pool

CONTEXT_DIM = 6
TINY = PlannerConfig(num_proxies=3, pool_dim=8, plan_dim=16, pool_steps=1, plan_steps=1, num_channels=2)
CONFIGS = {
    "nodes": TINY,
    "proxies": dataclasses.replace(TINY, pool_norm=PoolNorm.PROXIES),
    "full_graph": dataclasses.replace(TINY, full_graph=True),
}


@pytest.fixture(scope="module")
def graph() -> PlannerGraph:
    return invariants.random_planner_graph(0, num_decisions=3)


@functools.lru_cache(maxsize=None)
def make(name: str):
    """(module, params, context, jitted apply) for a named config, built once per session."""
    config = CONFIGS[name]
    graph = invariants.random_planner_graph(0, num_decisions=3)
    module = EGPPlanner(config)
    context = jnp.asarray(np.random.default_rng(1).normal(size=CONTEXT_DIM), jnp.float32)
    params = invariants.random_params(module.init, graph, context)
    return module, params, context, jax.jit(module.apply)


def restrict(out, num_nodes, num_edges):
    return dict(
        node_embedding=out.node_embedding[:num_nodes], logits=out.logits[:num_nodes],
        action_mask=out.action_mask[:num_nodes], pooling=out.pooling[:, :num_nodes],
    )


def permute(out, perm):
    out = jax.tree.map(np.asarray, out)
    return out.replace(
        node_embedding=out.node_embedding[perm], logits=out.logits[perm],
        action_mask=out.action_mask[perm], pooling=out.pooling[:, perm],
    )


def dense_tensors(g):
    """The paper's dense M [F, N, N] and E [N, N, De] built from the edge list in numpy."""
    g = jax.tree.map(np.asarray, g)
    n = g.viewpoint.shape[0]
    m = np.zeros((NUM_EDGE_TYPES, n, n))
    e = np.zeros((n, n, g.edge_feature.shape[1]))
    for k in np.flatnonzero(g.edge_mask):
        m[g.edge_type[k], g.edge_src[k], g.edge_dst[k]] += 1.0
        e[g.edge_src[k], g.edge_dst[k]] += g.edge_feature[k]
    return m, e


def test_pooled_tensors_equal_dense_formula(graph):
    noisy = invariants.fill_padding(graph, 0)  # NaN padding must not reach the pooled tensors
    rng = np.random.default_rng(0)
    logits = jnp.asarray(rng.normal(size=(graph.max_nodes, 4)), jnp.float32)
    m, e = dense_tensors(graph)
    v = np.where(np.asarray(graph.node_mask)[:, None], np.asarray(graph.node_embedding), 0.0)
    for norm in PoolNorm:
        a = assignment(logits, noisy.node_mask, norm)
        nodes = jnp.where(noisy.node_mask[:, None], noisy.node_embedding, 0.0)
        proxy = jax.jit(pool)(a, nodes, jax.jit(edges_from_graph)(noisy))
        a = np.asarray(a, np.float64)
        np.testing.assert_allclose(proxy.node_embedding, a.T @ v, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(proxy.connectivity, np.einsum("np,fnm,mq->fpq", a, m, a), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(proxy.edge_feature, np.einsum("np,nmd,mq->pqd", a, e, a), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("norm", list(PoolNorm))
def test_assignment_normalisation(graph, norm):
    logits = jnp.asarray(np.random.default_rng(2).normal(size=(graph.max_nodes, 5)), jnp.float32)
    a = np.asarray(assignment(logits, graph.node_mask, norm))
    real = np.asarray(graph.node_mask)
    assert np.all(a[~real] == 0.0) and np.all(a >= 0.0)
    if norm is PoolNorm.NODES:
        np.testing.assert_allclose(a.sum(axis=0), 1.0, rtol=1e-5)  # each proxy: convex mix of real nodes
    else:
        np.testing.assert_allclose(a[real].sum(axis=1), 1.0, rtol=1e-5)  # each node spread over proxies


@pytest.mark.parametrize("name", list(CONFIGS))
def test_output_contract(graph, name):
    module, params, context, apply = make(name)
    out = apply(params, graph, context)
    n, c, p = graph.max_nodes, TINY.num_channels, TINY.num_proxies
    assert out.node_embedding.shape == (n, graph.node_embedding.shape[1])
    assert out.logits.shape == (n,) and out.logits.dtype == jnp.float32
    assert out.pooling.shape == (c, n, p)
    invariants.assert_finite(out)
    valid = np.asarray(graph.valid_action_mask)
    np.testing.assert_array_equal(out.action_mask, valid)
    frontier = np.asarray(graph.node_mask & ~graph.visited)
    expected_valid = frontier.copy()
    expected_valid[int(graph.current)] = True
    np.testing.assert_array_equal(valid, expected_valid)
    assert np.all(np.asarray(out.logits)[~valid] == LARGE_NEGATIVE)
    assert np.all(np.asarray(out.logits)[valid] > LARGE_NEGATIVE / 2)
    assert np.all(np.asarray(out.node_embedding)[~np.asarray(graph.node_mask)] == 0.0)
    pooling = np.asarray(out.pooling)
    # The proxy graphs GNN_P planned on, per channel, are the pooled tensors of the output's A.
    assert out.proxy.node_embedding.shape == (c, p, graph.node_embedding.shape[1])
    assert out.proxy.connectivity.shape == (c, NUM_EDGE_TYPES, p, p)
    if name != "full_graph":
        nodes = jnp.where(graph.node_mask[:, None], graph.node_embedding, 0.0)
        for k in range(c):
            again = pool(out.pooling[k], nodes, edges_from_graph(graph))
            for field in ("node_embedding", "connectivity", "edge_feature"):
                np.testing.assert_allclose(getattr(out.proxy, field)[k], getattr(again, field), rtol=1e-5, atol=1e-6)
    if name == "full_graph":
        assert np.all(pooling == 0.0)
    elif name == "nodes":
        np.testing.assert_allclose(pooling.sum(axis=1), 1.0, rtol=1e-5)
    else:
        np.testing.assert_allclose(pooling[:, np.asarray(graph.node_mask)].sum(axis=2), 1.0, rtol=1e-5)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_padding_and_leak_invariants(graph, name):
    module, params, context, apply = make(name)
    fn = lambda g: apply(params, g, context)
    invariants.assert_padding_invariant(fn, graph, restrict, atol=1e-4, rtol=1e-4)
    invariants.assert_no_leak(fn, graph, restrict, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("name", ["nodes", "proxies"])
def test_permuting_slots_permutes_outputs(graph, name):
    module, params, context, apply = make(name)
    rng = np.random.default_rng(3)
    invariants.assert_permutation_equivariant(
        lambda g: apply(params, g, context), graph, rng.permutation(graph.max_nodes), permute,
        edge_perm=rng.permutation(graph.max_edges), view=lambda out: jax.tree.map(np.asarray, out),
        atol=1e-4, rtol=1e-4,
    )


@pytest.mark.parametrize("name", list(CONFIGS))
def test_gradients_finite_and_reach_every_parameter(graph, name):
    module, params, context, _ = make(name)
    noisy = invariants.fill_padding(graph, 5)
    valid = graph.valid_action_mask
    target = jnp.where(valid, 1.0, 0.0) / jnp.sum(valid)

    def loss(params, node_embedding, context):
        out = module.apply(params, noisy.replace(node_embedding=node_embedding), context)
        return -jnp.sum(target * masked_log_softmax(out.logits, out.action_mask))

    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(params, noisy.node_embedding, context)
    invariants.assert_grads_reach_every_leaf(grads[0])
    invariants.assert_finite(grads[1:])
    assert np.all(np.asarray(grads[1])[~np.asarray(graph.node_mask)] == 0.0)


def test_residual_adds_the_input_embedding(graph):
    module, params, context, apply = make("nodes")
    plain = EGPPlanner(dataclasses.replace(TINY, residual=False))
    with_residual = apply(params, graph, context).node_embedding
    without = jax.jit(plain.apply)(params, graph, context).node_embedding
    expected = np.where(np.asarray(graph.node_mask)[:, None], np.asarray(graph.node_embedding), 0.0)
    np.testing.assert_allclose(np.asarray(with_residual) - np.asarray(without), expected, atol=1e-5)


def test_jit_traces_once_and_batches_both_ways(graph):
    module, params, context, apply = make("nodes")
    graphs = [graph] + [invariants.random_planner_graph(s, num_decisions=2) for s in (1, 2)]
    contexts = [context, context * 0.5, -context]
    singles = [apply(params, g, c) for g, c in zip(graphs, contexts)]
    stack = lambda *x: jnp.stack(x)
    batch, batch_context = jax.tree.map(stack, *graphs[:2]), jnp.stack(contexts[:2])
    other_batch = jax.tree.map(stack, graphs[2], graphs[0]), jnp.stack([contexts[2], contexts[0]])
    by_jax, other = invariants.assert_traces_once(
        jax.vmap(module.apply, in_axes=(None, 0, 0)), [(params, batch, batch_context), (params, *other_batch)]
    )
    invariants.assert_trees_close(jax.tree.map(lambda x: x[0], other), singles[2], atol=1e-5)
    batched_module = nn.vmap(
        EGPPlanner, variable_axes={"params": None}, split_rngs={"params": False}, in_axes=(0, 0)
    )(TINY)
    by_linen = jax.jit(batched_module.apply)(params, batch, batch_context)
    for i, single in enumerate(singles[:2]):
        for batched in (by_jax, by_linen):
            invariants.assert_trees_close(jax.tree.map(lambda x: x[i], batched), single, atol=1e-5)


def test_wraps_for_nnx_through_the_bridge(graph):
    context = jnp.ones(CONTEXT_DIM)
    # The bridge is under test, not the model: a message-free planner, rbg keys and nnx.jit keep
    # the real initialisers' compile short (threefry unrolls into a large program).
    config = dataclasses.replace(TINY, pool_steps=0, plan_steps=0)
    model = nnx.bridge.ToNNX(EGPPlanner(config), rngs=nnx.Rngs(params=jax.random.key(0, impl="rbg")))
    nnx.jit(lambda m, g, c: nnx.bridge.lazy_init(m, g, c))(model, graph, context)
    out = nnx.jit(lambda m, g, c: m(g, c))(model, graph, context)
    assert isinstance(out, PlannerOutput)
    invariants.assert_finite(out)
    params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    linen = jax.jit(EGPPlanner(config).apply)({"params": params}, graph, context)
    invariants.assert_trees_close(out, linen, atol=1e-6)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(num_proxies=0), "num_proxies"),
        (dict(plan_steps=-1), "plan_steps"),
        (dict(pool_norm="nodes"), "pool_norm"),
    ],
)
def test_config_rejects_bad_values(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TINY, **change)


def test_rejects_a_batched_graph(graph):
    module, params, context, _ = make("nodes")
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), graph)
    with pytest.raises(ValueError, match="vmap"):
        module.apply(params, batch, jnp.stack([context, context]))
