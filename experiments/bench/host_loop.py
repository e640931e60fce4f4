"""The host-loop EGP rollout: the original code's structure, the baseline `make bench` compares with.

The original PyTorch agent keeps each episode's graph in Python on the host and calls the network
once per step on the padded batch. This module does the same with the same model (the Flax
`Agent` and its parameters) and the same math as `egp_jax.agent.rollout.rollout`, so its outputs can be
compared entry by entry:

* graph bookkeeping on the host, one Python object per episode: NumPy arrays at the rollout's
  capacity (N node slots, E edge slots, filled in the same slot order as `egp_jax.planning.graph`), a
  viewpoint -> slot dict, an adjacency dict of known edges for the routes;
* routes by Dijkstra from the current node over the known graph (frontier nodes are endpoints
  only, as in `egp_jax.planning.graph`), instead of the jitted rollout's incrementally updated all-pairs
  tables;
* the simulator's observations as vectorised NumPy gathers over the batch (the panorama mean
  of every viewpoint precomputed once);
* the network jitted (and vmapped over the batch) once per call: per decision, one call for the
  decoder step and the node embeddings, one for the planner, and one decoder call per round of
  route updates along graph jumps (only as many rounds as the longest jump of the batch needs);
* supervision targets in NumPy, vectorised over the valid actions.

What the host loop does not compute, because no output depends on it: decisions of episodes that
already ended, and decoder updates along the last decision's jump. It stops as soon as every
episode has ended. Ties (equal-length routes, equal logits) may break differently from the jitted
rollout; on real graphs they do not occur in practice, and the test uses a world without them.

What it implements is the greedy (`Mode.ARGMAX`) rollout of the EGP policy (`PolicyKind.EGP`);
`HostLoopRollout` refuses, with a ValueError naming the setting, a configuration whose jitted
rollout would compute something it does not: a local-policy agent, actions restricted by
`max_jump_hops` (below the route length), and the top-K ranker's records (`ranker_loss`, or its
automatic default where `top_k` is below the world's degree). Every `execution` setting is
accepted, since none changes a greedy output (`capacity_chunks` and `compaction` group and
compact sampled rollouts only). Nothing here is jittable.
"""
from __future__ import annotations

import dataclasses
import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np

from egp_jax.agent.networks import Agent, DecoderState, Params, PolicyKind
from egp_jax.agent.rollout import RolloutConfig, RolloutOutput
from egp_jax.agent.supervision import SUCCESS_DISTANCE, Supervision
from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.simulator import ANGLE_FEATURE_SIZE
from egp_jax.env.trajectory import Trajectory
from egp_jax.env.world import SimParams
from egp_jax.planning import graph as graph_lib
from egp_jax.planning.graph import EdgeType, PlannerGraph
from egp_jax.planning.masking import LARGE_NEGATIVE

_BIG = np.float32(1.0e9)  # DTW "infinity", as egp_jax.agent.supervision
_VIEW_STEP = np.float32(math.radians(30.0))
_TWO_PI = np.float32(2.0 * np.pi)
_ANGLE_TILE = ANGLE_FEATURE_SIZE // 4


@dataclasses.dataclass(frozen=True)
class HostWorld:
    """The simulator's tables as NumPy arrays (float32, as SimParams). Not jittable."""

    positions: np.ndarray  # [S, V, 3] float32
    neighbors: np.ndarray  # [S, V, D] int32
    neighbor_mask: np.ndarray  # [S, V, D] bool
    distances: np.ndarray  # [S, V, V] float32
    feature_rows: np.ndarray  # [S, V] int32
    features: np.ndarray  # [R, 36, F] float32
    panorama: np.ndarray  # [R, F] float32 mean over the 36 views

    @classmethod
    def from_sim_params(cls, sim_params: SimParams) -> "HostWorld":
        features = np.asarray(sim_params.features)
        return cls(
            positions=np.asarray(sim_params.positions),
            neighbors=np.asarray(sim_params.neighbors),
            neighbor_mask=np.asarray(sim_params.neighbor_mask),
            distances=np.asarray(sim_params.distances),
            feature_rows=np.asarray(sim_params.feature_rows),
            features=features,
            panorama=features.mean(axis=1, dtype=np.float32),
        )

    @property
    def feature_size(self) -> int:
        return int(self.features.shape[-1])


