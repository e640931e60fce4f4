"""The EGP (and local-agent) rollout: one jitted `lax.scan` over decisions per episode.

Per decision (`decision_step`, a named top-level function):

1. observe the current viewpoint; one decoder step gives h_t, the attended instruction and the
   local logits over the candidates;
2. the current node is visited (its embedding becomes the location embedding) and the graph is
   expanded with the top-K candidates by local confidence (`egp_jax.graph`);
3. the policy scores the valid actions: the planner over the graph for `PolicyKind.EGP`
   (frontier nodes, and the current node meaning STOP), or the local logits for
   `PolicyKind.LOCAL` (the current viewpoint's candidates, and STOP);
4. the supervision target is computed (`egp_jax.supervision`), an action is sampled (training,
   student forcing) or taken greedily (evaluation);
5. a graph jump walks the shortest known route to the chosen node (`walk_route`): every hop is
   a simulator step, is recorded in the trajectory and, unless it is the last hop or the config
   turns it off, updates the decoder's hidden state with that hop's observation.

A finished episode is a no-op. Nothing inside touches Python objects; viewpoint names are
mapped back only when trajectories are written out (`egp_jax.trajectory.to_submission`).

Entry points: `rollout` (a batch, vmapped; sampled for training or greedy) and `rollout_stream`
(greedy, continuous batching: a batch of episodes through fewer slots, as evaluation runs it).
"""
from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from egp_jax import graph as graph_lib
from egp_jax import simulator, supervision
from egp_jax import trajectory as trajectory_lib
from egp_jax.agent import Agent, AgentConfig, DecoderOutput, DecoderState, PolicyKind
from egp_jax.episodes import EpisodeBatch
from egp_jax.graph import PlannerGraph
from egp_jax.masking import LARGE_NEGATIVE, masked_log_softmax
from egp_jax.simulator import Observation, SimState
from egp_jax.supervision import DtwRow, Supervision, TargetInputs
from egp_jax.trajectory import Trajectory
from egp_jax.world import SimParams

Params = Any


