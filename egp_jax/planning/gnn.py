"""The typed message-passing operator GNN(G, r; K, d) of the paper's section 3.2.1.

Both graph kinds the planner uses go through one code path, a weighted edge list (`EdgeList`):

  * the agent's sparse graph (`edges_from_graph`): its padded edge list, each edge weighted by
    the one-hot of its type, so `weight[e, n] = M[src_e, dst_e, n]`;
  * the small dense proxy graph (`fully_connected_edges`): all N'^2 ordered pairs (self pairs
    included) weighted by the soft connectivity `M̄[n, i, j]`, with the pooled edge features;
    its gathers are broadcasts and its sums reductions (`EdgeList.dense`).

Convention: `M[i, j, n] = 1` means an edge i -> j (i = src, j = dst) of type n, and edge features
are stored with the edge (`E[i, j]`). The paper's update is, for each node i,

    e_ij = sum_n M_ijn f_n(v_i, v_j, e_ij),     v_i <- g(sum_j e_ij, v_i),

i.e. node i hears along its *outgoing* edges. In the agent's graph that alone would leave
frontier nodes (which have no outgoing edges) without messages, and, read as incoming edges
instead, would leave visited nodes deaf to their frontier children. We therefore apply the same
formula to the connectivity tensor extended with its transpose, [M, Mᵀ] (2|F| function types):
every directed edge carries a message to each of its endpoints, with a message function chosen
by its type and by which end receives. Frontier nodes hear from the visited nodes that see them,
visited nodes from all their neighbours; the proxy graph's Mᵀ types are just the transposed soft
connectivities, so both kinds keep one meaning.

Pieces (all weights shared across the K steps, as in gated graph networks):
  * input network f_in: `act(W_v v + W_r r + b)` on nodes and, with its own weights (the input
    sizes differ), on edges; this is a Dense layer on the concatenation [v; r] written as a sum.
  * message functions f_n: one single-layer perceptron per (type, receiving end),
    `act(W_n [v_receiver; v_sender; e_1] + b_n)`; the edge term uses the input-network edge
    embedding e_1 at every step, as the paper writes.
  * aggregator g: a GRU cell with the summed messages as input and the node state as carry
    (the gated update of Li et al.'s GGNN), so a node without messages still updates smoothly.
  * W_out: a linear map to `out_dim`.

Padding: node features and edge features are replaced by zeros outside their masks before use,
masked edges carry no message, and padded node rows of the output are zero.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from egp_jax.initializers import TORCH_RNN_INIT
from egp_jax.planning.graph import NUM_EDGE_TYPES, PlannerGraph


__all__ = [
    "EdgeList", "edges_from_graph", "fully_connected_edges", "ONE_HOT_MAX_PAIRS", "Incidence", "GNN",
]


@struct.dataclass
class EdgeList:
    """A weighted, typed, padded edge list: the input format of `GNN`.

    E edges over N nodes, F function types. A real edge must join real nodes.
    """

    src: jax.Array  # [E] int32 source node
    dst: jax.Array  # [E] int32 target node
    weight: jax.Array  # [E, F] float32 connectivity M[src, dst, n] per type, >= 0, 0 on padding
    feature: jax.Array  # [E, De] float32 edge embedding, 0 on padding
    mask: jax.Array  # [E] bool real edges
    # [E] int32, or None. When given, `weight` must be one_hot(edge_type) on real edges: each
    # edge then computes the message function of its own type only (the agent's graph), not all
    # F of them weighted by zeros (the soft proxy graph).
    edge_type: jax.Array | None = None
    # Set by `fully_connected_edges`: the edges are all N'^2 ordered pairs of `dense` nodes in
    # row-major order (edge i * N' + j is i -> j), so gathers are broadcasts and sums reductions.
    dense: int | None = struct.field(pytree_node=False, default=None)

    @property
    def num_types(self) -> int:
        return int(self.weight.shape[-1])


def edges_from_graph(graph: PlannerGraph) -> EdgeList:
    """The planner graph's edge list with one-hot type weights (and its types: `EdgeList.edge_type`).

    An edge only counts if its mask is set, its type is valid and both endpoints are in range and
    real, so a malformed padding row can never reach a real node.
    """
    n = graph.max_nodes
    src, dst = graph.edge_src, graph.edge_dst
    in_range = (src >= 0) & (src < n) & (dst >= 0) & (dst < n)
    in_range = in_range & (graph.edge_type >= 0) & (graph.edge_type < NUM_EDGE_TYPES)
    src = jnp.where(in_range, src, 0)
    dst = jnp.where(in_range, dst, 0)
    mask = graph.edge_mask & in_range & graph.node_mask[src] & graph.node_mask[dst]
    weight = jax.nn.one_hot(graph.edge_type, NUM_EDGE_TYPES, dtype=jnp.float32)
    return EdgeList(
        src=src.astype(jnp.int32),
        dst=dst.astype(jnp.int32),
        weight=jnp.where(mask[:, None], weight, 0.0),
        feature=jnp.where(mask[:, None], graph.edge_feature, 0.0),
        mask=mask,
        edge_type=graph.edge_type.astype(jnp.int32),
    )


def fully_connected_edges(connectivity: jax.Array, feature: jax.Array) -> EdgeList:
    """A dense graph as the edge list of all its ordered pairs (row-major: edge i * N' + j).

    Args:
      connectivity: [F, N', N'] soft connectivity, `connectivity[n, i, j]` for i -> j.
      feature: [N', N', De] edge features of i -> j.

    Returns:
      An EdgeList of N'^2 edges, all real.
    """
    num_types, size, _ = connectivity.shape
    if connectivity.shape != (num_types, size, size) or feature.shape[:2] != (size, size):
        raise ValueError(
            f"fully_connected_edges needs connectivity [F, N', N'] and feature [N', N', De], got "
            f"{connectivity.shape} and {feature.shape}"
        )
    index = jnp.arange(size, dtype=jnp.int32)
    return EdgeList(
        src=jnp.repeat(index, size),
        dst=jnp.tile(index, size),
        weight=connectivity.reshape(num_types, size * size).T,
        feature=feature.reshape(size * size, feature.shape[-1]),
        mask=jnp.ones((size * size,), bool),
        dense=size,
    )


# Up to this many (edge, node) pairs, gathers from nodes and sums into nodes run as one-hot
# matmuls ([E, N] one-hot contractions, exact: one nonzero per row, HIGHEST precision); beyond
# it as O(N + E) index ops (gathers, segment sums), whose memory stays linear in N + E. The
# default, 0, takes index ops everywhere: measured on 2026-12-16 (jax 0.10.2, the 2-core CPU,
# whole train steps in one process, alternated), index ops beat one-hot matmuls at every preset
# (`synth` 0.323 vs 0.387 s, `r2r_cpu` 0.382 vs 0.462 s, `r2r` at batch 28 5.58 vs 6.50 s, with
# 20-30% less scratch memory). Earlier versions used one-hot matmuls up to 2^17 pairs, then the
# faster choice at R2R sizes; the switch stays for backends where it may pay again.
ONE_HOT_MAX_PAIRS = 0


@struct.dataclass
class Incidence:
    """How an edge list's endpoints read from and write to node arrays (see ONE_HOT_MAX_PAIRS)."""

    src: jax.Array  # [E] int32, in range
    dst: jax.Array  # [E] int32, in range
    src_one_hot: jax.Array | None  # [E, N] float32 (masked rows zero), or None for index ops
    dst_one_hot: jax.Array | None  # [E, N] float32
    num_nodes: int = struct.field(pytree_node=False)
    dense: bool = struct.field(pytree_node=False, default=False)

    @classmethod
    def of(cls, edges: EdgeList, num_nodes: int) -> "Incidence":
        src = jnp.where(edges.mask, jnp.clip(edges.src, 0, num_nodes - 1), 0).astype(jnp.int32)
        dst = jnp.where(edges.mask, jnp.clip(edges.dst, 0, num_nodes - 1), 0).astype(jnp.int32)
        if edges.dense is not None and edges.dense == num_nodes:
            return cls(src, dst, None, None, num_nodes, dense=True)
        if edges.src.shape[0] * num_nodes > ONE_HOT_MAX_PAIRS:
            return cls(src, dst, None, None, num_nodes)
        keep = edges.mask[:, None]
        one_hot = lambda i: jnp.where(keep, jax.nn.one_hot(i, num_nodes, dtype=jnp.float32), 0.0)
        return cls(src, dst, one_hot(src), one_hot(dst), num_nodes)

    def gather(self, x: jax.Array, end: str) -> jax.Array:
        """x [N, ...] -> [E, ...] at each edge's `end` ("src" or "dst"); masked edges read 0
        in one-hot mode and node 0 in index mode (callers mask them either way)."""
        index, one_hot = (self.src, self.src_one_hot) if end == "src" else (self.dst, self.dst_one_hot)
        if self.dense:
            n = self.num_nodes
            grid = x[:, None] if end == "src" else x[None, :]
            return jnp.broadcast_to(grid, (n, n, *x.shape[1:])).reshape(n * n, *x.shape[1:])
        if one_hot is None:
            return x[index]
        return jnp.einsum("en,n...->e...", one_hot, x, precision=jax.lax.Precision.HIGHEST)

    def gather_typed(self, x: jax.Array, end: str, edge_type: jax.Array) -> jax.Array:
        """x [N, F, d] -> [E, d]: row `edge_type[e]` of x at each edge's `end` (masked edges as
        in `gather`)."""
        num_types = x.shape[1]
        if self.src_one_hot is None:
            index = self.src if end == "src" else self.dst
            return x.reshape(-1, x.shape[-1])[index * num_types + edge_type]
        picked = jax.nn.one_hot(edge_type, num_types, dtype=x.dtype)
        return jnp.einsum("ef,efd->ed", picked, self.gather(x, end))

    def scatter_sum(self, messages: jax.Array, end: str) -> jax.Array:
        """messages [E, ...] -> [N, ...] summed at each edge's `end` (masked edges must be 0)."""
        index, one_hot = (self.src, self.src_one_hot) if end == "src" else (self.dst, self.dst_one_hot)
        if self.dense:
            n = self.num_nodes
            return jnp.sum(messages.reshape(n, n, *messages.shape[1:]), axis=1 if end == "src" else 0)
        if one_hot is None:
            return jax.ops.segment_sum(messages, index, num_segments=self.num_nodes)
        return jnp.einsum("en,e...->n...", one_hot, messages, precision=jax.lax.Precision.HIGHEST)


def _project_on_edges(num_nodes: int, num_edges: int, num_types: int, d: int, typed: bool,
                      incidence: Incidence) -> bool:
    """Whether to gather node states to the edges and project there, rather than project on the
    nodes and gather the projections: whichever moves and multiplies less (both compute the same
    messages). Costs in multiply-adds per step; an index-mode gather counts one per element
    moved. On the agent's graph (E ~ 2N, one-hot gathers) the edge side wins; on the proxy graph
    (E = N'^2) and in index mode the node side does."""
    f = num_types
    one_hot = incidence.src_one_hot is not None
    per_element = num_nodes if one_hot else 1  # a one-hot gather multiplies over all N nodes
    gathered = f * d if not typed else d  # per edge and per gather, on the node side
    on_edges = 2 * num_edges * d * per_element + 4 * num_edges * d * f * d
    on_nodes = 2 * num_nodes * d * 2 * f * d + 4 * num_edges * gathered * per_element
    return on_edges < on_nodes


class _TypedKernel(nn.Module):
    """The parameters of one linear map per message-function type: kernel [Din, T, d] (and,
    with `use_bias`, bias [T, d]), laid out and initialised as `nn.DenseGeneral((T, d))`'s."""

    num_types: int
    features: int
    use_bias: bool = False
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, in_features: int) -> tuple[jax.Array, jax.Array | None]:
        shape = (in_features, self.num_types, self.features)
        init = lambda key, shape, dtype: nn.initializers.lecun_normal()(  # noqa: E731
            key, (shape[0], shape[1] * shape[2]), dtype).reshape(shape)
        kernel = self.param("kernel", init, shape, self.param_dtype)
        bias = None
        if self.use_bias:
            bias = self.param("bias", nn.initializers.zeros_init(), shape[1:], self.param_dtype)
        return kernel, bias


