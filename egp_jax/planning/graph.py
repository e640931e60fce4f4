"""The evolving graph of the EGP agent: a fixed-capacity padded graph and its pure updates.

One episode, unbatched; callers `vmap`. Section 3.1 of the paper: visited (internal) nodes are
places the agent has stood, frontier (leaf) nodes are navigable places seen but not visited; a
viewpoint is never in two slots. Edges form a padded directed list with the paper's three
function types:

  * `FRONTIER`  visited -> frontier, added by `expand` from the current node;
  * `FORWARD`   visited u -> visited v, in the direction the agent discovered v from u;
  * `BACKWARD`  its twin v -> u.

When a frontier node is visited, its incoming FRONTIER edges become FORWARD and each gains a
BACKWARD twin. The twin carries the same edge feature as the edge it mirrors (the observation
only gives the outgoing direction's feature); the type tells the two apart. Each ordered pair of
slots has at most one edge.

Known routes (for the graph jump) are kept as all-pairs tables over the undirected version of
the edge list, with edge lengths in metres, where every intermediate node is visited (a frontier
node can only be a route's endpoint). The tables are updated incrementally: inserting an edge
relaxes every pair through it, visiting a node relaxes every pair through it (one
Floyd-Warshall pass), so `route` is a table walk. Entries between two real slots are exact
(float32 sums); entries involving a padded slot are unspecified.

Capacity: nodes fill the first free slots, edges likewise. A node or edge that does not fit is
dropped whole (a frontier node is only admitted together with its edge, so no unreachable node
is ever written), `overflow` is set and `num_dropped` counts what was lost. Writes use an explicit
out-of-range sentinel with `mode="drop"` and every admitted index is checked against the free
count first, so no write lands in a wrong slot.

Storage is O(N + E) apart from the two [N, N] scalar route tables.
"""
from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from egp_jax.env.world import UNREACHABLE

__all__ = [
    "NO_ROUTE", "NUM_EDGE_TYPES", "capacity_at", "default_capacity", "EdgeType", "expand", "find_slot", "init",
    "pad", "PlannerGraph", "route", "visit",
]

# Known-route distance where no route through visited nodes exists; the same finite stand-in as
# the World's true distances, so the two can be compared and summed without inf arithmetic.
NO_ROUTE = UNREACHABLE


class EdgeType(enum.IntEnum):
    """The paper's three function types of the connectivity tensor M."""

    FORWARD = 0
    BACKWARD = 1
    FRONTIER = 2


NUM_EDGE_TYPES = len(EdgeType)


@struct.dataclass
class PlannerGraph:
    """The agent's graph of one episode at fixed capacity (N node slots, E edge slots).

    Real slots are those with `node_mask` / `edge_mask` True; everything else is padding and may
    hold anything. `current` is always a real, visited slot.
    """

    viewpoint: jax.Array  # [N] int32 local viewpoint index in the scan (0 on padding)
    node_mask: jax.Array  # [N] bool real slots
    visited: jax.Array  # [N] bool visited nodes; frontier = node_mask & ~visited
    node_embedding: jax.Array  # [N, Dn] float32 visited: location embedding, frontier: candidate embedding
    step_added: jax.Array  # [N] int32 decision step at which the node entered the graph
    edge_src: jax.Array  # [E] int32 node slot
    edge_dst: jax.Array  # [E] int32 node slot
    edge_type: jax.Array  # [E] int32 EdgeType
    edge_feature: jax.Array  # [E, De] float32
    edge_length: jax.Array  # [E] float32 metres
    edge_mask: jax.Array  # [E] bool
    route_distance: jax.Array  # [N, N] float32 known-route metres via visited nodes, NO_ROUTE where none
    route_next: jax.Array  # [N, N] int32 next slot on that route (the row's own slot where none)
    current: jax.Array  # [] int32 slot of the agent
    overflow: jax.Array  # [] bool some node or edge did not fit and was dropped
    num_dropped: jax.Array  # [] int32 nodes + edges dropped so far

    @property
    def max_nodes(self) -> int:
        return int(self.viewpoint.shape[-1])

    @property
    def max_edges(self) -> int:
        return int(self.edge_src.shape[-1])

    @property
    def num_nodes(self) -> jax.Array:
        """[] int32 (or [B] when batched): real node slots."""
        return jnp.sum(self.node_mask, axis=-1, dtype=jnp.int32)

    @property
    def num_edges(self) -> jax.Array:
        """[] int32 (or [B]): real edge slots."""
        return jnp.sum(self.edge_mask, axis=-1, dtype=jnp.int32)

    @property
    def frontier_mask(self) -> jax.Array:
        """[N] bool: real nodes seen but not visited."""
        return self.node_mask & ~self.visited

    @property
    def valid_action_mask(self) -> jax.Array:
        """[N] bool: the planner's actions, every frontier node plus the current node (STOP)."""
        slots = jnp.broadcast_to(jnp.arange(self.max_nodes), self.node_mask.shape)
        return self.frontier_mask | (self.node_mask & (slots == self.current[..., None]))


