"""One decision of one episode, in named phases: the step every rollout driver runs.

The phases of a decision (`decide`; paper section 3 and docs/design.md), each a public
function of one unbatched episode that a test or a benchmark can call by itself:

1. `observe_and_embed`: observe the current viewpoint; one decoder step gives h_t, the attended
   instruction and the local logits; the node embedders map the location and the candidates;
2. `grow_graph`: the current node is visited (its embedding becomes the location embedding) and
   the graph is expanded with the top-K candidates by local confidence (`egp_jax.planning.graph`);
3. `score_actions`: the planner over the graph for `PolicyKind.EGP` (frontier nodes, and the
   current node meaning STOP), or the local logits for `PolicyKind.LOCAL` (the current
   viewpoint's candidates, and STOP);
4. `known_routes` and `supervision_target`: the route over the known graph to every slot the
   policy may choose (`routed_slots`), and the imitation target (`egp_jax.agent.supervision`);
5. `choose_action` and `walk`: sample (training, student forcing), take the argmax
   (evaluation) or the target (the teacher, a diagnostic); STOP ends the episode, a graph
   jump walks the shortest known route to the chosen node, every hop a simulator step and a
   trajectory entry. The decoder updates of the jump's intermediate hops are returned as
   pending (`Hop`) and applied by `update_along_route` (`decision_step`) or, in training, by
   the driver at batch level.

A finished episode is a no-op. Nothing inside touches Python objects; viewpoint names are
mapped back only when trajectories are written out (`egp_jax.env.trajectory.to_submission`).
The drivers (`egp_jax.agent.rollout`) scan, loop or stream this step over a batch.
"""
from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from egp_jax.agent import supervision
from egp_jax.agent.networks import Agent, DecoderOutput, DecoderState, PolicyKind, Params
from egp_jax.agent.rollout_config import RolloutConfig
from egp_jax.agent.supervision import DtwRow, Supervision, TargetInputs
from egp_jax.compiled import per_model_cache
from egp_jax.env import simulator
from egp_jax.env import trajectory as trajectory_lib
from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.simulator import Observation, SimState
from egp_jax.env.trajectory import Trajectory
from egp_jax.env.world import SimParams
from egp_jax.planning import graph as graph_lib
from egp_jax.planning.graph import PlannerGraph
from egp_jax.planning.masking import LARGE_NEGATIVE


__all__ = [
    "Mode", "RankerRecord", "DecisionRecord", "EpisodeCarry", "Context", "select", "encode_batch",
    "start_episode", "init_params", "Perception", "observe_and_embed", "candidate_inputs",
    "decoder_step", "decode", "node_embeddings", "grow_graph", "score_actions", "KnownRoutes",
    "routed_slots", "known_routes", "supervision_target", "ranker_template", "ranker_record",
    "choose_action", "Hop", "walk", "update_decoder", "update_along_route", "walk_route", "exits_early",
    "decide", "decision_step", "inactive_record",
]


class Mode(enum.Enum):
    SAMPLE = "sample"  # student forcing: sample from the policy
    ARGMAX = "argmax"  # evaluation: the most likely action
    # The supervision's own choice (the imitation target) instead of the policy's: the agent a
    # perfect imitator would be, so its scores are the ceiling of what the supervision teaches.
    TEACHER = "teacher"


@struct.dataclass
class RankerRecord:
    """The base agent's local scores at one decision and their target (unbatched), what trains
    an EGP agent's top-K ranking (`RolloutConfig.ranker_loss`). D candidates, then STOP."""

    logits: jax.Array  # [D + 1] float32 local logits, then the STOP logit; LARGE_NEGATIVE off the mask
    action_mask: jax.Array  # [D + 1] bool real candidates, and STOP
    target: jax.Array  # [] int32 index of the local baseline's target (D: STOP)
    in_graph: jax.Array  # [] bool the target has a node slot after the expansion (STOP: True)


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
    target_hops: jax.Array  # [] int32 hops of the target's known route (0: STOP; more than 1: a jump)
    ranker: RankerRecord | None = None  # where `RolloutConfig.ranker_weight` > 0


class EpisodeCarry(NamedTuple):
    """The scan carry of one episode."""

    sim_state: SimState
    decoder: DecoderState
    graph: PlannerGraph
    trajectory: Trajectory
    dtw_row: DtwRow
    key: jax.Array