def _stacked_kernels(pairs: list[tuple[jax.Array, jax.Array]], d: int) -> jax.Array:
    """P (at_dst, at_src) kernel pairs, each [Din, F, d], as one matrix K [F * P * Din, 2d]."""
    k = jnp.stack([jnp.stack(pair, axis=2) for pair in pairs])  # [P, Din, F, 2, d]
    return jnp.transpose(k, (2, 0, 1, 3, 4)).reshape(-1, 2 * d)


def _typed_pair(weight: jax.Array, inputs: list[jax.Array], kernel: jax.Array, dtype) -> tuple[jax.Array, jax.Array]:
    """Both ends' pre-activations [E, d] of typed edges from one product: (one_hot(type) ⊗
    [inputs]) @ K computes only each edge's own type (its `weight` row is one-hot)."""
    num_edges, d = weight.shape[0], kernel.shape[-1] // 2
    x = jnp.concatenate(inputs, axis=-1).astype(dtype)  # [E, P Din]
    y = (weight[:, :, None].astype(dtype) * x[:, None, :]).reshape(num_edges, -1) @ kernel
    return y[:, :d], y[:, d:]


def _project(x: jax.Array, kernel: jax.Array, dtype) -> jax.Array:
    """x [..., Din] through per-type kernels [Din, T, d] -> [..., T, d]."""
    return jnp.einsum("...i,itd->...td", x.astype(dtype), kernel)