def default_capacity(max_decisions: int, max_degree: int = 13, top_k: int = 16) -> tuple[int, int]:
    """Node and edge capacities that an episode of `max_decisions` decisions never overflows.

    The bound assumes the rollout expands once at the start and at most once after each
    decision (so `max_decisions + 1` expansions), that every move ends along a known edge, and
    that the candidates of a location are all its navigation-graph neighbours (degree at most
    `max_degree`). The first expansion adds at most `k1 = min(top_k, max_degree)` nodes. Every
    later one happens where the agent arrived from an adjacent node already in the graph, so it
    adds at most `k2 = min(top_k, max_degree - 1)` nodes (after a STOP nothing new is selected
    unless `top_k < max_degree`, and then `top_k <= k2`). Each expansion also adds at most as many
    adjacent pairs as it could add nodes, and a pair holds at most two edges (FRONTIER, later
    FORWARD + BACKWARD; or FORWARD + BACKWARD directly), hence

      max_nodes = 1 + k1 + max_decisions * k2,    max_edges = 2 * (max_nodes - 1).

    R2R (10 decisions, degree <= 13, top-K 16): 134 nodes, 266 edges. Should an input break the
    assumptions, the graph flags `overflow` instead of corrupting itself.

    Args:
      max_decisions: T, the decisions per episode.
      max_degree: the largest number of candidates a location offers.
      top_k: candidates kept per expansion.

    Returns:
      (max_nodes, max_edges).
    """
    if max_decisions < 0 or max_degree < 1 or top_k < 1:
        raise ValueError(
            f"default_capacity needs max_decisions >= 0, max_degree >= 1, top_k >= 1; got "
            f"{max_decisions}, {max_degree}, {top_k}"
        )
    first = min(top_k, max_degree)
    later = min(top_k, max_degree - 1)
    max_nodes = 1 + first + max_decisions * later
    return max_nodes, 2 * (max_nodes - 1)


def capacity_at(decision: int, max_degree: int = 13, top_k: int = 16) -> tuple[int, int]:
    """Node and edge counts that the graph cannot exceed after decision `decision`'s expansion.

    The argument of `default_capacity`, stopped at the expansion of decision `decision`
    (0-based): `1 + k1 + decision * k2` nodes and twice as many edges as non-start nodes. A
    rollout may hold its graph in this many slots up to that decision (`pad` then widens it);
    R2R: 14 nodes at decision 0, 122 at decision 9.

    Returns:
      (max_nodes, max_edges).
    """
    if decision < 0:
        raise ValueError(f"capacity_at needs decision >= 0, got {decision}")
    first_nodes, _ = default_capacity(0, max_degree, top_k)
    later = min(top_k, max_degree - 1)
    nodes = first_nodes + decision * later
    return nodes, 2 * (nodes - 1)