class Mode(enum.Enum):
    SAMPLE = "sample"  # student forcing: sample from the policy
    ARGMAX = "argmax"  # evaluation: the most likely action


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static sizes and switches of a rollout.

    `max_nodes`/`max_edges` default to `graph.default_capacity(max_decisions, D, top_k)` for
    the world's largest degree D (`capacity`), which no episode can overflow; `max_route_hops`
    bounds a graph jump's hops (a route runs through visited nodes only, so `max_decisions + 1` hops always suffice: intermediates are distinct
    visited nodes). Along a jump the decoder is updated on every intermediate hop
    (`update_along_route`, as the paper) or, with `max_route_updates = u`, on the last u of them:
    a speed knob, since under vmap each possible update is computed for every episode.

    `early_exit` skips work no episode of the batch needs, with the same outputs. Greedy
    (`Mode.ARGMAX`) rollouts run the decisions and each jump's decoder updates as
    `lax.while_loop`s that stop once no episode needs another one. Sampled (training) rollouts
    must scan their decisions (reverse mode needs a fixed trip count) but run each decision's
    route updates in batch-level rounds, only as many as the batch needs, with a hand-written
    VJP (`_batch_route_updates`). Off, every slot is scanned.

    `capacity_chunks` > 1 scans a sampled rollout's decisions in that many groups, each with the
    graph in only as many slots as it can fill by then (`decision_chunks`): the early decisions'
    planner, routes and supervision run on a fraction of the slots. The outputs are padded back
    to `capacity` and equal the single-group rollout's (tested); each group compiles its own
    decision body.

    `remat_decisions` rematerialises each sampled decision in the backward pass
    (`jax.checkpoint`): reverse mode then keeps a decision's inputs only, not its intermediates,
    and recomputes it, trading step time for memory where memory bounds the batch (a GPU);
    experiments/bench/README.md has the measured trade.
    """

    max_decisions: int = 10
    top_k: int = 16
    max_nodes: int | None = None
    max_edges: int | None = None
    max_route_hops: int | None = None
    update_along_route: bool = True
    max_route_updates: int | None = None
    supervision: Supervision = Supervision.GRAPH_NDTW
    early_exit: bool = True
    remat_decisions: bool = False
    capacity_chunks: int = 1

    def decision_chunks(self, max_degree: int) -> list[tuple[int, int, int, int]]:
        """The sampled rollout's decisions in `capacity_chunks` groups, each scanned with the
        graph in as many slots as it can fill by the group's last decision
        (`graph.capacity_at`): `[(first, end, max_nodes, max_edges)]`, earlier groups longer.
        One group is the whole rollout at `capacity`."""
        full = self.capacity(max_degree)
        count = max(1, min(self.capacity_chunks, self.max_decisions))
        if count == 1:
            return [(0, self.max_decisions, *full)]
        sizes = [self.max_decisions // count + (i < self.max_decisions % count) for i in range(count)]
        out, first = [], 0
        for size in sizes:
            end = first + size
            nodes, edges = graph_lib.capacity_at(end - 1, max_degree, self.top_k)
            out.append((first, end, min(nodes, full[0]), min(edges, full[1])))
            first = end
        return out

    def capacity(self, max_degree: int) -> tuple[int, int]:
        """(max_nodes, max_edges) of the agent's graph in a world of largest degree
        `max_degree` (`SimParams.max_degree`: 13 on R2R, giving 134 and 266 at 10 decisions)."""
        nodes, edges = graph_lib.default_capacity(self.max_decisions, max_degree, self.top_k)
        return (self.max_nodes or nodes, self.max_edges or edges)

    @property
    def route_hops(self) -> int:
        return self.max_route_hops or self.max_decisions + 1

    @property
    def num_route_updates(self) -> int:
        """Decoder updates per graph jump: every intermediate hop, unless capped or turned off."""
        if not self.update_along_route:
            return 0
        full = self.route_hops - 1
        return full if self.max_route_updates is None else min(self.max_route_updates, full)

    @property
    def max_trajectory_len(self) -> int:
        return 1 + self.max_decisions * self.route_hops


@struct.dataclass
class DecisionRecord:
    """What one decision emits (unbatched); stacked over decisions by the scan."""

    logits: jax.Array  # [N] float32, LARGE_NEGATIVE on invalid actions
    action_mask: jax.Array  # [N] bool
    action: jax.Array  # [] int32 chosen slot
    target: jax.Array  # [] int32 supervision slot
    active: jax.Array  # [] bool the episode was still running (the loss counts it)
    stop: jax.Array  # [] bool the action was STOP
    num_nodes: jax.Array  # [] int32 graph nodes after expansion
    route_hops: jax.Array  # [] int32 hops walked for this action
    action_added: jax.Array  # [] int32 decision at which the chosen node entered the graph (earlier: a backtrack)


class EpisodeCarry(NamedTuple):
    """The scan carry of one episode."""

    sim_state: SimState
    decoder: DecoderState
    graph: PlannerGraph
    trajectory: Trajectory
    dtw_row: DtwRow
    key: jax.Array


@struct.dataclass
class RolloutOutput:
    """A batch of rollouts. B episodes, T decisions, N node slots, H trajectory entries."""

    trajectory: Trajectory  # fields [B, H]
    logits: jax.Array  # [B, T, N] float32
    action_mask: jax.Array  # [B, T, N] bool
    action: jax.Array  # [B, T] int32
    target: jax.Array  # [B, T] int32
    active: jax.Array  # [B, T] bool
    stop: jax.Array  # [B, T] bool
    num_nodes: jax.Array  # [B, T] int32
    route_hops: jax.Array  # [B, T] int32
    action_added: jax.Array  # [B, T] int32 decision at which the chosen node entered the graph
    graph_overflow: jax.Array  # [B] bool
    num_dropped: jax.Array  # [B] int32 graph nodes/edges that did not fit
    stopped: jax.Array  # [B] bool ended by STOP (not by running out of decisions)
    num_invalid_steps: jax.Array  # [B] int32 simulator steps refused (must be 0)


class _Context(NamedTuple):
    """Per-episode constants closed over by the scanned bodies."""

    agent: Agent
    params: Params
    config: RolloutConfig
    sim_params: SimParams
    episode: EpisodeBatch
    text: jax.Array  # [L, H] instruction encoding
    mode: Mode


def candidate_inputs(obs: Observation) -> jax.Array:
    """[D, F + 128] view feature ++ direction feature of each candidate."""
    return jnp.concatenate([obs.candidate_features, obs.candidate_angles], axis=-1)


def _select(pred: jax.Array, on_true, on_false):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def _decoder_step(agent: Agent, params: Params, text: jax.Array, token_mask: jax.Array,
                  state: DecoderState, obs: Observation) -> tuple[DecoderState, DecoderOutput]:
    return agent.apply(
        {"params": params}, state, text, token_mask, candidate_inputs(obs), obs.candidate_mask, method=Agent.decode,
    )


def _decode(ctx: _Context, state: DecoderState, obs: Observation) -> tuple[DecoderState, DecoderOutput]:
    return _decoder_step(ctx.agent, ctx.params, ctx.text, ctx.episode.token_mask, state, obs)


def _encode_batch(agent: Agent, params: Params, batch: EpisodeBatch) -> tuple[jax.Array, jax.Array, jax.Array]:
    """[B] instruction encodings: per-token contexts and the decoder's initial h, c."""
    return jax.vmap(
        lambda tokens, mask: agent.apply({"params": params}, tokens, mask, method=Agent.encode)
    )(batch.tokens, batch.token_mask)


