"""The EGP planning core (paper section 3.2): proxy pooling, proxy planning, unpooling, policy.

Per channel c (each with its own GNN_L and GNN_P):

    A    = softmax(GNN_L(G, r))                   [N, N']   masked on nodes and proxies
    V̄    = einsum("np,nd->pd", A, V)               Aᵀ V
    M̄_f  = einsum("ef,ep,eq->fpq", w, A[src], A[dst])       Aᵀ M_f A, from the edge list
    Ē    = einsum("ed,ep,eq->pqd", E, A[src], A[dst])       Aᵀ E A, from the edge list
    V̄'   = GNN_P((V̄, Ē, M̄), r)                    [N', Dn]
    U_c  = einsum("pd,np->nd", V̄', A)              unpooled, A V̄'

(n: node slots, p, q: proxies, e: edges, f: function types, d: features). Since each ordered
pair of slots holds at most one edge, the edge-list sums equal the dense products Aᵀ M_f A and
Aᵀ E A of the paper without ever forming an [N, N] or [N, N, d] tensor. The refined embeddings
are `V + sum_c U_c` (see `PlannerConfig.residual`) and the policy is
`logit_i = (W_hv r)ᵀ v_i` over the valid actions.
"""
from __future__ import annotations

import dataclasses
import enum
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from egp_jax.planning.gnn import GNN, EdgeList, Incidence, edges_from_graph, fully_connected_edges
from egp_jax.planning.graph import PlannerGraph
from egp_jax.planning.masking import LARGE_NEGATIVE, masked_softmax

__all__ = ["assignment", "EGPPlanner", "PlannerConfig", "PlannerOutput", "pool", "PoolNorm", "ProxyGraph"]