class Context(NamedTuple):
    """Per-episode constants of a decision (closed over by the drivers' scanned bodies)."""

    agent: Agent
    params: Params
    config: RolloutConfig
    sim_params: SimParams
    episode: EpisodeBatch
    text: jax.Array  # [L, H] instruction encoding
    mode: Mode


def select(pred: jax.Array, on_true, on_false):
    """`on_true` where `pred`, else `on_false`, leaf by leaf (a pytree `jnp.where`)."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


# ---------------------------------------------------------------------------------------------
# Before the first decision: the instruction's encoding, the episode's start, the parameters.


def encode_batch(agent: Agent, params: Params, batch: EpisodeBatch) -> tuple[jax.Array, jax.Array, jax.Array]:
    """[B] instruction encodings: per-token contexts and the decoder's initial h, c."""
    return jax.vmap(
        lambda tokens, mask: agent.apply({"params": params}, tokens, mask, method=Agent.encode)
    )(batch.tokens, batch.token_mask)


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
    return _jitted_init(agent, d, feature_size, location_dim)(key, episode.tokens, episode.token_mask, graph)


@per_model_cache(maxsize=64)
def _jitted_init(agent: Agent, max_degree: int, feature_size: int, location_dim: int):
    # Jitted: initialising op by op would dispatch every planner op eagerly (tens of seconds).
    # Cached on the (hashable) agent and sizes, so that initialising the same model again in
    # one process (a second run, a test) neither traces nor compiles it again.
    def init(key, tokens, token_mask, graph):
        views, view_mask = jnp.zeros((max_degree, feature_size)), jnp.ones((max_degree,), bool)
        return agent.init(key, tokens, token_mask, views, view_mask, jnp.zeros((location_dim,)), graph)["params"]

    return jax.jit(init)


# ---------------------------------------------------------------------------------------------
# 1. Observe and embed: one decoder step on the current observation; the node embeddings.


class Perception(NamedTuple):
    """What observing the current viewpoint and one decoder step give a decision."""

    obs: Observation
    decoder: DecoderState  # after the step
    out: DecoderOutput  # h_t, text context, local logits
    location: jax.Array  # [Dn] location embedding of the current viewpoint
    candidates: jax.Array  # [D, Dn] candidate embeddings


def observe_and_embed(ctx: Context, carry: EpisodeCarry) -> Perception:
    """Phase 1: observe, one decoder step, the location and candidate embeddings."""
    obs = simulator.observe(ctx.sim_params, carry.sim_state)
    decoder, out = decode(ctx, carry.decoder, obs)
    location, candidates = node_embeddings(ctx, obs, out)
    return Perception(obs, decoder, out, location, candidates)


def candidate_inputs(obs: Observation) -> jax.Array:
    """[D, F + 128] view feature ++ direction feature of each candidate."""
    return jnp.concatenate([obs.candidate_features, obs.candidate_angles], axis=-1)


def decoder_step(agent: Agent, params: Params, text: jax.Array, token_mask: jax.Array,
                 state: DecoderState, obs: Observation) -> tuple[DecoderState, DecoderOutput]:
    """One step of the co-grounding decoder on an observation."""
    return agent.apply(
        {"params": params}, state, text, token_mask, candidate_inputs(obs), obs.candidate_mask, method=Agent.decode,
    )


def decode(ctx: Context, state: DecoderState, obs: Observation) -> tuple[DecoderState, DecoderOutput]:
    """`decoder_step` with the episode's instruction encoding."""
    return decoder_step(ctx.agent, ctx.params, ctx.text, ctx.episode.token_mask, state, obs)


def node_embeddings(ctx: Context, obs: Observation, out: DecoderOutput) -> tuple[jax.Array, jax.Array]:
    """The location embedding [Dn] of the current viewpoint (its panorama, attended view and h_t)
    and the candidates' embeddings [D, Dn]: the paper's two node networks."""
    panorama = jnp.mean(obs.view_features, axis=0)  # [F]
    location_inputs = jnp.concatenate([panorama, out.visual_context, out.h])
    return ctx.agent.apply(
        {"params": ctx.params}, location_inputs, candidate_inputs(obs), method=Agent.embed_nodes
    )


# ---------------------------------------------------------------------------------------------
# 2. Grow the graph: the current node visited, the top-K candidates added as frontier nodes.