def _node_embeddings(ctx: _Context, obs: Observation, out: DecoderOutput):
    panorama = jnp.mean(obs.view_features, axis=0)  # [F]
    location_inputs = jnp.concatenate([panorama, out.visual_context, out.h])
    return ctx.agent.apply(
        {"params": ctx.params}, location_inputs, candidate_inputs(obs), method=Agent.embed_nodes
    )


class _Hop(NamedTuple):
    """What one walked hop leaves for the decoder updates."""

    state: SimState  # at the node the hop arrived at, facing along the hop
    action_feature: jax.Array  # [F + 128] the hop's candidate input at the node it left
    update: jax.Array  # [] bool an intermediate hop whose observation updates the decoder


def _walk(ctx: _Context, carry: EpisodeCarry, hops: jax.Array, hop_mask: jax.Array) -> tuple[EpisodeCarry, _Hop]:
    """The moves of `walk_route`: the carry after walking, and the decoder updates still due
    ([num_route_updates] hops; the carry's decoder already holds the last hop's feature)."""
    graph = carry.graph

    def hop(c: EpisodeCarry, inputs):
        slot, real = inputs
        obs = simulator.observe(ctx.sim_params, c.sim_state)
        target_vp = graph.viewpoint[slot]
        k = jnp.argmax(obs.candidate_mask & (obs.candidates == target_vp))
        action_feature = candidate_inputs(obs)[k]
        sim_state = simulator.step(ctx.sim_params, c.sim_state, target_vp)
        traj = trajectory_lib.append(c.trajectory, sim_state)
        dtw_row = supervision.dtw_extend(
            c.dtw_row, ctx.sim_params.distances[sim_state.scan, sim_state.viewpoint, ctx.episode.path],
            ctx.episode.path_mask,
        )
        decoder = c.decoder.replace(prev_action=action_feature)
        new = c._replace(sim_state=sim_state, decoder=decoder, trajectory=traj, dtw_row=dtw_row)
        return _select(real, new, c), (sim_state, action_feature)

    carry, (states, features) = jax.lax.scan(hop, carry, (hops, hop_mask))
    num_updates = ctx.config.num_route_updates
    # Intermediate hops are those followed by another real hop (masks are prefixes); take the
    # last `num_updates` of them, in walking order.
    num_hops = jnp.sum(hop_mask.astype(jnp.int32))
    index = jnp.maximum(num_hops - 1 - num_updates, 0) + jnp.arange(num_updates)
    use = index < num_hops - 1
    index = jnp.minimum(index, hops.shape[0] - 1)
    return carry, _Hop(jax.tree.map(lambda x: x[index], states), features[index], use)


def _update_decoder(agent: Agent, params: Params, text: jax.Array, token_mask: jax.Array,
                    sim_params: SimParams, decoder: DecoderState, hop: _Hop) -> DecoderState:
    """One decoder step on an intermediate hop's observation (a no-op unless `hop.update`)."""
    obs = simulator.observe(sim_params, hop.state)
    updated, _ = _decoder_step(agent, params, text, token_mask, decoder.replace(prev_action=hop.action_feature), obs)
    return _select(hop.update, updated, decoder)


def _update_along_route(ctx: _Context, decoder: DecoderState, pending: _Hop, step: jax.Array | None) -> DecoderState:
    """The decoder updates of `walk_route` for one episode, in walking order."""
    if ctx.config.num_route_updates == 0:
        return decoder

    def update(d: DecoderState, h: _Hop):
        return _update_decoder(ctx.agent, ctx.params, ctx.text, ctx.episode.token_mask, ctx.sim_params, d, h), None

    final_action = decoder.prev_action
    if _exits_early(ctx):
        # `use` is a prefix: stop after the last needed update (under vmap, the batch's last).
        # After the last decision's jump the decoder state feeds no output: no update at all.
        last = step is not None and step == ctx.config.max_decisions - 1
        num_needed = jnp.where(last, 0, jnp.sum(pending.update.astype(jnp.int32)))

        def update_while(state):
            i, d = state
            return i + 1, update(d, jax.tree.map(lambda x: x[i], pending))[0]

        _, decoder = jax.lax.while_loop(lambda state: state[0] < num_needed, update_while, (0, decoder))
    else:
        decoder, _ = jax.lax.scan(update, decoder, pending)
    return decoder.replace(prev_action=final_action)


def walk_route(
    ctx: _Context, carry: EpisodeCarry, hops: jax.Array, hop_mask: jax.Array, step: jax.Array | None = None
) -> EpisodeCarry:
    """Walks node slots `hops` (masked) hop by hop in the simulator.

    Every hop is a simulator step and is recorded in the trajectory. Then the decoder takes one
    step on the observation of each intermediate node (all but the last hop's, whose
    observation starts the next decision), at most `config.num_route_updates` of them: the last
    ones before the target. The last hop's feature becomes the decoder's previous action.

    Moving and updating are two loops so that the (cheap) walk covers every possible hop while
    the (costly) decoder runs at most `num_route_updates` times. Under vmap every step of a scan
    is computed for every episode, whether or not its route is that long; a greedy rollout stops
    its update loop once no episode of the batch needs more (`early_exit`), and a sampled one
    runs the batch's updates round by round outside the vmap (`rollout`, `_batch_route_updates`).

    `step` (the decision's index, or None): with early exit, the last decision's jump updates
    nothing, since the decoder state after it feeds no output.
    """
    carry, pending = _walk(ctx, carry, hops, hop_mask)
    return carry._replace(decoder=_update_along_route(ctx, carry.decoder, pending, step))