class PoolNorm(enum.Enum):
    """Which axis the pooling softmax normalises."""

    NODES = "nodes"  # over real nodes, per proxy: each proxy is a convex mix of real nodes (original code)
    PROXIES = "proxies"  # over proxies, per node (DiffPool)


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Hyper-parameters of EGPPlanner; defaults are the paper's R2R setting.

    Attributes:
      num_proxies: N', proxy nodes per channel.
      pool_dim: d_L, propagation size of GNN_L.
      plan_dim: d_P, propagation size of GNN_P (the paper's "graph dimension").
      pool_steps: K_L, message-passing steps of GNN_L.
      plan_steps: K_P, message-passing steps of GNN_P ("mp" in the ablations).
      num_channels: C, independent pooling/planning channels, summed.
      pool_norm: the pooling softmax's axis.
      full_graph: plan with GNN_P on the whole graph, without pooling (scaling comparison).
      residual: add the input node embedding to the summed channel outputs. With it, a node's
        logit always depends on its own embedding; without it, nodes are scored only through
        the proxies they load on, and nodes with equal pooling rows cannot be told apart.
      dtype: computation dtype of the layers (logits and pooling are returned in float32).
      param_dtype: parameter dtype.
    """

    num_proxies: int = 6
    pool_dim: int = 32
    plan_dim: int = 256
    pool_steps: int = 3
    plan_steps: int = 3
    num_channels: int = 3
    pool_norm: PoolNorm = PoolNorm.NODES
    full_graph: bool = False
    residual: bool = True
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    def __post_init__(self):
        for name in ("num_proxies", "pool_dim", "plan_dim", "num_channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"PlannerConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("pool_steps", "plan_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"PlannerConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not isinstance(self.pool_norm, PoolNorm):
            raise ValueError(f"PlannerConfig.pool_norm must be a PoolNorm, got {self.pool_norm!r}")


@struct.dataclass
class PlannerOutput:
    """What EGPPlanner returns for one graph (C channels, N' proxies)."""

    node_embedding: jax.Array  # [N, Dn] float32 refined node embeddings, 0 on padding
    logits: jax.Array  # [N] float32 policy logits, LARGE_NEGATIVE on invalid actions
    action_mask: jax.Array  # [N] bool valid actions: frontier nodes + the current node (STOP)
    pooling: jax.Array  # [C, N, N'] float32 assignment A per channel, 0 on padding (all 0 if full_graph)
    proxy: "ProxyGraph"  # fields with a leading [C] axis: what each channel's GNN_P plans on (0 if full_graph)


@struct.dataclass
class ProxyGraph:
    """A pooled graph of N' proxy nodes (F function types); a leading [C] axis per channel in
    `PlannerOutput.proxy`."""

    node_embedding: jax.Array  # [N', Dn] Aᵀ V
    connectivity: jax.Array  # [F, N', N'] Aᵀ M_f A
    edge_feature: jax.Array  # [N', N', De] Aᵀ E A


def assignment(logits: jax.Array, node_mask: jax.Array, norm: PoolNorm) -> jax.Array:
    """The pooling matrix A from GNN_L's outputs.

    Args:
      logits: [N, N'] GNN_L outputs.
      node_mask: [N] bool real nodes.
      norm: NODES (softmax over real nodes for each proxy) or PROXIES (over proxies per node).

    Returns:
      [N, N'] A, exactly 0 on padded node rows (every proxy is real).
    """
    mask = jnp.broadcast_to(node_mask[:, None], logits.shape)
    axis = 0 if norm is PoolNorm.NODES else 1
    return masked_softmax(logits.astype(jnp.float32), mask, axis=axis)


def pool(assign: jax.Array, node_embedding: jax.Array, edges: EdgeList) -> ProxyGraph:
    """Proxy nodes Aᵀ V, connectivity Aᵀ M_f A and edge features Aᵀ E A from the edge list.

    Args:
      assign: [N, N'] A, zero on padded nodes.
      node_embedding: [N, Dn] V, zero on padded nodes.
      edges: the graph's E edges (weights and features zero on padding).

    Returns:
      The proxy graph.
    """
    incidence = Incidence.of(edges, assign.shape[0])
    at_src = incidence.gather(assign, "src")  # [E, N']
    at_dst = incidence.gather(assign, "dst")
    weight = jnp.where(edges.mask[:, None], edges.weight, 0.0)
    feature = jnp.where(edges.mask[:, None], edges.feature, 0.0)
    return ProxyGraph(
        node_embedding=jnp.einsum("np,nd->pd", assign, node_embedding),
        connectivity=jnp.einsum("ef,ep,eq->fpq", weight, at_src, at_dst),
        edge_feature=jnp.einsum("ed,ep,eq->pqd", feature, at_src, at_dst),
    )


class _Channel(nn.Module):
    """One planning channel: returns the unpooled refined nodes [N, Dn], A [N, N'] and the proxy
    graph GNN_P planned on."""

    config: PlannerConfig
    node_dim: int

    @nn.compact
    def __call__(self, nodes, node_mask, edges: EdgeList, context):
        cfg = self.config
        layer = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        planner = GNN(cfg.plan_dim, self.node_dim, cfg.plan_steps, name="plan", **layer)
        if cfg.full_graph:
            p, f = cfg.num_proxies, edges.num_types
            nothing = ProxyGraph(node_embedding=jnp.zeros((p, nodes.shape[-1])), connectivity=jnp.zeros((f, p, p)),
                                 edge_feature=jnp.zeros((p, p, edges.feature.shape[-1])))
            zeros = jnp.zeros((nodes.shape[0], cfg.num_proxies), jnp.float32)
            return planner(nodes, node_mask, edges, context).astype(jnp.float32), zeros, nothing
        # Softmax over nodes is invariant to a per-proxy shift, so GNN_L's output bias would be
        # dead weight there (and would never receive a gradient).
        pool_logits = GNN(
            cfg.pool_dim, cfg.num_proxies, cfg.pool_steps,
            out_bias=cfg.pool_norm is PoolNorm.PROXIES, name="pool", **layer,
        )(nodes, node_mask, edges, context)
        assign = assignment(pool_logits, node_mask, cfg.pool_norm)
        proxy = pool(assign, nodes, edges)
        refined = planner(
            proxy.node_embedding,
            jnp.ones((cfg.num_proxies,), bool),
            fully_connected_edges(proxy.connectivity, proxy.edge_feature),
            context,
        ).astype(jnp.float32)
        return jnp.einsum("pd,np->nd", refined, assign), assign, proxy


class EGPPlanner(nn.Module):
    """The Evolving Graphical Planner's planning core, for one graph (vmap for a batch).

    Input contract:
      * `graph`: a PlannerGraph (egp_jax.planning.graph) with N node slots and E edge slots.
        The planner reads `node_embedding` [N, Dn], `node_mask`, `visited`, `current` and the edge list
        (`edge_src`, `edge_dst`, `edge_type`, `edge_feature` [E, De], `edge_mask`); route
        tables are ignored. Padded node and edge slots (mask False) may hold anything, even NaN:
        they are zeroed before use and never reach real slots. An edge whose endpoints are not
        both real nodes is ignored. `current` must be a real slot.
      * `context`: [Dc] the agent's state r used by f_in of every GNN and by the policy, the
        paper's [h_t; c] (docs/design.md: decoder state and attended instruction).

    Output (PlannerOutput): refined node embeddings [N, Dn], logits [N] over the valid actions
    (frontier nodes and the current node, meaning STOP; LARGE_NEGATIVE elsewhere, finite so a
    masked log-softmax or cross-entropy stays finite), the action mask, the pooling matrices
    [C, N, N'] and the pooled proxy graphs (`ProxyGraph`, leading [C]: Aᵀ V, Aᵀ M A, Aᵀ E A),
    what each channel's GNN_P plans on. `assignment` and `pool` compute the last two alone.

    Batching: `jax.vmap(lambda g, r: planner.apply(params, g, r))` or
    `nn.vmap(EGPPlanner, variable_axes={"params": None}, split_rngs={"params": False})`; both
    jit. Slot order does not matter: permuting node slots permutes every output.

    Attributes:
      config: the hyper-parameters.
    """

    config: PlannerConfig = PlannerConfig()

    @nn.compact
    def __call__(self, graph: PlannerGraph, context: jax.Array) -> PlannerOutput:
        cfg = self.config
        if graph.node_embedding.ndim != 2 or context.ndim != 1:
            raise ValueError(
                f"EGPPlanner takes one graph (node_embedding [N, Dn]) and context [Dc]; got "
                f"{graph.node_embedding.shape} and {context.shape}: vmap over a batch"
            )
        node_dim = graph.node_embedding.shape[-1]
        nodes = jnp.where(graph.node_mask[:, None], graph.node_embedding, 0.0).astype(jnp.float32)
        context = context.astype(jnp.float32)
        edges = edges_from_graph(graph)
        channels = nn.vmap(
            _Channel,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=cfg.num_channels,
        )(cfg, node_dim, name="channels")
        unpooled, pooling, proxy = channels(nodes, graph.node_mask, edges, context)  # [C, N, Dn], [C, N, N']
        refined = jnp.sum(unpooled, axis=0)
        if cfg.residual:
            refined = refined + nodes
        refined = jnp.where(graph.node_mask[:, None], refined, 0.0)
        query = nn.Dense(
            node_dim, use_bias=False, name="query", dtype=cfg.dtype, param_dtype=cfg.param_dtype
        )(context)
        logits = jnp.einsum("nd,d->n", refined, query.astype(jnp.float32))
        action_mask = graph.valid_action_mask
        return PlannerOutput(
            node_embedding=refined,
            logits=jnp.where(action_mask, logits, LARGE_NEGATIVE).astype(jnp.float32),
            action_mask=action_mask,
            pooling=pooling.astype(jnp.float32),
            proxy=jax.tree.map(lambda x: x.astype(jnp.float32), proxy),
        )