class _MessageFunctions(NamedTuple):
    """The message functions' weights and the edge terms every step reuses (one GNN call).

    Types [0, F) are received at dst (M), types [F, 2F) at src (Mᵀ)."""

    receiver: jax.Array  # [d, 2F, d] v_receiver's kernels
    sender: jax.Array  # [d, 2F, d] v_sender's kernels
    node_kernel: jax.Array | None  # typed edges: both nodes' kernels stacked, [2 F 2 d, 2d]
    edge_at_dst: jax.Array  # [E, d] typed, or [E, F, d]: the e_1 term of messages received at dst
    edge_at_src: jax.Array  # the same, received at src


def _pre_activations(h: jax.Array, fns: _MessageFunctions, edges: EdgeList, weight: jax.Array,
                     incidence: Incidence, project_on_edges: bool, dtype) -> tuple[jax.Array, jax.Array]:
    """The message functions' inputs of one step, at each edge's dst and src end."""
    num_types = edges.num_types
    of_m, of_mt = slice(0, num_types), slice(num_types, 2 * num_types)
    typed = edges.edge_type is not None
    if project_on_edges:
        h_src, h_dst = incidence.gather(h, "src"), incidence.gather(h, "dst")  # [E, d]
        if typed:
            at_dst, at_src = _typed_pair(weight, [h_dst, h_src], fns.node_kernel, dtype)
        else:
            at_dst = _project(h_dst, fns.receiver[:, of_m], dtype) + _project(h_src, fns.sender[:, of_m], dtype)
            at_src = _project(h_src, fns.receiver[:, of_mt], dtype) + _project(h_dst, fns.sender[:, of_mt], dtype)
    else:
        if typed:
            edge_type = jnp.clip(edges.edge_type, 0, num_types - 1)
            take = lambda x, end: incidence.gather_typed(x, end, edge_type)  # noqa: E731
        else:
            take = incidence.gather
        as_receiver, as_sender = _project(h, fns.receiver, dtype), _project(h, fns.sender, dtype)  # [N, 2F, d]
        at_dst = take(as_receiver[:, of_m], "dst") + take(as_sender[:, of_m], "src")
        at_src = take(as_receiver[:, of_mt], "src") + take(as_sender[:, of_mt], "dst")
    return at_dst + fns.edge_at_dst, at_src + fns.edge_at_src