def grow_graph(ctx: Context, graph: PlannerGraph, sim_state: SimState, seen: Perception,
               step: jax.Array) -> PlannerGraph:
    """Phase 2: visit the current node and expand with the top-K candidates (the local agent
    keeps every candidate, so that its actions are all in the graph)."""
    here, _ = graph_lib.find_slot(graph, sim_state.viewpoint)
    graph = graph_lib.visit(graph, here, seen.location)
    obs = seen.obs
    top_k = ctx.config.top_k if ctx.agent.config.policy is PolicyKind.EGP else obs.candidates.shape[0]
    return graph_lib.expand(
        graph, obs.candidates, obs.candidate_mask, seen.candidates, obs.candidate_angles,
        obs.candidate_distance, seen.out.local_logits, top_k, step,
    )


# ---------------------------------------------------------------------------------------------
# 3. Score the actions: the planner over the graph (EGP) or the local logits.


def score_actions(ctx: Context, graph: PlannerGraph, seen: Perception) -> tuple[jax.Array, jax.Array]:
    """Phase 3: logits [N] over the graph's slots (LARGE_NEGATIVE off the valid actions) and the
    valid-action mask [N]. The current slot is STOP."""
    n, current, out = graph.max_nodes, graph.current, seen.out
    if ctx.agent.config.policy is PolicyKind.EGP:
        plan = ctx.agent.apply(
            {"params": ctx.params}, graph, jnp.concatenate([out.h, out.text_context]), method=Agent.plan
        )
        return jnp.where(plan.action_mask, plan.logits, LARGE_NEGATIVE), plan.action_mask
    cand_slot, found = jax.vmap(lambda vp: graph_lib.find_slot(graph, vp))(seen.obs.candidates)
    found = found & seen.obs.candidate_mask
    at = jnp.where(found, cand_slot, n)  # unfound candidates scatter out of range: dropped
    logits = jnp.full((n,), LARGE_NEGATIVE).at[at].set(out.local_logits, mode="drop").at[current].set(out.stop_logit)
    action_mask = jnp.zeros((n,), bool).at[at].set(True, mode="drop").at[current].set(True)
    return logits, action_mask


# ---------------------------------------------------------------------------------------------
# 4. Known routes and the imitation target (and the top-K ranker's record).


class KnownRoutes(NamedTuple):
    """The shortest known routes from the current node to M slots (`known_routes`), what the
    supervision target scores. Padding entries repeat the current slot (no hops)."""

    slots: jax.Array  # [M] int32 the slots routed to, ascending
    hops: jax.Array  # [M, H] int32 slots along each route (`graph.route`)
    hop_mask: jax.Array  # [M, H] bool real hops


def routed_slots(ctx: Context, graph: PlannerGraph, action_mask: jax.Array) -> jax.Array:
    """[M] int32: the slots whose known routes a decision needs, ascending: every slot for
    `PolicyKind.EGP` (any frontier node may be chosen; M = N), the valid actions for
    `PolicyKind.LOCAL` (its candidates and the current node: M = D + 1, padded with the
    current slot). The targets only ever pick a valid action, so scoring the local agent's
    D + 1 actions instead of all N slots changes nothing but the cost: the nDTW target scores a
    DTW along every routed slot's route, N x H x P a decision: on R4R at the never-overflowing
    capacity (254 slots, 21 hops, paths of up to 17), 18x the local agent's share."""
    n = graph.max_nodes
    if ctx.agent.config.policy is PolicyKind.EGP:
        return jnp.arange(n, dtype=jnp.int32)
    # The local agent's actions are distinct candidate slots and the current one: at most D + 1.
    (slots,) = jnp.nonzero(action_mask, size=ctx.sim_params.max_degree + 1, fill_value=graph.current)
    return slots.astype(jnp.int32)


def known_routes(ctx: Context, graph: PlannerGraph, slots: jax.Array) -> KnownRoutes:
    """The shortest known route from the current node to each of `slots` [M] (H =
    `config.route_hops` hops; see `graph.route`)."""
    hops, hop_mask = jax.vmap(lambda t: graph_lib.route(graph, graph.current, t, ctx.config.route_hops))(slots)
    return KnownRoutes(slots=slots, hops=hops, hop_mask=hop_mask)