def pad(graph: PlannerGraph, max_nodes: int, max_edges: int) -> PlannerGraph:
    """The same graph in `max_nodes` node slots and `max_edges` edge slots (at least as many as
    it has; the new slots are padding, and the route tables' new entries are NO_ROUTE, with
    each row's own slot as next hop).

    Raises:
      ValueError: fewer slots than the graph has.
    """
    n, e = graph.max_nodes, graph.max_edges
    if max_nodes < n or max_edges < e:
        raise ValueError(f"pad cannot shrink a graph of {n} nodes, {e} edges to {max_nodes}, {max_edges}")
    dn, de = max_nodes - n, max_edges - e

    def grow(x, amount, axes=(0,), value=0):
        widths = [(0, amount if i in axes else 0) for i in range(x.ndim)]
        return jnp.pad(x, widths, constant_values=value)

    slots = jnp.arange(max_nodes, dtype=jnp.int32)
    route_next = grow(graph.route_next, dn, (0, 1))
    is_new = (slots[:, None] >= n) | (slots[None, :] >= n)
    return graph.replace(
        viewpoint=grow(graph.viewpoint, dn), node_mask=grow(graph.node_mask, dn), visited=grow(graph.visited, dn),
        node_embedding=grow(graph.node_embedding, dn), step_added=grow(graph.step_added, dn),
        edge_src=grow(graph.edge_src, de), edge_dst=grow(graph.edge_dst, de), edge_type=grow(graph.edge_type, de),
        edge_feature=grow(graph.edge_feature, de), edge_length=grow(graph.edge_length, de),
        edge_mask=grow(graph.edge_mask, de),
        route_distance=grow(graph.route_distance, dn, (0, 1), NO_ROUTE),
        route_next=jnp.where(is_new, slots[:, None], route_next),
    )


def init(
    max_nodes: int,
    max_edges: int,
    node_dim: int,
    edge_dim: int,
    start_viewpoint: jax.Array | int,
    start_embedding: jax.Array,
) -> PlannerGraph:
    """A graph holding only the start node: slot 0, visited, current.

    Args:
      max_nodes: N (static).
      max_edges: E (static).
      node_dim: Dn (static).
      edge_dim: De (static).
      start_viewpoint: [] int32 local viewpoint index.
      start_embedding: [Dn] location embedding of the start.

    Returns:
      The initial PlannerGraph.
    """
    if max_nodes < 1 or max_edges < 1:
        raise ValueError(f"init needs max_nodes >= 1 and max_edges >= 1, got {max_nodes}, {max_edges}")
    if start_embedding.shape != (node_dim,):
        raise ValueError(f"start_embedding has shape {start_embedding.shape}, expected ({node_dim},)")
    slots = jnp.arange(max_nodes, dtype=jnp.int32)
    node_mask = slots == 0
    diagonal = jnp.eye(max_nodes, dtype=bool) & node_mask[:, None]
    return PlannerGraph(
        viewpoint=jnp.where(node_mask, jnp.asarray(start_viewpoint, jnp.int32), 0),
        node_mask=node_mask,
        visited=node_mask,
        node_embedding=jnp.where(
            node_mask[:, None], jnp.asarray(start_embedding, jnp.float32)[None, :], 0.0
        ),
        step_added=jnp.zeros((max_nodes,), jnp.int32),
        edge_src=jnp.zeros((max_edges,), jnp.int32),
        edge_dst=jnp.zeros((max_edges,), jnp.int32),
        edge_type=jnp.zeros((max_edges,), jnp.int32),
        edge_feature=jnp.zeros((max_edges, edge_dim), jnp.float32),
        edge_length=jnp.zeros((max_edges,), jnp.float32),
        edge_mask=jnp.zeros((max_edges,), bool),
        route_distance=jnp.where(diagonal, 0.0, NO_ROUTE).astype(jnp.float32),
        route_next=jnp.broadcast_to(slots[:, None], (max_nodes, max_nodes)),
        current=jnp.zeros((), jnp.int32),
        overflow=jnp.zeros((), bool),
        num_dropped=jnp.zeros((), jnp.int32),
    )