def _deliver(pre_activation: jax.Array, end: str, edges: EdgeList, weight: jax.Array, incidence: Incidence,
             act: Callable[[jax.Array], jax.Array]) -> jax.Array:
    """Messages [E, (F,) d] -> [N, d] summed at the receiving `end`; masked edges carry none."""
    typed = edges.edge_type is not None
    message = act(pre_activation) if typed else jnp.einsum("ef,efd->ed", weight, act(pre_activation))
    message = jnp.where(edges.mask[:, None], message, 0.0)
    return incidence.scatter_sum(message, end)


class GNN(nn.Module):
    """GNN(G, r; K, d): input network, K typed message-passing steps, output map.

    Attributes:
      hidden_dim: d, the propagation dimension.
      out_dim: size of the output node vectors (W_out).
      num_steps: K; 0 gives W_out(f_in(v, r)).
      out_bias: whether W_out has a bias (a bias is pointless, and gets no gradient, when its
        output is softmax-normalised over nodes).
      activation: the nonlinearity of f_in and of the message functions.
      dtype: computation dtype (None: from the inputs).
      param_dtype: parameter dtype.
    """

    hidden_dim: int
    out_dim: int
    num_steps: int
    out_bias: bool = True
    activation: Callable[[jax.Array], jax.Array] = nn.relu
    dtype: Any = None
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self, nodes: jax.Array, node_mask: jax.Array, edges: EdgeList, context: jax.Array
    ) -> jax.Array:
        """Refines the node vectors of one graph.

        Args:
          nodes: [N, Dv] node vectors v_0.
          node_mask: [N] bool real nodes.
          edges: E edges with F types.
          context: [Dc] the context r, shared by every node and edge.

        Returns:
          [N, out_dim] refined node vectors, zero on padded nodes.
        """
        num_nodes, num_edges, num_types = nodes.shape[0], edges.src.shape[0], edges.num_types
        d, act = self.hidden_dim, self.activation
        dense = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        nodes = jnp.where(node_mask[:, None], nodes, 0.0)
        weight = jnp.where(edges.mask[:, None], edges.weight, 0.0)
        incidence = Incidence.of(edges, num_nodes)

        # Input network f_in on the nodes.
        node_context = nn.Dense(d, use_bias=False, name="node_context", **dense)(context)
        h = act(nn.Dense(d, name="node_input", **dense)(nodes) + node_context[None, :])
        if self.num_steps > 0:
            fns, dtype = self._message_functions(edges, weight, context, h)
            aggregator = nn.GRUCell(d, recurrent_kernel_init=TORCH_RNN_INIT, name="aggregator", **dense)
            typed = edges.edge_type is not None
            project_on_edges = _project_on_edges(num_nodes, num_edges, num_types, d, typed, incidence)
            for _ in range(self.num_steps):
                at_dst, at_src = _pre_activations(h, fns, edges, weight, incidence, project_on_edges, dtype)
                received = (_deliver(at_dst, "dst", edges, weight, incidence, act)
                            + _deliver(at_src, "src", edges, weight, incidence, act))
                h, _ = aggregator(h, received)
        out = nn.Dense(self.out_dim, use_bias=self.out_bias, name="output", **dense)(h)
        return jnp.where(node_mask[:, None], out, 0.0)

    def _message_functions(self, edges: EdgeList, weight: jax.Array, context: jax.Array,
                           h: jax.Array) -> tuple[_MessageFunctions, Any]:
        """f_in on the edges and the message functions' weights (one per type and receiving end)."""
        d, act, num_types = self.hidden_dim, self.activation, edges.num_types
        dense = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        feature = jnp.where(edges.mask[:, None], edges.feature, 0.0)
        edge_context = nn.Dense(d, use_bias=False, name="edge_context", **dense)(context)
        e1 = act(nn.Dense(d, name="edge_input", **dense)(feature) + edge_context[None, :])
        typed_kernel = functools.partial(_TypedKernel, 2 * num_types, d, param_dtype=self.param_dtype)
        edge_kernel, edge_bias = typed_kernel(use_bias=True, name="message_edge")(d)  # [d, 2F, d], [2F, d]
        receiver, _ = typed_kernel(name="message_receiver")(d)
        sender, _ = typed_kernel(name="message_sender")(d)
        dtype = self.dtype or jnp.result_type(h, receiver)
        edge_kernel, edge_bias, receiver, sender = (x.astype(dtype) for x in (edge_kernel, edge_bias, receiver, sender))
        of_m, of_mt = slice(0, num_types), slice(num_types, 2 * num_types)
        if edges.edge_type is not None:
            # Each typed edge carries one message function per end, of its own type. v_dst enters
            # the M message (received at dst) as receiver and the Mᵀ message (received at src)
            # as sender; v_src the other way round. Stacked once for all steps.
            edge_pairs = _stacked_kernels([(edge_kernel[:, of_m], edge_kernel[:, of_mt])], d)
            at_dst, at_src = _typed_pair(weight, [e1], edge_pairs, dtype)
            bias = weight.astype(dtype) @ jnp.concatenate([edge_bias[of_m], edge_bias[of_mt]], axis=-1)  # [E, 2d]
            node_kernel = _stacked_kernels(
                [(receiver[:, of_m], sender[:, of_mt]), (sender[:, of_m], receiver[:, of_mt])], d)
            fns = _MessageFunctions(receiver, sender, node_kernel, at_dst + bias[:, :d], at_src + bias[:, d:])
        else:
            edge_term = _project(e1, edge_kernel, dtype) + edge_bias[None]  # [E, 2F, d]
            fns = _MessageFunctions(receiver, sender, None, edge_term[:, of_m], edge_term[:, of_mt])
        return fns, dtype