def supervision_target(ctx: Context, carry: EpisodeCarry, graph: PlannerGraph, action_mask: jax.Array,
                       routes: KnownRoutes) -> jax.Array:
    """Phase 4: the [] int32 slot the policy is trained toward (`config.supervision`; STOP for
    an episode without a reference path), among the valid actions of `routes.slots` (which
    hold every valid action and the current slot)."""
    slots = routes.slots
    inputs = TargetInputs(
        action_mask=action_mask[slots], current=jnp.argmax(slots == graph.current).astype(jnp.int32),
        node_viewpoint=graph.viewpoint[slots], route_distance=graph.route_distance[graph.current][slots],
        route_viewpoints=graph.viewpoint[routes.hops], route_mask=routes.hop_mask,
        distances=ctx.sim_params.distances[carry.sim_state.scan], path=ctx.episode.path,
        path_mask=ctx.episode.path_mask, goal=ctx.episode.goal, dtw_row=carry.dtw_row,
    )
    target = slots[supervision.target(ctx.config.supervision, inputs)]
    return jnp.where(ctx.episode.has_reference, target, graph.current)


def ranker_template(agent: Agent, config: RolloutConfig, sim_params: SimParams) -> RankerRecord | None:
    """A blank `RankerRecord` of the rollout's shapes, or None where the rollout records none
    (`RolloutConfig.ranker_weight` 0; a static choice): what the drivers' record buffers and
    `inactive_record` take."""
    return _blank_ranker(sim_params.max_degree + 1) if _records_ranker(agent, config, sim_params) else None


def _records_ranker(agent: Agent, config: RolloutConfig, sim_params: SimParams) -> bool:
    return config.ranker_weight(agent.config.policy, sim_params.max_degree) > 0.0


def _blank_ranker(size: int) -> RankerRecord:
    """No valid action, the target STOP (the last entry), nothing to drop."""
    return RankerRecord(logits=jnp.full((size,), LARGE_NEGATIVE), action_mask=jnp.zeros((size,), bool),
                        target=jnp.int32(size - 1), in_graph=jnp.ones((), bool))


def ranker_record(ctx: Context, carry: EpisodeCarry, seen: Perception, graph: PlannerGraph) -> RankerRecord:
    """The local logits and the local baseline's target over the current viewpoint's candidates
    and STOP: the same `config.supervision` rule as the policy's, scoring each candidate by its
    one-hop move (a neighbour's shortest route), so that the top-K ranking learns which
    neighbours lead along the reference even when the planner's target lies further away.
    `graph` is the graph after this decision's expansion (whether the target made it in)."""
    obs, out = seen.obs, seen.out
    d = obs.candidates.shape[0]
    here = carry.sim_state.viewpoint
    mask = jnp.concatenate([obs.candidate_mask, jnp.ones((1,), bool)])
    viewpoint = jnp.where(mask, jnp.concatenate([obs.candidates, here[None]]), here)
    moves = mask & (jnp.arange(d + 1) < d)
    inputs = TargetInputs(
        action_mask=mask, current=jnp.int32(d), node_viewpoint=viewpoint,
        route_distance=jnp.where(moves, jnp.concatenate([obs.candidate_distance, jnp.zeros((1,))]), 0.0),
        route_viewpoints=viewpoint[:, None], route_mask=moves[:, None],
        distances=ctx.sim_params.distances[carry.sim_state.scan], path=ctx.episode.path,
        path_mask=ctx.episode.path_mask, goal=ctx.episode.goal, dtw_row=carry.dtw_row,
    )
    target = jnp.where(ctx.episode.has_reference, supervision.target(ctx.config.supervision, inputs), d)
    logits = jnp.where(mask, jnp.concatenate([out.local_logits, out.stop_logit[None]]), LARGE_NEGATIVE)
    _, found = graph_lib.find_slot(graph, viewpoint[target])
    return RankerRecord(logits=logits, action_mask=mask, target=target.astype(jnp.int32), in_graph=found | (target == d))


# ---------------------------------------------------------------------------------------------
# 5. Choose the action and walk it: every hop a simulator step; the decoder along the route.


def choose_action(ctx: Context, logits: jax.Array, target: jax.Array, key: jax.Array) -> jax.Array:
    """Phase 5, the choice: [] int32, sampled (`Mode.SAMPLE`), the argmax, or the supervision
    target (`Mode.TEACHER`).

    Sampling is `jax.random.categorical` (argmax of logits + Gumbel noise) with the noise drawn
    for the full capacity, so a graph held in fewer slots (`capacity_chunks`) samples the same.
    """
    if ctx.mode is Mode.SAMPLE:
        noise = jax.random.gumbel(key, (ctx.config.capacity(ctx.sim_params.max_degree)[0],))[: logits.shape[0]]
        return jnp.argmax(jax.lax.stop_gradient(logits) + noise).astype(jnp.int32)
    if ctx.mode is Mode.TEACHER:
        return target.astype(jnp.int32)
    return jnp.argmax(logits).astype(jnp.int32)