def _exits_early(ctx: _Context) -> bool:
    return ctx.config.early_exit and ctx.mode is Mode.ARGMAX


def decision_step(ctx: _Context, carry: EpisodeCarry, step: jax.Array) -> tuple[EpisodeCarry, DecisionRecord]:
    """One decision of one episode (see the module docstring); a no-op once the episode ended."""
    carry, record, pending = _decide(ctx, carry, step)
    return carry._replace(decoder=_update_along_route(ctx, carry.decoder, pending, step)), record


def _decide(ctx: _Context, carry: EpisodeCarry, step: jax.Array) -> tuple[EpisodeCarry, DecisionRecord, _Hop]:
    """`decision_step` up to the jump's decoder updates, which it returns (their `update` is
    False unless the episode walked a route with intermediate hops): applying them afterwards
    to the returned carry's decoder completes the decision."""
    cfg = ctx.config
    sim_state, graph = carry.sim_state, carry.graph
    obs = simulator.observe(ctx.sim_params, sim_state)
    decoder, out = _decode(ctx, carry.decoder, obs)
    location, candidates = _node_embeddings(ctx, obs, out)

    here, _ = graph_lib.find_slot(graph, sim_state.viewpoint)
    graph = graph_lib.visit(graph, here, location)
    top_k = cfg.top_k if ctx.agent.config.policy is PolicyKind.EGP else obs.candidates.shape[0]
    graph = graph_lib.expand(
        graph, obs.candidates, obs.candidate_mask, candidates, obs.candidate_angles,
        obs.candidate_distance, out.local_logits, top_k, step,
    )
    current = graph.current
    n = graph.max_nodes
    slots = jnp.arange(n)

    if ctx.agent.config.policy is PolicyKind.EGP:
        plan = ctx.agent.apply(
            {"params": ctx.params}, graph, jnp.concatenate([out.h, out.text_context]), method=Agent.plan
        )
        action_mask = plan.action_mask
        logits = jnp.where(action_mask, plan.logits, LARGE_NEGATIVE)
    else:
        cand_slot, found = jax.vmap(lambda vp: graph_lib.find_slot(graph, vp))(obs.candidates)
        found = found & obs.candidate_mask
        at = jnp.where(found, cand_slot, n)  # unfound candidates scatter out of range: dropped
        logits = jnp.full((n,), LARGE_NEGATIVE).at[at].set(out.local_logits, mode="drop").at[current].set(out.stop_logit)
        action_mask = jnp.zeros((n,), bool).at[at].set(True, mode="drop").at[current].set(True)

    routes, route_masks = jax.vmap(lambda t: graph_lib.route(graph, current, t, cfg.route_hops))(slots)
    route_vps = graph.viewpoint[routes]
    inputs = TargetInputs(
        action_mask=action_mask, current=current, node_viewpoint=graph.viewpoint,
        route_distance=graph.route_distance[current], route_viewpoints=route_vps, route_mask=route_masks,
        distances=ctx.sim_params.distances[sim_state.scan], path=ctx.episode.path,
        path_mask=ctx.episode.path_mask, goal=ctx.episode.goal, dtw_row=carry.dtw_row,
    )
    target = jnp.where(ctx.episode.has_reference, supervision.target(cfg.supervision, inputs), current)

    key, sample_key = jax.random.split(carry.key)
    if ctx.mode is Mode.SAMPLE:
        # `jax.random.categorical` (argmax of logits + Gumbel noise) with the noise drawn for the
        # full capacity, so a graph held in fewer slots (`capacity_chunks`) samples the same.
        noise = jax.random.gumbel(sample_key, (cfg.capacity(ctx.sim_params.max_degree)[0],))[:n]
        action = jnp.argmax(jax.lax.stop_gradient(logits) + noise).astype(jnp.int32)
    else:
        action = jnp.argmax(logits).astype(jnp.int32)
    stop = action == current

    active = ~sim_state.ended
    moved = carry._replace(decoder=decoder, graph=graph, key=key)
    # A finished episode walks nothing (its result is discarded below): under vmap, its route
    # would otherwise lengthen the batch's early-exit loops. Stopping walks nothing either, so
    # only a walked jump leaves decoder updates due, and they commute with the selects below.
    walked, pending = _walk(ctx, moved, routes[action], route_masks[action] & (action != current) & active)
    stopped = moved._replace(sim_state=simulator.end(sim_state))
    new = _select(stop, stopped, walked)
    # The decision budget is spent: the episode ends where it stands.
    new = new._replace(sim_state=_select(step == cfg.max_decisions - 1, simulator.end(new.sim_state), new.sim_state))

    record = DecisionRecord(
        logits=logits, action_mask=action_mask, action=action, target=target, active=active,
        stop=stop & active, num_nodes=jnp.sum(graph.node_mask.astype(jnp.int32)),
        route_hops=jnp.where(stop | ~active, 0, jnp.sum(route_masks[action].astype(jnp.int32))),
        action_added=graph.step_added[action],
    )
    record = _select(active, record, inactive_record(carry.graph))
    return _select(active, new, carry._replace(key=key)), record, pending