def angle_features(heading: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """[..., 128] sin/cos of heading and elevation, each tiled 32 times (egp_jax.env.simulator)."""
    parts = [np.sin(heading), np.cos(heading), np.sin(elevation), np.cos(elevation)]
    return np.concatenate([np.repeat(p[..., None], _ANGLE_TILE, axis=-1) for p in parts], axis=-1).astype(np.float32)


def _heading_to(world: HostWorld, scan: np.ndarray, src: np.ndarray, dst: np.ndarray):
    """Absolute (heading, elevation, distance) of src -> dst; scan and src broadcast to dst."""
    scan = np.broadcast_to(scan, dst.shape)
    delta = world.positions[scan, dst] - world.positions[scan, np.broadcast_to(src, dst.shape)]
    horizontal = np.hypot(delta[..., 0], delta[..., 1])
    heading = np.mod(np.arctan2(delta[..., 0], delta[..., 1]), _TWO_PI)
    elevation = np.arctan2(delta[..., 2], horizontal)
    return heading, elevation, np.linalg.norm(delta, axis=-1)


def _view_index(heading: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    h = np.mod(np.round(heading / _VIEW_STEP).astype(np.int32), 12)
    e = np.clip(np.round(elevation / _VIEW_STEP).astype(np.int32) + 1, 0, 2)
    return 12 * e + h


@dataclasses.dataclass
class Observations:
    """The candidates at B agents' viewpoints (NumPy). D candidate slots, F' = F + 128."""

    candidates: np.ndarray  # [B, D] int32
    mask: np.ndarray  # [B, D] bool
    inputs: np.ndarray  # [B, D, F'] float32 view feature ++ direction feature, 0 on padding
    angles: np.ndarray  # [B, D, 128] float32
    distance: np.ndarray  # [B, D] float32
    panorama: np.ndarray  # [B, F] float32


def observe(world: HostWorld, scan: np.ndarray, viewpoint: np.ndarray, heading: np.ndarray,
            elevation: np.ndarray) -> Observations:
    """`egp_jax.env.simulator.observe` for a batch of agents ([B] arrays), vectorised."""
    cand = world.neighbors[scan, viewpoint]
    mask = world.neighbor_mask[scan, viewpoint]
    cand_heading, cand_elevation, distance = _heading_to(world, scan[:, None], viewpoint[:, None], cand)
    rows = world.feature_rows[scan, viewpoint]
    feats = world.features[rows[:, None], _view_index(cand_heading, cand_elevation)]  # [B, D, F]
    angles = angle_features(cand_heading - heading[:, None], cand_elevation - elevation[:, None])
    inputs = np.concatenate([feats, angles], axis=-1)
    inputs[~mask] = 0.0
    angles[~mask] = 0.0
    return Observations(cand, mask, inputs, angles, np.where(mask, distance, 0.0).astype(np.float32),
                        world.panorama[rows])


def _dtw_extend(rows: np.ndarray, point_to_reference: np.ndarray, path_mask: np.ndarray) -> np.ndarray:
    """`egp_jax.agent.supervision.dtw_extend` for [A, P + 1] rows and [A, P] distances (float32)."""
    c = np.where(path_mask, point_to_reference, np.float32(0.0))
    a = c + np.minimum(rows[:, 1:], rows[:, :-1])
    cum = np.cumsum(c, axis=1, dtype=np.float32)
    new = cum + np.minimum.accumulate(a - cum, axis=1)
    new = np.where(path_mask, np.minimum(new, _BIG), _BIG)
    return np.concatenate([np.full((rows.shape[0], 1), _BIG, np.float32), new], axis=1).astype(np.float32)


class _EpisodeGraph:
    """One episode's evolving graph on the host, writing into the batch's padded arrays at row b.

    Slots, edge order and edge types follow `egp_jax.planning.graph` exactly (first free slot first,
    candidates in rank order, BACKWARD twins after their edges), so the planner sees the same
    inputs as in the jitted rollout.
    """

    def __init__(self, arrays: "_GraphArrays", b: int, start_viewpoint: int):
        self.a, self.b = arrays, b
        self.slot_of = {start_viewpoint: 0}
        self.adjacency: list[dict[int, float]] = [{}]  # known undirected edges, metres
        self.pairs: set[tuple[int, int]] = set()  # (src, dst) of every edge
        self.incoming_frontier: dict[int, list[int]] = {}  # frontier slot -> FRONTIER edge indices
        self.num_nodes, self.num_edges = 1, 0
        arrays.viewpoint[b, 0] = start_viewpoint
        arrays.node_mask[b, 0] = arrays.visited[b, 0] = True
        self.current = 0

    def _add_edge(self, src: int, dst: int, kind: EdgeType, feature: np.ndarray, length: float) -> int:
        a, b, k = self.a, self.b, self.num_edges
        a.edge_src[b, k], a.edge_dst[b, k], a.edge_type[b, k] = src, dst, kind
        a.edge_feature[b, k] = feature
        a.edge_length[b, k] = length
        a.edge_mask[b, k] = True
        self.pairs.add((src, dst))
        self.num_edges += 1
        return k

    def _join(self, u: int, v: int, length: float) -> None:
        self.adjacency[u].setdefault(v, length)
        self.adjacency[v].setdefault(u, length)

    def visit(self, slot: int, embedding: np.ndarray) -> None:
        """`graph.visit`: the node takes the location embedding (on every arrival); a frontier node
        becomes visited and its FRONTIER edges become FORWARD, each with a BACKWARD twin."""
        a, b = self.a, self.b
        a.node_embedding[b, slot] = embedding
        if not a.visited[b, slot]:
            a.visited[b, slot] = True
            for k in self.incoming_frontier.pop(slot, []):
                a.edge_type[b, k] = EdgeType.FORWARD
                if self.num_edges < a.max_edges:
                    self._add_edge(slot, int(a.edge_src[b, k]), EdgeType.BACKWARD, a.edge_feature[b, k],
                                   float(a.edge_length[b, k]))
                else:
                    a.num_dropped[b] += 1
        self.current = slot

    def expand(self, obs: Observations, embeddings: np.ndarray, scores: np.ndarray, top_k: int, step: int) -> None:
        """`graph.expand` with the current node's candidates (row b of `obs`)."""
        a, b, cur = self.a, self.b, self.current
        cand, mask = obs.candidates[b], obs.mask[b]
        here = int(a.viewpoint[b, cur])
        # Rank order: higher score first, ties to the lower candidate index; the first copy of a
        # repeated viewpoint is the better-ranked one.
        order = [int(i) for i in np.argsort(-scores, kind="stable") if mask[i] and cand[i] != here]
        seen, kept = set(), []
        for i in order:
            if int(cand[i]) not in seen:
                seen.add(int(cand[i]))
                kept.append(i)
        for i in kept[:top_k]:
            vp = int(cand[i])
            slot = self.slot_of.get(vp)
            length = float(obs.distance[b, i])
            feature = obs.angles[b, i]
            if slot is None:
                need_node, need_edges = 1, 1
            elif a.visited[b, slot]:
                need_node = 0
                need_edges = 0 if ((cur, slot) in self.pairs or (slot, cur) in self.pairs) else 2
            else:
                need_node, need_edges = 0, 0 if (cur, slot) in self.pairs else 1
            if need_edges == 0:
                continue
            if need_node > a.max_nodes - self.num_nodes or need_edges > a.max_edges - self.num_edges:
                a.num_dropped[b] += need_node + need_edges
                continue
            if slot is None:
                slot = self.num_nodes
                self.num_nodes += 1
                self.slot_of[vp] = slot
                self.adjacency.append({})
                a.viewpoint[b, slot] = vp
                a.node_mask[b, slot] = True
                a.node_embedding[b, slot] = embeddings[i]
                a.step_added[b, slot] = step
                k = self._add_edge(cur, slot, EdgeType.FRONTIER, feature, length)
                self.incoming_frontier[slot] = [k]
            elif need_edges == 2:
                self._add_edge(cur, slot, EdgeType.FORWARD, feature, length)
                self._add_edge(slot, cur, EdgeType.BACKWARD, feature, length)
            else:
                k = self._add_edge(cur, slot, EdgeType.FRONTIER, feature, length)
                self.incoming_frontier[slot].append(k)
            self._join(cur, slot, length)

    def shortest_routes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Dijkstra from the current node; only visited nodes are passed through.

        Returns:
          (distance [n] float32, NO_ROUTE where unreachable; parent [n] int64, the source's own
          slot at the source and where unreachable; depth [n] int64 hops), n = real nodes.
        """
        n, source, visited = self.num_nodes, self.current, self.a.visited[self.b]
        dist = [math.inf] * n
        parent = list(range(n))
        depth = [0] * n
        dist[source] = 0.0
        heap = [(0.0, source)]
        done = [False] * n
        while heap:
            d, u = heapq.heappop(heap)
            if done[u]:
                continue
            done[u] = True
            if u != source and not visited[u]:
                continue  # a frontier node ends routes, never continues them
            for v, w in self.adjacency[u].items():
                nd = d + w
                if nd < dist[v]:
                    dist[v], parent[v], depth[v] = nd, u, depth[u] + 1
                    heapq.heappush(heap, (nd, v))
        distance = np.array(dist, np.float64)
        distance = np.where(np.isfinite(distance), distance, graph_lib.NO_ROUTE).astype(np.float32)
        return distance, np.array(parent, np.int64), np.array(depth, np.int64)


@dataclasses.dataclass
class _GraphArrays:
    """The batch's padded graph arrays (NumPy), the planner's inputs. B episodes, N, E slots."""

    viewpoint: np.ndarray  # [B, N] int32
    node_mask: np.ndarray  # [B, N] bool
    visited: np.ndarray  # [B, N] bool
    node_embedding: np.ndarray  # [B, N, Dn] float32
    step_added: np.ndarray  # [B, N] int32
    edge_src: np.ndarray  # [B, E] int32
    edge_dst: np.ndarray  # [B, E] int32
    edge_type: np.ndarray  # [B, E] int32
    edge_feature: np.ndarray  # [B, E, De] float32
    edge_length: np.ndarray  # [B, E] float32
    edge_mask: np.ndarray  # [B, E] bool
    num_dropped: np.ndarray  # [B] int32

    @classmethod
    def zeros(cls, b: int, n: int, e: int, node_dim: int, edge_dim: int) -> "_GraphArrays":
        return cls(
            viewpoint=np.zeros((b, n), np.int32), node_mask=np.zeros((b, n), bool), visited=np.zeros((b, n), bool),
            node_embedding=np.zeros((b, n, node_dim), np.float32), step_added=np.zeros((b, n), np.int32),
            edge_src=np.zeros((b, e), np.int32), edge_dst=np.zeros((b, e), np.int32),
            edge_type=np.zeros((b, e), np.int32), edge_feature=np.zeros((b, e, edge_dim), np.float32),
            edge_length=np.zeros((b, e), np.float32), edge_mask=np.zeros((b, e), bool),
            num_dropped=np.zeros((b,), np.int32),
        )

    @property
    def max_nodes(self) -> int:
        return int(self.viewpoint.shape[1])

    @property
    def max_edges(self) -> int:
        return int(self.edge_src.shape[1])


class HostNetwork:
    """The agent's network as the jitted, batch-vmapped functions the host loop calls.

    Each function compiles once per batch size (jit's shape cache).
    """

    def __init__(self, agent: Agent):
        self.agent = agent

        def decode_one(params, h, c, prev_action, text, token_mask, cand_inputs, cand_mask):
            state = DecoderState(h=h, c=c, prev_action=prev_action)
            return agent.apply({"params": params}, state, text, token_mask, cand_inputs, cand_mask,
                               method=Agent.decode)

        def encode(params, tokens, token_mask):
            return jax.vmap(lambda t, m: agent.apply({"params": params}, t, m, method=Agent.encode))(tokens, token_mask)

        def decide(params, text, token_mask, h, c, prev_action, cand_inputs, cand_mask, panorama):
            def one(h, c, prev, text, token_mask, cand_inputs, cand_mask, panorama):
                state, out = decode_one(params, h, c, prev, text, token_mask, cand_inputs, cand_mask)
                location_inputs = jnp.concatenate([panorama, out.visual_context, out.h])
                loc, cand = agent.apply({"params": params}, location_inputs, cand_inputs, method=Agent.embed_nodes)
                return state.h, state.c, out.text_context, out.local_logits, loc, cand

            return jax.vmap(one)(h, c, prev_action, text, token_mask, cand_inputs, cand_mask, panorama)

        def update(params, text, token_mask, h, c, prev_action, cand_inputs, cand_mask, use):
            def one(h, c, prev, text, token_mask, cand_inputs, cand_mask, use):
                state, _ = decode_one(params, h, c, prev, text, token_mask, cand_inputs, cand_mask)
                return jnp.where(use, state.h, h), jnp.where(use, state.c, c)

            return jax.vmap(one)(h, c, prev_action, text, token_mask, cand_inputs, cand_mask, use)

        def plan(params, node_mask, visited, node_embedding, edge_src, edge_dst, edge_type, edge_feature,
                 edge_mask, current, h, text_context):
            n = node_mask.shape[-1]

            def one(node_mask, visited, node_embedding, edge_src, edge_dst, edge_type, edge_feature, edge_mask,
                    current, h, text_context):
                zeros_n = jnp.zeros((n,), jnp.int32)
                graph = PlannerGraph(
                    viewpoint=zeros_n, node_mask=node_mask, visited=visited, node_embedding=node_embedding,
                    step_added=zeros_n, edge_src=edge_src, edge_dst=edge_dst, edge_type=edge_type,
                    edge_feature=edge_feature, edge_length=jnp.zeros(edge_src.shape, jnp.float32),
                    edge_mask=edge_mask,
                    # The planner ignores the route tables; they are never built on the host.
                    route_distance=jnp.zeros((n, n), jnp.float32), route_next=jnp.zeros((n, n), jnp.int32),
                    current=current, overflow=jnp.zeros((), bool), num_dropped=jnp.zeros((), jnp.int32),
                )
                out = agent.apply({"params": params}, graph, jnp.concatenate([h, text_context]), method=Agent.plan)
                return jnp.where(out.action_mask, out.logits, LARGE_NEGATIVE)

            return jax.vmap(one)(node_mask, visited, node_embedding, edge_src, edge_dst, edge_type, edge_feature,
                                 edge_mask, current, h, text_context)

        self.encode = jax.jit(encode)
        self.decide = jax.jit(decide)
        self.update = jax.jit(update)
        self.plan = jax.jit(plan)


def _numpy_batch(batch: EpisodeBatch) -> EpisodeBatch:
    return jax.tree.map(np.asarray, batch)


def unsupported(agent: Agent, config: RolloutConfig, max_degree: int) -> str | None:
    """Why the host loop cannot roll out `agent` with `config` in a world of degree `max_degree`
    as the jitted greedy rollout does (the setting named), or None where it can."""
    if agent.config.policy is not PolicyKind.EGP:
        return f"implements the EGP policy only, got agent.policy={agent.config.policy}"
    if config.max_jump_hops is not None and config.max_jump_hops < config.route_hops:
        return (f"rollout.max_jump_hops={config.max_jump_hops} (actions restricted to nodes that few hops "
                "away) is not implemented; leave it None")
    weight = config.ranker_weight(agent.config.policy, max_degree)
    if weight > 0.0:
        setting = f"{config.ranker_loss}" if config.ranker_loss is not None else "None (automatic)"
        return (f"rollout.ranker_loss={setting} records the top-K ranker's scores and targets at every "
                f"decision (weight {weight:g}; top_k={config.top_k}, the world's degree {max_degree}), which the "
                "host loop does not compute; set rollout.ranker_loss=0.0 (the greedy rollout's other outputs "
                "do not depend on it)")
    return None


class HostLoopRollout:
    """The host-loop rollout of the EGP agent in `Mode.ARGMAX` (see the module docstring).

    Args:
      agent: the Flax agent (`PolicyKind.EGP`).
      config: the rollout's sizes, supervision rule and route-update setting (as the jitted one).
      sim_params: the world tables (read into NumPy once).

    Raises:
      ValueError: what the host loop does not implement (`unsupported`).
    """

    def __init__(self, agent: Agent, config: RolloutConfig, sim_params: SimParams):
        problem = unsupported(agent, config, sim_params.max_degree)
        if problem is not None:
            raise ValueError(f"experiments/bench/host_loop.py: {problem}")
        self.agent, self.config = agent, config
        self.world = HostWorld.from_sim_params(sim_params)
        self.network = HostNetwork(agent)

    def __call__(self, params: Params, batch: EpisodeBatch, targets: bool = True) -> RolloutOutput:
        """Rolls out a batch greedily; returns NumPy arrays in the jitted rollout's output type.

        Entries of decisions after an episode ended are LARGE_NEGATIVE logits, False masks and zeros (the
        jitted rollout computes them on the frozen state; compare where `active`).

        Args:
          params: the agent's parameters.
          batch: an EpisodeBatch with a leading [B] axis.
          targets: compute the supervision targets (the jitted rollout always does); False
            leaves them 0.
        """
        cfg, world, net = self.config, self.world, self.network
        ep = _numpy_batch(batch)
        bsz = int(ep.scan.shape[0])
        t_max, hops_max = cfg.max_decisions, cfg.route_hops
        n, e = cfg.capacity(world.neighbors.shape[2])
        h_max = cfg.max_trajectory_len
        feat_in = world.feature_size + ANGLE_FEATURE_SIZE

        text, h, c = net.encode(params, ep.tokens, ep.token_mask)
        prev_action = np.zeros((bsz, feat_in), np.float32)
        arrays = _GraphArrays.zeros(bsz, n, e, self.agent.config.node_dim, ANGLE_FEATURE_SIZE)
        graphs = [_EpisodeGraph(arrays, b, int(ep.start[b])) for b in range(bsz)]
        scan = ep.scan.astype(np.int64)
        viewpoint = ep.start.astype(np.int64)
        heading = np.mod(ep.heading.astype(np.float32), _TWO_PI)
        elevation = np.zeros((bsz,), np.float32)
        ended = np.zeros((bsz,), bool)
        num_invalid = np.zeros((bsz,), np.int32)
        stopped = np.zeros((bsz,), bool)
        traj = [[(int(viewpoint[b]), float(heading[b]), 0.0)] for b in range(bsz)]
        dtw = np.full((bsz, ep.path.shape[1] + 1), _BIG, np.float32)
        dtw[:, 0] = 0.0
        for b in range(bsz):
            dtw[b : b + 1] = _dtw_extend(dtw[b : b + 1], world.distances[scan[b], viewpoint[b], ep.path[b]][None],
                                         ep.path_mask[b][None])

        out_logits = np.full((bsz, t_max, n), LARGE_NEGATIVE, np.float32)
        out_mask = np.zeros((bsz, t_max, n), bool)
        out = {k: np.zeros((bsz, t_max), np.int32) for k in ("action", "target", "num_nodes", "route_hops", "action_added")}
        out_active = np.zeros((bsz, t_max), bool)
        out_stop = np.zeros((bsz, t_max), bool)

        for step in range(t_max):
            if ended.all():
                break
            live = np.flatnonzero(~ended)
            out_active[live, step] = True
            obs = observe(world, scan, viewpoint, heading, elevation)
            h, c, text_context, local_logits, loc, cand = net.decide(
                params, text, ep.token_mask, h, c, prev_action, obs.inputs, obs.mask, obs.panorama)
            local_logits, loc, cand = np.asarray(local_logits), np.asarray(loc), np.asarray(cand)
            for b in live:
                g = graphs[b]
                g.visit(g.slot_of[int(viewpoint[b])], loc[b])
                g.expand(obs, cand[b], local_logits[b], cfg.top_k, step)
            current = np.array([g.current for g in graphs], np.int32)
            frontier = arrays.node_mask & ~arrays.visited
            action_mask = frontier.copy()
            action_mask[np.arange(bsz), current] = True
            logits = np.asarray(net.plan(
                params, arrays.node_mask, arrays.visited, arrays.node_embedding, arrays.edge_src, arrays.edge_dst,
                arrays.edge_type, arrays.edge_feature, arrays.edge_mask, current, h, text_context))

            walks: dict[int, list[tuple[np.ndarray, tuple[int, np.float32]]]] = {}
            for b in live:
                g = graphs[b]
                out_logits[b, step], out_mask[b, step] = logits[b], action_mask[b]
                out["num_nodes"][b, step] = g.num_nodes
                action = int(np.argmax(logits[b]))
                out["action"][b, step] = action
                out["action_added"][b, step] = arrays.step_added[b, action]
                distance, parent, depth = g.shortest_routes()
                if targets:
                    out["target"][b, step] = self._target(ep, b, g, action_mask[b], distance, parent, depth, dtw[b])
                if action == g.current:
                    out_stop[b, step] = stopped[b] = ended[b] = True
                    continue
                route = _route(parent, depth, action)[:hops_max]
                out["route_hops"][b, step] = len(route)
                walks[b] = self._walk(ep, b, g, route, scan, viewpoint, heading, elevation, traj, dtw,
                                      prev_action, num_invalid)
            if step == t_max - 1:
                break  # the decoder updates of the last jump change no output
            h, c = self._route_updates(params, ep, text, h, c, walks)

        trajectory = _trajectory_arrays(traj, h_max)
        return RolloutOutput(
            trajectory=trajectory, logits=out_logits, action_mask=out_mask, action=out["action"],
            target=out["target"], active=out_active, stop=out_stop, num_nodes=out["num_nodes"],
            route_hops=out["route_hops"], action_added=out["action_added"], graph_overflow=arrays.num_dropped > 0, num_dropped=arrays.num_dropped.copy(),
            stopped=stopped, num_invalid_steps=num_invalid,
        )

    def _walk(self, ep, b, g, route, scan, viewpoint, heading, elevation, traj, dtw, prev_action, num_invalid):
        """Walks episode b along `route` (node slots), hop by hop, updating its state in place.

        Each hop's action feature is the target's candidate input seen from the node it leaves;
        it becomes the decoder's previous action. Returns, for the intermediate hops whose
        observations update the decoder (the last `num_route_updates`), (action feature,
        (viewpoint, heading) arrived at).
        """
        world = self.world
        hops = []
        for slot in route:
            here, target = int(viewpoint[b]), int(g.a.viewpoint[g.b, slot])
            row = world.neighbors[scan[b], here]
            k = np.flatnonzero(world.neighbor_mask[scan[b], here] & (row == target))
            if len(k) == 0:
                num_invalid[b] += 1
                continue
            hd, el, _ = _heading_to(world, scan[b], np.int64(here), np.array(target))
            view = world.features[world.feature_rows[scan[b], here], _view_index(hd, el)]
            angle = angle_features(hd - heading[b], el - elevation[b])
            feature = np.concatenate([view, angle]).astype(np.float32)
            viewpoint[b], heading[b], elevation[b] = target, hd, 0.0
            traj[b].append((target, float(hd), 0.0))
            dtw[b : b + 1] = _dtw_extend(dtw[b : b + 1], world.distances[scan[b], target, ep.path[b]][None],
                                         ep.path_mask[b][None])
            prev_action[b] = feature
            hops.append((feature, (target, np.float32(hd))))
        # Intermediate hops are all but the last; only the last `num_route_updates` of them count.
        intermediate = hops[:-1]
        keep = self.config.num_route_updates
        return intermediate[len(intermediate) - keep:] if keep else []

    def _route_updates(self, params, ep, text, h, c, walks):
        """Decoder steps along the jumps, batched: round u updates every episode with a u-th hop."""
        rounds = max((len(w) for w in walks.values()), default=0)
        if rounds == 0:
            return h, c
        world = self.world
        bsz = ep.scan.shape[0]
        feat_in = world.feature_size + ANGLE_FEATURE_SIZE
        for u in range(rounds):
            use = np.zeros((bsz,), bool)
            prev = np.zeros((bsz, feat_in), np.float32)
            vp = np.zeros((bsz,), np.int64)
            hd = np.zeros((bsz,), np.float32)
            for b, hops in walks.items():
                if u < len(hops):
                    use[b] = True
                    prev[b] = hops[u][0]
                    vp[b], hd[b] = hops[u][1]
            obs = observe(world, ep.scan.astype(np.int64), vp, hd, np.zeros((bsz,), np.float32))
            h, c = self.network.update(params, text, ep.token_mask, h, c, prev, obs.inputs, obs.mask, use)
        return h, c

    def _target(self, ep, b, g, action_mask, distance, parent, depth, dtw_row) -> int:
        """The supervision slot (egp_jax.agent.supervision) from the host routes."""
        if not ep.has_reference[b]:
            return g.current
        rule = self.config.supervision
        n = g.num_nodes
        mask = action_mask[:n]
        vps = g.a.viewpoint[g.b, :n].astype(np.int64)
        dist = self.world.distances[ep.scan[b]]
        path, path_mask = ep.path[b], ep.path_mask[b]

        def pick(score, valid, fallback):
            if not valid.any():
                return fallback
            return int(np.argmax(np.where(valid, score, -np.inf)))

        def shortest():
            if vps[g.current] == ep.goal[b]:
                return g.current
            moves = mask & (np.arange(n) != g.current)
            return pick(-(distance + dist[vps, ep.goal[b]]), moves, g.current)

        if rule is Supervision.SHORTEST:
            return shortest()
        if rule is Supervision.GRAPH_FURTHEST:
            on_path = (vps[:, None] == path[None, :]) & path_mask[None, :]
            index = np.max(np.where(on_path, np.arange(path.shape[0])[None, :], -1), axis=1)
            if index[g.current] == int(path_mask.sum()) - 1:
                return g.current
            candidates = mask & (index > index[g.current])
            if not candidates.any():
                return shortest()
            return pick(index.astype(np.float32) - np.float32(1e-3) * distance, candidates, g.current)
        actions = np.flatnonzero(mask)
        routes = _routes(parent, depth, actions)  # [A, R] slots in walking order
        hops = np.minimum(depth[actions], self.config.route_hops)
        rows = np.repeat(dtw_row[None], len(actions), axis=0)
        path_mask_a = np.broadcast_to(path_mask, (len(actions), path.shape[0]))
        for k in range(int(hops.max(initial=0))):
            extended = _dtw_extend(rows, dist[vps[routes[:, k]]][:, path], path_mask_a)
            rows = np.where((k < hops)[:, None], extended, rows)
        length = max(int(path_mask.sum()), 1)
        ndtw = np.exp(-rows[:, length] / np.float32(SUCCESS_DISTANCE * length)).astype(np.float32)
        score = ndtw - np.float32(1e-4) * distance[actions]
        return int(actions[int(np.argmax(score))]) if len(actions) else g.current


def _route(parent: np.ndarray, depth: np.ndarray, target: int) -> list[int]:
    """The slots after the source on the tree route to `target`, in walking order."""
    route = []
    at = target
    for _ in range(int(depth[target])):
        route.append(at)
        at = int(parent[at])
    return route[::-1]


def _routes(parent: np.ndarray, depth: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """[A, R] the tree routes to `targets` in walking order (R = max depth; padded with the target)."""
    r = max(int(depth[targets].max(initial=0)), 1)
    ancestors = np.empty((len(targets), r), np.int64)  # ancestors[:, j]: the j-th ancestor
    at = targets.astype(np.int64)
    for j in range(r):
        ancestors[:, j] = at
        at = parent[at]
    # Hop k (0-based) of a route of depth m is its (m - 1 - k)-th ancestor.
    k = np.arange(r)[None, :]
    index = np.clip(depth[targets][:, None] - 1 - k, 0, r - 1)
    return np.take_along_axis(ancestors, index, axis=1)


def _trajectory_arrays(traj: list[list[tuple[int, float, float]]], max_len: int) -> Trajectory:
    """Padded [B, H] trajectories; entries past H are cut and flagged in `overflow`."""
    bsz = len(traj)
    viewpoint = np.zeros((bsz, max_len), np.int32)
    heading = np.zeros((bsz, max_len), np.float32)
    elevation = np.zeros((bsz, max_len), np.float32)
    mask = np.zeros((bsz, max_len), bool)
    for b, entries in enumerate(traj):
        m = min(len(entries), max_len)
        for j in range(m):
            viewpoint[b, j], heading[b, j], elevation[b, j] = entries[j]
        mask[b, :m] = True
    return Trajectory(viewpoint=viewpoint, heading=heading, elevation=elevation, mask=mask,
                      overflow=np.array([len(entries) > max_len for entries in traj]))


__all__ = ["HostLoopRollout", "HostNetwork", "HostWorld", "Observations", "angle_features", "observe", "unsupported"]