class Hop(NamedTuple):
    """What walked hops leave for the decoder updates ([U] leading axis when pending)."""

    state: SimState  # at the node the hop arrived at, facing along the hop
    action_feature: jax.Array  # [F + 128] the hop's candidate input at the node it left
    update: jax.Array  # [] bool an intermediate hop whose observation updates the decoder


def walk(ctx: Context, carry: EpisodeCarry, hops: jax.Array, hop_mask: jax.Array) -> tuple[EpisodeCarry, Hop]:
    """The moves of `walk_route`: the carry after walking, and the decoder updates still due
    ([num_route_updates] hops; the carry's decoder already holds the last hop's feature)."""
    graph = carry.graph

    # The scan carries only what a hop changes: carrying (and `select`ing) the whole episode
    # carry would make reverse mode keep a node-table-sized mask per hop for the unchanged
    # graph (R4R: ~100 MB of residuals a chunk), for the same values and gradients.
    def one_hop(c: tuple[SimState, jax.Array, Trajectory, DtwRow], inputs):
        slot, real = inputs
        state, _, trajectory, dtw_row = c
        obs = simulator.observe(ctx.sim_params, state)
        target_vp = graph.viewpoint[slot]
        k = jnp.argmax(obs.candidate_mask & (obs.candidates == target_vp))
        action_feature = candidate_inputs(obs)[k]
        sim_state = simulator.step(ctx.sim_params, state, target_vp)
        new = (
            sim_state, action_feature, trajectory_lib.append(trajectory, sim_state),
            supervision.dtw_extend(dtw_row, ctx.sim_params.distances[sim_state.scan, sim_state.viewpoint,
                                                                     ctx.episode.path], ctx.episode.path_mask),
        )
        return select(real, new, c), (sim_state, action_feature)

    start = (carry.sim_state, carry.decoder.prev_action, carry.trajectory, carry.dtw_row)
    (sim_state, prev_action, trajectory, dtw_row), (states, features) = jax.lax.scan(one_hop, start, (hops, hop_mask))
    carry = carry._replace(sim_state=sim_state, decoder=carry.decoder.replace(prev_action=prev_action),
                           trajectory=trajectory, dtw_row=dtw_row)
    num_updates = ctx.config.num_route_updates
    # Intermediate hops are those followed by another real hop (masks are prefixes); take the
    # last `num_updates` of them, in walking order.
    num_hops = jnp.sum(hop_mask.astype(jnp.int32))
    index = jnp.maximum(num_hops - 1 - num_updates, 0) + jnp.arange(num_updates)
    use = index < num_hops - 1
    index = jnp.minimum(index, hops.shape[0] - 1)
    return carry, Hop(jax.tree.map(lambda x: x[index], states), features[index], use)


def update_decoder(agent: Agent, params: Params, text: jax.Array, token_mask: jax.Array,
                    sim_params: SimParams, decoder: DecoderState, hop: Hop) -> DecoderState:
    """One decoder step on an intermediate hop's observation (a no-op unless `hop.update`)."""
    obs = simulator.observe(sim_params, hop.state)
    updated, _ = decoder_step(agent, params, text, token_mask, decoder.replace(prev_action=hop.action_feature), obs)
    return select(hop.update, updated, decoder)


def update_along_route(ctx: Context, decoder: DecoderState, pending: Hop, step: jax.Array | None) -> DecoderState:
    """The pending decoder updates of a jump for one episode, in walking order; the last hop's
    feature stays the decoder's previous action."""
    if ctx.config.num_route_updates == 0:
        return decoder

    def update(d: DecoderState, h: Hop):
        return update_decoder(ctx.agent, ctx.params, ctx.text, ctx.episode.token_mask, ctx.sim_params, d, h), None

    final_action = decoder.prev_action
    if exits_early(ctx):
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
    ctx: Context, carry: EpisodeCarry, hops: jax.Array, hop_mask: jax.Array, step: jax.Array | None = None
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
    carry, pending = walk(ctx, carry, hops, hop_mask)
    return carry._replace(decoder=update_along_route(ctx, carry.decoder, pending, step))


def exits_early(ctx: Context) -> bool:
    """Whether the decision's loops stop once nothing is left to do (rollouts that are not
    differentiated: greedy and teacher)."""
    return ctx.config.execution.early_exit and ctx.mode is not Mode.SAMPLE