def inactive_record(graph: PlannerGraph) -> DecisionRecord:
    """What a decision after the episode ended records: no valid action, nothing walked."""
    n = graph.max_nodes
    return DecisionRecord(
        logits=jnp.full((n,), LARGE_NEGATIVE), action_mask=jnp.zeros((n,), bool), action=graph.current,
        target=graph.current, active=jnp.zeros((), bool), stop=jnp.zeros((), bool),
        num_nodes=jnp.sum(graph.node_mask.astype(jnp.int32)), route_hops=jnp.zeros((), jnp.int32),
        action_added=graph.step_added[graph.current],
    )


def start_episode(
    agent: Agent, config: RolloutConfig, sim_params: SimParams, episode: EpisodeBatch,
    h0: jax.Array, c0: jax.Array, key: jax.Array, capacity: tuple[int, int] | None = None,
) -> EpisodeCarry:
    """The carry of one episode before its first decision (unbatched), given its encoding; the
    graph has `capacity` (nodes, edges) slots, by default `config.capacity`."""
    feature_size = sim_params.feature_size + simulator.ANGLE_FEATURE_SIZE
    decoder = DecoderState(h=h0, c=c0, prev_action=jnp.zeros((feature_size,), jnp.float32))
    sim_state = simulator.reset(sim_params, episode)
    max_nodes, max_edges = capacity or config.capacity(sim_params.max_degree)
    graph = graph_lib.init(
        max_nodes, max_edges, agent.config.node_dim, simulator.ANGLE_FEATURE_SIZE, sim_state.viewpoint,
        jnp.zeros((agent.config.node_dim,), jnp.float32),
    )
    dtw_row = supervision.dtw_extend(
        supervision.dtw_init(episode.path.shape[0]),
        sim_params.distances[episode.scan, episode.start, episode.path], episode.path_mask,
    )
    return EpisodeCarry(
        sim_state=sim_state, decoder=decoder, graph=graph,
        trajectory=trajectory_lib.start(sim_state, config.max_trajectory_len), dtw_row=dtw_row, key=key,
    )


def _fill_after_end(records: DecisionRecord, num_steps: jax.Array, graph: PlannerGraph) -> DecisionRecord:
    """Records [T, ...] of one episode with every decision from `num_steps` on replaced by the
    `inactive_record` of its final graph."""
    after = inactive_record(graph)
    ran = jnp.arange(records.active.shape[0]) < num_steps
    return jax.tree.map(lambda r, a: jnp.where(ran.reshape((-1,) + (1,) * a.ndim), r, a[None]), records, after)


def _remat(config: RolloutConfig, fn: Callable) -> Callable:
    """`fn` (a decision), rematerialised in reverse mode if `config.remat_decisions`."""
    return jax.checkpoint(fn) if config.remat_decisions else fn


def rollout_episode(
    agent: Agent, params: Params, config: RolloutConfig, sim_params: SimParams,
    episode: EpisodeBatch, key: jax.Array, mode: Mode,
) -> tuple[EpisodeCarry, DecisionRecord]:
    """Runs one episode (unbatched); returns the final carry and the stacked decision records."""
    text, h0, c0 = agent.apply({"params": params}, episode.tokens, episode.token_mask, method=Agent.encode)
    carry = start_episode(agent, config, sim_params, episode, h0, c0, key)
    ctx = _Context(agent, params, config, sim_params, episode, text, mode)
    if not _exits_early(ctx):
        step_fn = _remat(config, lambda c, t: decision_step(ctx, c, t))
        return jax.lax.scan(step_fn, carry, jnp.arange(config.max_decisions))

    # Decisions after the end would record `inactive_record`s of the final graph: fill the
    # buffer with those afterwards, and loop only while the episode (under vmap: any) runs.
    def body(state):
        step, c, records = state
        c, record = decision_step(ctx, c, step)
        return step + 1, c, jax.tree.map(lambda buf, r: buf.at[step].set(r), records, record)

    empty = jax.tree.map(
        lambda x: jnp.zeros((config.max_decisions, *x.shape), x.dtype), inactive_record(carry.graph)
    )
    num_steps, carry, records = jax.lax.while_loop(
        lambda state: (state[0] < config.max_decisions) & ~state[1].sim_state.ended, body, (0, carry, empty)
    )
    return carry, _fill_after_end(records, num_steps, carry.graph)


