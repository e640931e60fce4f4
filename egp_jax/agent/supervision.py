"""Supervision targets for student-forced imitation learning, computed inside the rollout.

At every decision the agent stands on a visited node of its graph, and its valid actions are
node slots (frontier nodes, the current node meaning STOP, and for the local agent also visited
neighbours). Given those, each rule picks one target slot:

* `GRAPH_NDTW` (default, the paper's graph-augmented supervision with M = nDTW): the valid
  action whose known route, appended to the trajectory so far, maximises nDTW against the
  reference path. The trajectory's DTW row is carried along the episode (`DtwRow`), so scoring a
  candidate costs only its route's hops. Ties go to the shorter route.
* `GRAPH_FURTHEST` (the original code's R2R variant): the valid action furthest along the
  reference path; STOP when the agent stands on the goal; the shortest rule when no valid
  action beyond the current one lies on the reference.
* `SHORTEST` (the ablation): STOP at the goal, else the valid action minimising known-route
  length plus true distance to the goal.

All functions are unbatched and jittable; targets carry no gradient.
"""
from __future__ import annotations

import enum

import jax
import jax.numpy as jnp
from flax import struct

from egp_jax.errors import parse_enum


__all__ = [
    "SUCCESS_DISTANCE", "Supervision", "DtwRow", "dtw_init", "dtw_extend", "ndtw_from_row",
    "TargetInputs", "shortest_target", "furthest_target", "ndtw_target", "target",
]

SUCCESS_DISTANCE = 3.0  # metres, the R2R success threshold (also nDTW's normaliser)
_BIG = 1.0e9  # finite "infinity" for DTW cells, so no inf - inf or inf * 0 ever appears


class Supervision(enum.Enum):
    GRAPH_NDTW = "graph_ndtw"
    GRAPH_FURTHEST = "graph_furthest"
    SHORTEST = "shortest"

    @classmethod
    def parse(cls, name: str) -> "Supervision":
        return parse_enum(cls, name, "supervision")


@struct.dataclass
class DtwRow:
    """The last row of the DTW table of the trajectory so far against the reference.

    `cost[j]` is DTW(trajectory, reference[:j]); `cost[0]` is 0 before any point and _BIG after.
    """

    cost: jax.Array  # [P + 1] float32


def dtw_init(max_path_len: int) -> DtwRow:
    return DtwRow(cost=jnp.full((max_path_len + 1,), _BIG, jnp.float32).at[0].set(0.0))


def dtw_extend(row: DtwRow, point_to_reference: jax.Array, path_mask: jax.Array) -> DtwRow:
    """Appends one trajectory point, given its distances to each reference viewpoint.

    Args:
      row: the row before the point.
      point_to_reference: [P] float32 d(point, reference[j]).
      path_mask: [P] bool real reference entries (a prefix).
    """
    old = row.cost
    # new[j] = c_j + min(old[j], new[j-1], old[j-1]) is a min-plus recurrence along j. With
    # a_j = c_j + min(old[j], old[j-1]) and C_j = c_1 + ... + c_j it unrolls to
    # new[j] = C_j + min_{k <= j} (a_k - C_k): a cumulative sum and a cumulative minimum, with
    # no sequential scan (cheaper to compile inside the rollout's nested vmaps).
    c = jnp.where(path_mask, point_to_reference, 0.0)
    a = c + jnp.minimum(old[1:], old[:-1])
    cum = jnp.cumsum(c)
    new = cum + jax.lax.cummin(a - cum, axis=0)
    new = jnp.where(path_mask, jnp.minimum(new, _BIG), _BIG)
    return DtwRow(cost=jnp.concatenate([jnp.full((1,), _BIG, jnp.float32), new]))


def ndtw_from_row(row: DtwRow, path_mask: jax.Array) -> jax.Array:
    """[] nDTW = exp(-DTW / (3 |R|)) of the trajectory summarised by `row`."""
    n = jnp.maximum(jnp.sum(path_mask.astype(jnp.int32)), 1)
    dtw = row.cost[n]
    return jnp.exp(-dtw / (SUCCESS_DISTANCE * n.astype(jnp.float32)))