# ---------------------------------------------------------------------------------------------
# The decision: the phases in order (what the drivers scan), and a finished episode's record.


def decide(ctx: Context, carry: EpisodeCarry, step: jax.Array) -> tuple[EpisodeCarry, DecisionRecord, Hop]:
    """One decision (the phases above) up to the jump's decoder updates, which it returns
    (their `update` is False unless the episode walked a route with intermediate hops):
    applying them afterwards to the returned carry's decoder completes the decision."""
    cfg = ctx.config
    sim_state = carry.sim_state
    seen = observe_and_embed(ctx, carry)
    graph = grow_graph(ctx, carry.graph, sim_state, seen, step)
    logits, action_mask = score_actions(ctx, graph, seen)
    routes = known_routes(ctx, graph, routed_slots(ctx, graph, action_mask))
    if cfg.max_jump_hops is not None:
        near = jnp.sum(routes.hop_mask.astype(jnp.int32), axis=1) <= cfg.max_jump_hops
        # Slots not routed are no actions; the padding repeats the current slot (no hops: near).
        near = jnp.ones((graph.max_nodes,), bool).at[routes.slots].set(near)
        action_mask = action_mask & (near | (jnp.arange(graph.max_nodes) == graph.current))
        logits = jnp.where(action_mask, logits, LARGE_NEGATIVE)
    target = supervision_target(ctx, carry, graph, action_mask, routes)
    key, sample_key = jax.random.split(carry.key)
    action = choose_action(ctx, logits, target, sample_key)
    current = graph.current
    stop = action == current

    active = ~sim_state.ended
    moved = carry._replace(decoder=seen.decoder, graph=graph, key=key)
    # A finished episode walks nothing (its result is discarded below): under vmap, its route
    # would otherwise lengthen the batch's early-exit loops. Stopping walks nothing either, so
    # only a walked jump leaves decoder updates due, and they commute with the selects below.
    action_hops, action_hop_mask = graph_lib.route(graph, current, action, cfg.route_hops)
    walked, pending = walk(ctx, moved, action_hops, action_hop_mask & (action != current) & active)
    stopped = moved._replace(sim_state=simulator.end(sim_state))
    new = select(stop, stopped, walked)
    # The decision budget is spent: the episode ends where it stands.
    new = new._replace(sim_state=select(step == cfg.max_decisions - 1, simulator.end(new.sim_state), new.sim_state))

    record = DecisionRecord(
        logits=logits, action_mask=action_mask, action=action, target=target, active=active,
        stop=stop & active, num_nodes=jnp.sum(graph.node_mask.astype(jnp.int32)),
        route_hops=jnp.where(stop | ~active, 0, jnp.sum(action_hop_mask.astype(jnp.int32))),
        action_added=graph.step_added[action],
        target_hops=jnp.sum(routes.hop_mask[jnp.argmax(routes.slots == target)].astype(jnp.int32)),
        ranker=ranker_record(ctx, carry, seen, graph) if _records_ranker(ctx.agent, cfg, ctx.sim_params) else None,
    )
    record = select(active, record, inactive_record(carry.graph, record.ranker))
    return select(active, new, carry._replace(key=key)), record, pending


def decision_step(ctx: Context, carry: EpisodeCarry, step: jax.Array) -> tuple[EpisodeCarry, DecisionRecord]:
    """One whole decision of one episode (see the module docstring); a no-op once it ended."""
    carry, record, pending = decide(ctx, carry, step)
    return carry._replace(decoder=update_along_route(ctx, carry.decoder, pending, step)), record


def inactive_record(graph: PlannerGraph, ranker: RankerRecord | None = None) -> DecisionRecord:
    """What a decision after the episode ended records: no valid action, nothing walked; with
    `ranker` (any record of the rollout's, for its shapes) a blank `RankerRecord` too."""
    n = graph.max_nodes
    ranker = None if ranker is None else _blank_ranker(ranker.action_mask.shape[-1])
    return DecisionRecord(
        logits=jnp.full((n,), LARGE_NEGATIVE), action_mask=jnp.zeros((n,), bool), action=graph.current,
        target=graph.current, active=jnp.zeros((), bool), stop=jnp.zeros((), bool),
        num_nodes=jnp.sum(graph.node_mask.astype(jnp.int32)), route_hops=jnp.zeros((), jnp.int32),
        action_added=graph.step_added[graph.current], target_hops=jnp.zeros((), jnp.int32), ranker=ranker,
    )