def rollout(
    agent: Agent, params: Params, config: RolloutConfig, sim_params: SimParams,
    batch: EpisodeBatch, key: jax.Array, mode: Mode,
) -> RolloutOutput:
    """Rolls out a batch of episodes (vmapped). Jittable with `agent`, `config`, `mode` static.

    A sampled rollout with `config.early_exit` scans the decisions over the batch and runs each
    decision's route updates at batch level, only as many rounds as the batch needs
    (`_batch_route_updates`); otherwise each episode is rolled out by `rollout_episode` under
    vmap. Both give the same outputs (tested), and the same gradients.

    Args:
      batch: an EpisodeBatch with a leading [B] axis.
      key: a `jax.random.key`; split per episode.
    """
    keys = jax.random.split(key, batch.scan.shape[0])
    if mode is Mode.SAMPLE and config.early_exit and config.num_route_updates > 0:
        return _rollout_batch_updates(agent, params, config, sim_params, batch, keys)
    carry, records = jax.vmap(
        lambda e, k: rollout_episode(agent, params, config, sim_params, e, k, mode)
    )(batch, keys)
    return _output(carry, records)


def _rollout_batch_updates(
    agent: Agent, params: Params, config: RolloutConfig, sim_params: SimParams,
    batch: EpisodeBatch, keys: jax.Array,
) -> RolloutOutput:
    """The sampled `rollout`, decisions scanned over the batch (a scan of vmapped decisions is
    the vmapped scan of `rollout_episode`), with the route updates taken out of the vmap."""
    text, h0, c0 = _encode_batch(agent, params, batch)
    chunks = config.decision_chunks(sim_params.max_degree)
    full_nodes, full_edges = config.capacity(sim_params.max_degree)
    carry = jax.vmap(lambda e, h, c, k: start_episode(agent, config, sim_params, e, h, c, k, chunks[0][2:]))(
        batch, h0, c0, keys)

    def decide(c, step, episode, episode_text):
        return _decide(_Context(agent, params, config, sim_params, episode, episode_text, Mode.SAMPLE), c, step)

    decide_batch = _remat(config, jax.vmap(decide, in_axes=(0, None, 0, 0)))

    def step_fn(carry: EpisodeCarry, step: jax.Array):
        carry, record, pending = decide_batch(carry, step, batch, text)
        # After the last decision the decoder state feeds no output: no updates.
        pending = pending._replace(update=pending.update & (step < config.max_decisions - 1))
        decoder = _batch_route_updates(agent, params, text, batch.token_mask, sim_params, carry.decoder, pending)
        return carry._replace(decoder=decoder), record

    def widen(carry: EpisodeCarry, nodes: int, edges: int) -> EpisodeCarry:
        return carry._replace(graph=jax.vmap(lambda g: graph_lib.pad(g, nodes, edges))(carry.graph))

    parts = []
    for first, end, nodes, edges in chunks:
        carry, records = jax.lax.scan(step_fn, widen(carry, nodes, edges), jnp.arange(first, end))
        parts.append(_pad_records(records, full_nodes))
    records = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    carry = widen(carry, full_nodes, full_edges)
    return _output(carry, jax.tree.map(lambda r: jnp.swapaxes(r, 0, 1), records))


def _pad_records(records: DecisionRecord, max_nodes: int) -> DecisionRecord:
    """Records [..., N'] of a graph held in N' <= `max_nodes` slots as if it had `max_nodes`:
    the new slots are no valid action."""
    extra = max_nodes - records.logits.shape[-1]
    widths = [(0, 0)] * (records.logits.ndim - 1) + [(0, extra)]
    return records.replace(logits=jnp.pad(records.logits, widths, constant_values=LARGE_NEGATIVE),
                           action_mask=jnp.pad(records.action_mask, widths))


def _route_update_round(agent: Agent, params: Params, text: jax.Array, token_mask: jax.Array,
                        sim_params: SimParams, decoder: DecoderState, hop: _Hop) -> DecoderState:
    """One round of route updates over the batch: [B] decoders, [B] hops."""
    return jax.vmap(lambda t, m, d, h: _update_decoder(agent, params, t, m, sim_params, d, h))(
        text, token_mask, decoder, hop)