@struct.dataclass
class TargetInputs:
    """What the rules need at one decision (unbatched). N node slots, R route hops, P path."""

    action_mask: jax.Array  # [N] bool valid actions
    current: jax.Array  # [] int32 slot of the agent (= STOP)
    node_viewpoint: jax.Array  # [N] int32
    route_distance: jax.Array  # [N] float32 known-route metres from the current node
    route_viewpoints: jax.Array  # [N, R] int32 viewpoints along the route to each node
    route_mask: jax.Array  # [N, R] bool
    distances: jax.Array  # [V, V] float32 true shortest-path metres in this scan
    path: jax.Array  # [P] int32 reference path
    path_mask: jax.Array  # [P] bool
    goal: jax.Array  # [] int32
    dtw_row: DtwRow  # the trajectory so far


def _pick(score: jax.Array, mask: jax.Array, fallback: jax.Array) -> jax.Array:
    """argmax of `score` over `mask`; `fallback` when the mask is empty."""
    best = jnp.argmax(jnp.where(mask, score, -jnp.inf))
    return jnp.where(jnp.any(mask), best.astype(jnp.int32), fallback)


def shortest_target(x: TargetInputs) -> jax.Array:
    at_goal = x.node_viewpoint[x.current] == x.goal
    moves = x.action_mask & (jnp.arange(x.action_mask.shape[0]) != x.current)
    cost = x.route_distance + x.distances[x.node_viewpoint, x.goal]
    best = _pick(-cost, moves, x.current)
    return jnp.where(at_goal, x.current, best)


def furthest_target(x: TargetInputs) -> jax.Array:
    p = x.path.shape[0]
    on_path = (x.node_viewpoint[:, None] == x.path[None, :]) & x.path_mask[None, :]  # [N, P]
    index = jnp.max(jnp.where(on_path, jnp.arange(p)[None, :], -1), axis=1)  # [N]
    last = jnp.sum(x.path_mask.astype(jnp.int32)) - 1
    at_goal = index[x.current] == last
    candidates = x.action_mask & (index > index[x.current])
    best = _pick(index.astype(jnp.float32) - 1e-3 * x.route_distance, candidates, shortest_target(x))
    return jnp.where(at_goal, x.current, best)


def ndtw_target(x: TargetInputs) -> jax.Array:
    num_slots = x.route_viewpoints.shape[0]

    def hop(j, rows):  # every slot's row extended by its route's hop j (where it has one)
        real = x.route_mask[:, j]
        extended = jax.vmap(lambda row, vp: dtw_extend(row, x.distances[vp, x.path], x.path_mask))(
            rows, x.route_viewpoints[:, j])
        return jax.tree.map(lambda a, b: jnp.where(real[:, None], a, b), extended, rows)

    rows = jax.tree.map(lambda a: jnp.broadcast_to(a, (num_slots,) + a.shape), x.dtw_row)
    # A route's hops are a prefix of its H entries, so the loop stops after the longest route
    # (a while loop: early decisions, whose routes are short, do not pay for H hops).
    longest = jnp.max(jnp.sum(x.route_mask.astype(jnp.int32), axis=1))
    rows = jax.lax.fori_loop(0, longest, hop, rows)
    scores = jax.vmap(lambda row: ndtw_from_row(row, x.path_mask))(rows)  # [N]; the current node: no hops
    # Ties (common off the reference) go to the shorter route; 1e-4 / metre is far below any
    # nDTW difference that a real hop makes.
    return _pick(scores - 1e-4 * x.route_distance, x.action_mask, x.current)


def target(rule: Supervision, x: TargetInputs) -> jax.Array:
    """[] int32 target slot under `rule` (static)."""
    fn = {
        Supervision.GRAPH_NDTW: ndtw_target,
        Supervision.GRAPH_FURTHEST: furthest_target,
        Supervision.SHORTEST: shortest_target,
    }[rule]
    return jax.lax.stop_gradient(fn(x))