def _insert_route_star(
    distance: jax.Array, next_slot: jax.Array, real: jax.Array, visited: jax.Array,
    u: jax.Array, ends: jax.Array, lengths: jax.Array, active: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Relaxes every real pair through a star of new edges u - ends[k] (u visited), exactly.

    Equivalent to relaxing the edges one at a time, in O(D N + N^2) instead of O(D N^2): every
    new route passes through u, so it is `i ~> u ~> j` with each half the best route to u that
    may end with one new edge (`reach(v_k) + w_k`; a shortest route uses u once, so no more),
    and u, being visited, may be passed through.
    """
    n = distance.shape[0]
    slots = jnp.arange(n)
    ends = jnp.clip(ends, 0, n - 1)
    old_to_u = jnp.where(slots == u, 0.0, jnp.where(visited[u], distance[:, u], NO_ROUTE))  # [N]
    # reach(v_k)[i]: i ~> v_k, which then steps to u; v_k is passed through unless i == v_k.
    through_end = jnp.where(visited[ends][None, :], distance[:, ends], NO_ROUTE)  # [N, D]
    reach = jnp.where(slots[:, None] == ends[None, :], 0.0, through_end)
    via_new = jnp.where(active[None, :], reach + lengths[None, :], NO_ROUTE)  # [N, D]
    k = jnp.argmin(via_new, axis=1)
    best_new = jnp.take_along_axis(via_new, k[:, None], axis=1)[:, 0]
    use_new = best_new < old_to_u
    to_u = jnp.where(use_new, best_new, old_to_u)  # [N] routes are symmetric
    end_k = ends[k]
    first_hop_to_u = jnp.where(
        use_new, jnp.where(slots == end_k, u, next_slot[slots, end_k]), next_slot[:, u]
    )  # i != u: first hop of the best route i ~> u
    first_hop_from_u = jnp.where(use_new, end_k, next_slot[u, :])  # first hop of u ~> j
    via = to_u[:, None] + to_u[None, :]
    improve = jnp.any(active) & real[:, None] & real[None, :] & (via < distance) & (slots[:, None] != slots[None, :])
    hop = jnp.where((slots == u)[:, None], first_hop_from_u[None, :], first_hop_to_u[:, None])
    return jnp.where(improve, via, distance), jnp.where(improve, hop, next_slot)


def _relax_through(
    distance: jax.Array, next_slot: jax.Array, real: jax.Array, k: jax.Array, active: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """One Floyd-Warshall pass through k, which just became usable as an intermediate."""
    via = distance[:, k][:, None] + distance[k, :][None, :]
    improve = active & real[:, None] & real[None, :] & (via < distance)
    hop = jnp.broadcast_to(next_slot[:, k][:, None], next_slot.shape)
    return jnp.where(improve, via, distance), jnp.where(improve, hop, next_slot)


def _first_free(used: jax.Array, count: int) -> jax.Array:
    """[count] int32: the first `count` free slots in order, `len(used)` (out of range) past them."""
    size = used.shape[0]
    free = ~used
    ordinal = jnp.cumsum(free, dtype=jnp.int32) - 1
    hit = free[None, :] & (ordinal[None, :] == jnp.arange(count, dtype=jnp.int32)[:, None])  # [count, size]
    return jnp.where(jnp.any(hit, axis=1), jnp.argmax(hit, axis=1), size).astype(jnp.int32)


def _rank_by_score(score: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """beats[i, j]: valid j ranks before i (higher score, ties to the lower index); rank [D]."""
    index = jnp.arange(score.shape[0])
    safe = jnp.where(valid, score, 0.0)
    higher = safe[None, :] > safe[:, None]
    tie = (safe[None, :] == safe[:, None]) & (index[None, :] < index[:, None])
    beats = valid[None, :] & (higher | tie)
    return beats, jnp.sum(beats, axis=1, dtype=jnp.int32)


def expand(
    graph: PlannerGraph,
    cand_viewpoint: jax.Array,
    cand_mask: jax.Array,
    cand_embedding: jax.Array,
    cand_edge_feature: jax.Array,
    cand_length: jax.Array,
    cand_score: jax.Array,
    top_k: int,
    step: jax.Array | int,
) -> PlannerGraph:
    """Adds the current node's top-K candidates to the graph.

    The valid candidates (masked, not the current viewpoint, first copy of a repeated viewpoint)
    are ranked by `cand_score` (ties to the lower candidate index); the best `top_k` are kept
    (`top_k >= D` keeps all). A kept viewpoint that is new gets a frontier slot (its embedding and
    `step_added = step`) and a FRONTIER edge current -> it; one already in the graph gets no
    second slot and keeps its first embedding: a frontier one gains the FRONTIER edge from the
    current node, a visited one a FORWARD current -> it plus BACKWARD twin, in both cases only if
    the pair is not already joined (so expanding the same place twice adds nothing). Kept
    candidates are admitted in rank order while nodes and edges fit; the rest are dropped and
    counted (greedy: a later candidate is still admitted if it fits). Routes are updated through
    every new edge.

    Args:
      graph: the graph; `graph.current` is the place observed.
      cand_viewpoint: [D] int32 candidates' local viewpoint indices.
      cand_mask: [D] bool real candidates.
      cand_embedding: [D, Dn] frontier-node embeddings.
      cand_edge_feature: [D, De] features of the edges current -> candidate.
      cand_length: [D] float32 metres from the current viewpoint.
      cand_score: [D] float32 ranking score (e.g. the local policy's logit or probability).
      top_k: K, static.
      step: [] int32 the decision step, recorded in `step_added`.

    Returns:
      The expanded graph.
    """
    _check_candidates(graph, cand_viewpoint, cand_mask, cand_embedding, cand_edge_feature, cand_length, cand_score,
                      top_k)
    ranked = _rank_candidates(graph, cand_viewpoint, cand_mask, cand_embedding, cand_edge_feature, cand_length,
                              cand_score, top_k)
    needs = _candidate_needs(graph, ranked)
    admitted, node_ordinal, edge_ordinal, dropped = _admit(graph, ranked, needs)
    return _write_candidates(graph, ranked, needs, admitted, node_ordinal, edge_ordinal, dropped, step)


def _check_candidates(graph, cand_viewpoint, cand_mask, cand_embedding, cand_edge_feature, cand_length, cand_score,
                      top_k) -> None:
    d = cand_viewpoint.shape[0]
    if top_k < 1:
        raise ValueError(f"expand needs top_k >= 1, got {top_k}")
    for name, value, width in (
        ("cand_embedding", cand_embedding, graph.node_embedding.shape[-1]),
        ("cand_edge_feature", cand_edge_feature, graph.edge_feature.shape[-1]),
    ):
        if value.shape != (d, width):
            raise ValueError(f"{name} has shape {value.shape}, expected {(d, width)}")
    for name, value in (("cand_mask", cand_mask), ("cand_length", cand_length), ("cand_score", cand_score)):
        if value.shape != (d,):
            raise ValueError(f"{name} has shape {value.shape}, expected ({d},)")


class _Ranked(NamedTuple):
    """`expand`'s candidates in rank order (the kept ones first, best first)."""

    selected: jax.Array  # [D] bool kept: valid and within the top K
    viewpoint: jax.Array  # [D] int32
    embedding: jax.Array  # [D, Dn] float32
    feature: jax.Array  # [D, De] float32
    length: jax.Array  # [D] float32


def _rank_candidates(graph, cand_viewpoint, cand_mask, cand_embedding, cand_edge_feature, cand_length, cand_score,
                     top_k) -> _Ranked:
    """The valid candidates (masked, not the current viewpoint, first copy of a repeated one),
    the best `top_k` of them selected, all in rank order so that under overflow the best
    candidates are the ones kept."""
    d = cand_viewpoint.shape[0]
    index = jnp.arange(d)
    valid = cand_mask & (cand_viewpoint != graph.viewpoint[graph.current])
    beats, _ = _rank_by_score(cand_score, valid)
    repeated = jnp.any(beats & (cand_viewpoint[None, :] == cand_viewpoint[:, None]), axis=1)
    valid = valid & ~repeated
    _, rank = _rank_by_score(cand_score, valid)
    selected = valid & (rank < top_k)
    order = jnp.argsort(jnp.where(selected, rank, d + index))
    return _Ranked(
        selected=selected[order], viewpoint=cand_viewpoint[order], embedding=cand_embedding[order].astype(jnp.float32),
        feature=cand_edge_feature[order].astype(jnp.float32), length=cand_length[order].astype(jnp.float32),
    )


class _Needs(NamedTuple):
    """What each ranked candidate needs written: a node slot and 0, 1 or 2 edges."""

    found: jax.Array  # [D] bool the viewpoint already has a slot
    found_slot: jax.Array  # [D] int32 that slot (meaningless where not found)
    found_visited: jax.Array  # [D] bool the slot is a visited node
    node: jax.Array  # [D] bool a new node slot
    edges: jax.Array  # [D] int32 new edges


def _candidate_needs(graph: PlannerGraph, ranked: _Ranked) -> _Needs:
    """A new viewpoint needs a slot and a FRONTIER edge; a known frontier node the FRONTIER edge
    from the current node if it lacks one; a known visited node a FORWARD + BACKWARD pair if the
    two are not joined yet."""
    current = graph.current
    match = graph.node_mask[None, :] & (graph.viewpoint[None, :] == ranked.viewpoint[:, None])  # [D, N]
    found = jnp.any(match, axis=1)
    found_slot = jnp.argmax(match, axis=1).astype(jnp.int32)
    found_visited = found & graph.visited[found_slot]
    src, dst, live = graph.edge_src[None, :], graph.edge_dst[None, :], graph.edge_mask[None, :]
    out_exists = jnp.any(live & (src == current) & (dst == found_slot[:, None]), axis=1)
    in_exists = jnp.any(live & (src == found_slot[:, None]) & (dst == current), axis=1)
    selected = ranked.selected
    edges = jnp.where(
        ~selected, 0,
        jnp.where(~found, 1,
                  jnp.where(found_visited, jnp.where(out_exists | in_exists, 0, 2),
                            jnp.where(out_exists, 0, 1))),
    ).astype(jnp.int32)
    return _Needs(found, found_slot, found_visited, selected & ~found, edges)


def _admit(graph: PlannerGraph, ranked: _Ranked, needs: _Needs) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Greedy in rank order: a candidate is admitted when its node (if new) and its edges still
    fit, so a known viewpoint needing only an edge is not refused behind a node that did not fit.

    Returns:
      admitted [D] bool; node_ordinal, edge_ordinal [D] int32 (how many free node / edge slots the
      candidates before it took); dropped [] int32 nodes + edges that did not fit.
    """
    def admit(room, need):
        nodes_left, edges_left = room
        wants_node, wants_edges, wanted = need
        fits = (wants_node.astype(jnp.int32) <= nodes_left) & (wants_edges <= edges_left)
        ok = wanted & (wants_edges > 0) & fits
        node_ordinal = jnp.int32(graph.max_nodes) - graph.num_nodes - nodes_left
        edge_ordinal = jnp.int32(graph.max_edges) - graph.num_edges - edges_left
        taken = (jnp.where(ok, wants_node.astype(jnp.int32), 0), jnp.where(ok, wants_edges, 0))
        return (nodes_left - taken[0], edges_left - taken[1]), (ok, node_ordinal, edge_ordinal)

    room = (graph.max_nodes - graph.num_nodes, graph.max_edges - graph.num_edges)
    _, (admitted, node_ordinal, edge_ordinal) = jax.lax.scan(admit, room, (needs.node, needs.edges, ranked.selected))
    dropped = jnp.sum(jnp.where(ranked.selected & ~admitted, needs.node.astype(jnp.int32) + needs.edges, 0))
    return admitted, node_ordinal, edge_ordinal, dropped


def _write_candidates(graph: PlannerGraph, ranked: _Ranked, needs: _Needs, admitted: jax.Array,
                      node_ordinal: jax.Array, edge_ordinal: jax.Array, dropped: jax.Array,
                      step: jax.Array | int) -> PlannerGraph:
    """Writes the admitted candidates' nodes and edges into the first free slots (an explicit
    out-of-range sentinel and `mode="drop"` for everything else) and relaxes the routes."""
    n, e = graph.max_nodes, graph.max_edges
    d = ranked.viewpoint.shape[0]
    current = graph.current
    free_nodes = _first_free(graph.node_mask, d)
    free_edges = _first_free(graph.edge_mask, 2 * d)
    new_slot = free_nodes[jnp.clip(node_ordinal, 0, d - 1)]
    write_node = admitted & needs.node
    node_index = jnp.where(write_node, new_slot, n)  # n: the explicit "no write" sentinel
    slot = jnp.where(needs.found, needs.found_slot, new_slot)
    first_index = jnp.where(admitted, free_edges[jnp.clip(edge_ordinal, 0, 2 * d - 1)], e)
    second_index = jnp.where(
        admitted & (needs.edges == 2), free_edges[jnp.clip(edge_ordinal + 1, 0, 2 * d - 1)], e
    )
    first_type = jnp.where(needs.found_visited, EdgeType.FORWARD, EdgeType.FRONTIER).astype(jnp.int32)

    def put(array, first_value, second_value):
        array = array.at[first_index].set(first_value, mode="drop")
        return array.at[second_index].set(second_value, mode="drop")

    step = jnp.asarray(step, jnp.int32)
    new_nodes = jnp.zeros((n,), bool).at[node_index].set(True, mode="drop")
    node_mask = graph.node_mask | new_nodes
    visited = graph.visited & ~new_nodes
    slots = jnp.arange(n, dtype=jnp.int32)
    fresh = new_nodes[:, None] | new_nodes[None, :]
    distance = jnp.where(fresh, NO_ROUTE, graph.route_distance)
    distance = jnp.where(jnp.eye(n, dtype=bool) & new_nodes[:, None], 0.0, distance)
    next_slot = jnp.where(fresh, slots[:, None], graph.route_next)
    distance, next_slot = _insert_route_star(
        distance, next_slot, node_mask, visited, current, slot, ranked.length, admitted
    )
    return graph.replace(
        viewpoint=graph.viewpoint.at[node_index].set(ranked.viewpoint, mode="drop"),
        node_mask=node_mask,
        visited=visited,
        node_embedding=graph.node_embedding.at[node_index].set(ranked.embedding, mode="drop"),
        step_added=graph.step_added.at[node_index].set(step, mode="drop"),
        edge_src=put(graph.edge_src, current, slot),
        edge_dst=put(graph.edge_dst, slot, current),
        edge_type=put(graph.edge_type, first_type, jnp.int32(EdgeType.BACKWARD)),
        edge_feature=put(graph.edge_feature, ranked.feature, ranked.feature),
        edge_length=put(graph.edge_length, ranked.length, ranked.length),
        edge_mask=put(graph.edge_mask, True, True),
        route_distance=distance,
        route_next=next_slot,
        overflow=graph.overflow | (dropped > 0),
        num_dropped=graph.num_dropped + dropped,
    )


def visit(graph: PlannerGraph, slot: jax.Array | int, location_embedding: jax.Array) -> PlannerGraph:
    """The agent arrives at `slot`.

    The node's embedding becomes `location_embedding` on every arrival (the paper embeds the
    location observed at each state the agent stands at; this also lets a rollout `init` with a
    placeholder start embedding and set it with its first `visit`). A frontier node becomes
    visited: its incoming FRONTIER edges become FORWARD (visited -> it) and each gains a BACKWARD
    twin (as many as fit; the rest are dropped and counted), and routes may now pass through it.
    At an already-visited node the edges and routes are unchanged. A `slot` that is not a real
    node (out of range or padding) leaves the graph unchanged.

    Args:
      graph: the graph.
      slot: [] int32 node slot reached.
      location_embedding: [Dn] the location's embedding.

    Returns:
      The updated graph.
    """
    n, e = graph.max_nodes, graph.max_edges
    if location_embedding.shape != graph.node_embedding.shape[-1:]:
        raise ValueError(
            f"location_embedding has shape {location_embedding.shape}, "
            f"expected {graph.node_embedding.shape[-1:]}"
        )
    slot = jnp.asarray(slot, jnp.int32)
    # Gathers clamp out-of-range indices, which could land on a real slot: check the range first.
    in_range = (slot >= 0) & (slot < n)
    target = jnp.clip(slot, 0, n - 1)
    real = in_range & graph.node_mask[target]
    was_frontier = real & ~graph.visited[target]
    slots = jnp.arange(n, dtype=jnp.int32)
    is_target = slots == target

    incoming = (
        was_frontier & graph.edge_mask & (graph.edge_type == EdgeType.FRONTIER) & (graph.edge_dst == target)
    )
    free_edges = _first_free(graph.edge_mask, e)
    twin_rank = jnp.cumsum(incoming, dtype=jnp.int32)
    fits = twin_rank <= e - graph.num_edges
    write = incoming & fits
    twin_index = jnp.where(write, free_edges[jnp.clip(twin_rank - 1, 0, e - 1)], e)
    dropped = jnp.sum(incoming & ~fits, dtype=jnp.int32)

    def twin(array, value):
        return array.at[twin_index].set(value, mode="drop")

    distance, next_slot = _relax_through(
        graph.route_distance, graph.route_next, graph.node_mask, target, was_frontier
    )
    return graph.replace(
        visited=graph.visited | (is_target & real),
        node_embedding=jnp.where(
            (is_target & real)[:, None],
            location_embedding.astype(jnp.float32)[None, :],
            graph.node_embedding,
        ),
        edge_src=twin(graph.edge_src, graph.edge_dst),
        edge_dst=twin(graph.edge_dst, graph.edge_src),
        edge_type=twin(
            jnp.where(incoming, EdgeType.FORWARD, graph.edge_type), jnp.int32(EdgeType.BACKWARD)
        ),
        edge_feature=twin(graph.edge_feature, graph.edge_feature),
        edge_length=twin(graph.edge_length, graph.edge_length),
        edge_mask=twin(graph.edge_mask, True),
        route_distance=distance,
        route_next=next_slot,
        current=jnp.where(real, target, graph.current),
        overflow=graph.overflow | (dropped > 0),
        num_dropped=graph.num_dropped + dropped,
    )


def find_slot(graph: PlannerGraph, viewpoint: jax.Array | int) -> tuple[jax.Array, jax.Array]:
    """The slot holding `viewpoint`.

    Returns:
      (slot [] int32, 0 when absent; found [] bool).
    """
    match = graph.node_mask & (graph.viewpoint == jnp.asarray(viewpoint, jnp.int32))
    return jnp.argmax(match).astype(jnp.int32), jnp.any(match)


def route(
    graph: PlannerGraph, source_slot: jax.Array | int, target_slot: jax.Array | int, max_hops: int
) -> tuple[jax.Array, jax.Array]:
    """The shortest known route from `source_slot` to `target_slot`, as the slots to step to.

    Every intermediate slot is a visited node and consecutive slots are joined by an edge.
    `max_hops = max_decisions + 1` always suffices in a rollout (intermediates are distinct
    visited nodes, and at most one node is visited per decision besides the start); a longer
    route is cut to its first `max_hops` hops, recognisable because its last hop is not the
    target.

    Args:
      graph: the graph.
      source_slot: [] int32.
      target_slot: [] int32.
      max_hops: static length of the output.

    Returns:
      hops: [max_hops] int32 slots after the source in order, ending at the target; padded with
        the target.
      hop_mask: [max_hops] bool real hops; all False when source == target, when either slot is
        not a real node, or when no known route exists.
    """
    n = graph.max_nodes
    source = jnp.asarray(source_slot, jnp.int32)
    target = jnp.asarray(target_slot, jnp.int32)

    def is_real(s):
        return (s >= 0) & (s < n) & graph.node_mask[jnp.clip(s, 0, n - 1)]

    known = (
        is_real(source) & is_real(target) & (source != target)
        & (graph.route_distance[jnp.clip(source, 0, n - 1), jnp.clip(target, 0, n - 1)] < NO_ROUTE)
    )

    def walking(state):
        i, at, _, _ = state
        return (i < max_hops) & known & (at != target)

    def hop(state):
        i, at, hops, hop_mask = state
        nxt = graph.route_next[at, target]
        return i + 1, nxt, hops.at[i].set(nxt), hop_mask.at[i].set(True)

    # A while loop, not a scan over `max_hops`: a route stops at its target (under vmap, the
    # longest route of the batch), and the rest stays padding.
    start = (0, jnp.clip(source, 0, n - 1), jnp.full((max_hops,), target), jnp.zeros((max_hops,), bool))
    _, _, hops, hop_mask = jax.lax.while_loop(walking, hop, start)
    return hops.astype(jnp.int32), hop_mask