def _batch_route_updates(agent: Agent, params: Params, text: jax.Array, token_mask: jax.Array,
                         sim_params: SimParams, decoder: DecoderState, pending: _Hop) -> DecoderState:
    """The route updates of one decision for the whole batch ([B] decoders, [B, U] pending
    hops), in rounds: round k updates every episode whose jump has more than k intermediate
    hops due, and only the rounds some episode needs run (a `while_loop`).

    Under vmap (`rollout_episode`) each of the U update slots is computed for every episode;
    on R2R a batch needs about 3 rounds a decision of U = 10. A while loop has no reverse-mode
    derivative, so the gradient is written by hand (`jax.custom_vjp`): the forward pass keeps
    each round's input state, the backward pass runs the rounds' VJPs in reverse, again only
    the needed ones. It is the VJP of the same computation (tested against the scanned one).
    """
    final_action = decoder.prev_action
    rounds = pending.update.shape[1]

    def run(params, text, decoder, token_mask, sim_params, pending):
        num_rounds = jnp.max(jnp.sum(pending.update.astype(jnp.int32), axis=1))  # `update` is a prefix

        def body(state):
            k, d, saved = state
            saved = jax.tree.map(lambda buf, x: buf.at[k].set(x), saved, d)
            hop = jax.tree.map(lambda x: x[:, k], pending)
            return k + 1, _route_update_round(agent, params, text, token_mask, sim_params, d, hop), saved

        saved = jax.tree.map(lambda x: jnp.zeros((rounds, *x.shape), x.dtype), decoder)
        _, decoder, saved = jax.lax.while_loop(lambda state: state[0] < num_rounds, body, (0, decoder, saved))
        return decoder, (num_rounds, saved)

    # Every input is an argument (none closed over): the backward pass is traced outside the
    # decision scan, where the scan's values no longer exist.
    @jax.custom_vjp
    def updates(params, text, decoder, token_mask, sim_params, pending):
        return run(params, text, decoder, token_mask, sim_params, pending)[0]

    def forward(params, text, decoder, token_mask, sim_params, pending):
        out, (num_rounds, saved) = run(params, text, decoder, token_mask, sim_params, pending)
        return out, (params, text, token_mask, sim_params, pending, num_rounds, saved)

    def backward(residuals, grad):
        params, text, token_mask, sim_params, pending, num_rounds, saved = residuals

        def body(state):
            k, g, g_params, g_text = state
            k = k - 1
            hop = jax.tree.map(lambda x: x[:, k], pending)
            _, vjp = jax.vjp(
                lambda p, t, d: _route_update_round(agent, p, t, token_mask, sim_params, d, hop),
                params, text, jax.tree.map(lambda buf: buf[k], saved),
            )
            dp, dt, dd = vjp(g)
            return k, dd, jax.tree.map(jnp.add, g_params, dp), g_text + dt

        zeros = (jax.tree.map(jnp.zeros_like, params), jnp.zeros_like(text))
        _, g, g_params, g_text = jax.lax.while_loop(lambda state: state[0] > 0, body, (num_rounds, grad, *zeros))
        return g_params, g_text, g, None, None, None

    updates.defvjp(forward, backward)
    return updates(params, text, decoder, token_mask, sim_params, pending).replace(prev_action=final_action)


def _output(carry: EpisodeCarry, records: DecisionRecord) -> RolloutOutput:
    return RolloutOutput(
        trajectory=carry.trajectory, logits=records.logits, action_mask=records.action_mask,
        action=records.action, target=records.target, active=records.active, stop=records.stop,
        num_nodes=records.num_nodes, route_hops=records.route_hops, action_added=records.action_added,
        graph_overflow=carry.graph.overflow, num_dropped=carry.graph.num_dropped,
        stopped=jnp.any(records.stop, axis=1), num_invalid_steps=carry.sim_state.num_invalid_steps,
    )


class _Stream(NamedTuple):
    """The state of `rollout_stream`'s loop: W slots, P episodes."""

    carry: EpisodeCarry  # [W] the slots' running episodes
    episode: jax.Array  # [W] int32 index of each slot's episode
    step: jax.Array  # [W] int32 its next decision
    live: jax.Array  # [W] bool the slot holds an unfinished episode
    next_episode: jax.Array  # [] int32 the first episode not started yet
    records: DecisionRecord  # [P, T] per episode and decision
    final: EpisodeCarry  # [P] each episode's carry when it ended (without its key)
    num_steps: jax.Array  # [P] int32 decisions each episode ran


def rollout_stream(
    agent: Agent, params: Params, config: RolloutConfig, sim_params: SimParams,
    batch: EpisodeBatch, key: jax.Array, num_slots: int,
) -> RolloutOutput:
    """A greedy rollout of P episodes through `num_slots` slots (continuous batching).

    `rollout` runs a batch until its longest episode ends, so under vmap every episode costs
    the batch's worst number of decisions (on R2R with an untrained agent, 10 where the mean is
    about 5). Here W = `num_slots` episodes run at a time; as soon as one ends, its slot starts
    the next episode of the batch, so slots stay busy until the last episodes. The outputs equal
    `rollout(..., Mode.ARGMAX)` on the same batch and key, episode by episode (tested). Jittable
    with `agent`, `config` and `num_slots` static.

    Args:
      batch: P episodes (leading [P] axis).
      num_slots: W, episodes run at a time (clipped to P).

    Returns:
      The RolloutOutput of the P episodes.
    """
    num_episodes = batch.scan.shape[0]
    width = max(1, min(num_slots, num_episodes))
    t_max = config.max_decisions
    keys = jax.random.split(key, num_episodes)  # as `rollout`: one key per episode
    text, h0, c0 = _encode_batch(agent, params, batch)

    def take(tree, index):
        return jax.tree.map(lambda x: x[index], tree)

    def start(index):  # [W] episode indices (in range) -> their first carries
        return jax.vmap(lambda e, h, c, k: start_episode(agent, config, sim_params, e, h, c, k))(
            take(batch, index), h0[index], c0[index], keys[index])

    def decide(carry, step, episode, episode_text):
        ctx = _Context(agent, params, config, sim_params, episode, episode_text, Mode.ARGMAX)
        return decision_step(ctx, carry, step)

    def tick(state: _Stream) -> _Stream:
        carry, record = jax.vmap(decide)(state.carry, state.step, take(batch, state.episode), text[state.episode])
        row = jnp.where(state.live, state.episode, num_episodes)  # idle slots write nowhere
        records = jax.tree.map(lambda buf, r: buf.at[row, state.step].set(r, mode="drop"), state.records, record)
        step = state.step + 1
        done = state.live & (carry.sim_state.ended | (step >= t_max))
        out_row = jnp.where(done, state.episode, num_episodes)
        final = jax.tree.map(lambda buf, x: buf.at[out_row].set(x, mode="drop"), state.final, _unkeyed(carry))
        num_steps = state.num_steps.at[out_row].set(step, mode="drop")
        # Done slots take the next episodes in order.
        new_index = state.next_episode + jnp.cumsum(done.astype(jnp.int32)) - 1
        refill = done & (new_index < num_episodes)
        new_index = jnp.where(refill, new_index, state.episode)
        # New carries only at ticks where some slot refills (a batch-level predicate: a branch).
        carry = jax.lax.cond(
            jnp.any(refill),
            lambda: jax.vmap(_select)(refill, start(jnp.minimum(new_index, num_episodes - 1)), carry),
            lambda: carry,
        )
        return _Stream(
            carry=carry, episode=new_index, step=jnp.where(refill, 0, step),
            live=jnp.where(done, refill, state.live),
            next_episode=jnp.minimum(state.next_episode + jnp.sum(done.astype(jnp.int32)), num_episodes),
            records=records, final=final, num_steps=num_steps,
        )

    first = jnp.arange(width, dtype=jnp.int32)
    carry = start(first)
    empty_record = inactive_record(take(carry.graph, 0))
    state = _Stream(
        carry=carry, episode=first, step=jnp.zeros((width,), jnp.int32), live=jnp.ones((width,), bool),
        next_episode=jnp.int32(width),
        records=jax.tree.map(lambda x: jnp.zeros((num_episodes, t_max, *x.shape), x.dtype), empty_record),
        final=jax.tree.map(lambda x: jnp.zeros((num_episodes, *x.shape[1:]), x.dtype), _unkeyed(carry)),
        num_steps=jnp.zeros((num_episodes,), jnp.int32),
    )
    state = jax.lax.while_loop(lambda s: jnp.any(s.live), tick, state)
    records = jax.vmap(_fill_after_end)(state.records, state.num_steps, state.final.graph)
    return _output(state.final, records)


def _unkeyed(carry: EpisodeCarry) -> EpisodeCarry:
    return carry._replace(key=None)


def imitation_loss(output: RolloutOutput) -> jax.Array:
    """[] mean cross-entropy of the policy against the targets over active decisions."""
    logp = masked_log_softmax(output.logits, output.action_mask)  # [B, T, N]
    picked = jnp.take_along_axis(logp, output.target[..., None], axis=-1)[..., 0]
    weight = output.active.astype(jnp.float32)
    return -jnp.sum(picked * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def init_params(agent: Agent, config: RolloutConfig, sim_params: SimParams, episode: EpisodeBatch, key: jax.Array):
    """Initialises every parameter of `agent` on one (unbatched) episode's shapes."""
    d = sim_params.max_degree
    feature_size = sim_params.feature_size + simulator.ANGLE_FEATURE_SIZE
    max_nodes, max_edges = config.capacity(sim_params.max_degree)
    node_dim = agent.config.node_dim
    graph = graph_lib.init(
        max_nodes, max_edges, node_dim, simulator.ANGLE_FEATURE_SIZE, episode.start, jnp.zeros((node_dim,))
    )
    location_dim = sim_params.feature_size + feature_size + agent.config.hidden_dim
    # Jitted: initialising op by op would dispatch every planner op eagerly (tens of seconds).
    init = jax.jit(
        lambda k, tokens, token_mask, g: agent.init(
            k, tokens, token_mask, jnp.zeros((d, feature_size)), jnp.ones((d,), bool), jnp.zeros((location_dim,)), g
        )["params"]
    )
    return init(key, episode.tokens, episode.token_mask, graph)
