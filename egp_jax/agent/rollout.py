"""The rollout drivers: the decision step (`egp_jax.agent.step`) over a batch of episodes.

* `rollout`: a batch, vmapped. Sampled (training) rollouts must scan their decisions (reverse
  mode needs a fixed trip count): they scan vmapped decisions over the batch and run each
  decision's route updates in batch-level rounds, only as many as the batch needs, with a
  hand-written VJP (`_batch_route_updates`), optionally in groups of growing graph capacity
  (`ExecutionConfig.capacity_chunks`). Greedy rollouts run each episode's decisions as a
  `lax.while_loop` that stops once the episode (under vmap: every episode) has ended
  (`rollout_episode`). A sampled rollout may also be compacted (`Compaction`): at the groups'
  boundaries the episodes still running are gathered into fewer rows, and later groups run on
  those only.
* `rollout_stream`: greedy, continuous batching: a batch of episodes through fewer slots, a slot
  starting the next episode as soon as its own ends (as evaluation runs it).

Every driver gives the same outputs (tested) and, where differentiable, the same gradients;
`imitation_loss` is the training objective over a rollout's decisions.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from egp_jax.agent.networks import Agent, DecoderState, Params
from egp_jax.agent.rollout_config import ExecutionConfig, RolloutConfig
from egp_jax.agent.step import (
    Context,
    DecisionRecord,
    EpisodeCarry,
    Hop,
    Mode,
    RankerRecord,
    decide,
    decision_step,
    encode_batch,
    exits_early,
    inactive_record,
    init_params,
    ranker_template,
    select,
    start_episode,
    update_decoder,
)
from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.trajectory import Trajectory
from egp_jax.env.world import SimParams
from egp_jax.planning import graph as graph_lib
from egp_jax.planning.graph import PlannerGraph
from egp_jax.planning.masking import LARGE_NEGATIVE, masked_log_softmax

__all__ = [
    "Compaction", "CompactionReport", "ExecutionConfig", "Mode", "RankerRecord", "RolloutConfig", "RolloutOutput", "compacts",
    "imitation_loss", "init_params", "ranker_loss", "rollout", "rollout_episode", "rollout_stream",
]



@dataclasses.dataclass(frozen=True)
class Compaction:
    """How many rows each decision group of a compacted sampled rollout holds (static: one
    compiled program per `Compaction`).

    The batch's B rows are split into `shards` consecutive blocks of B / `shards` rows (one per
    device of a data-parallel mesh, so that no row moves between devices); group g holds
    `rows[g]` rows of each block, `rows[0]` all of them. Where a group holds fewer rows than the
    one before, the episodes of each block still running at its first decision are gathered into
    its rows first (in batch order), and the rest of the block's rows are padding (finished
    episodes, whose decisions are no-ops). A block with more running episodes than the group's
    rows overflows: `CompactionReport.overflow`, and that rollout's outputs are not to be used.
    """

    rows: tuple[int, ...]  # [G] rows per block in each decision group, non-increasing
    shards: int = 1

    def check(self, batch_size: int, num_groups: int) -> None:
        """Raises ValueError unless the plan fits a batch of `batch_size` and `num_groups` groups."""
        if self.shards < 1 or batch_size % self.shards:
            raise ValueError(f"compaction: {self.shards} shards do not split a batch of {batch_size}")
        block = batch_size // self.shards
        rows = self.rows
        if len(rows) != num_groups or rows[0] != block or any(r < 1 for r in rows) \
                or any(b > a for a, b in zip(rows, rows[1:])):
            raise ValueError(f"compaction rows {rows}: need {num_groups} non-increasing counts in [1, {block}], "
                             f"the first {block} (the batch of {batch_size} in {self.shards} block(s))")

    def scanned(self, config: RolloutConfig, max_degree: int) -> int:
        """Decisions the rollout scans (every row of every group's decisions, padding included)."""
        return sum(self.shards * r * (end - first)
                   for r, (first, end, _, _) in zip(self.rows, config.decision_chunks(max_degree)))


@struct.dataclass
class CompactionReport:
    """What a compacted rollout reports about its batch (`Compaction`)."""

    running: jax.Array  # [G] int32 the most episodes of one block running at each group's first decision
    overflow: jax.Array  # [] bool some block had more running episodes than its group's rows


def compacts(agent: Agent, config: RolloutConfig, sim_params: SimParams) -> bool:
    """Whether the sampled rollout of `config` can be compacted: it runs the batch-level route
    updates (`rollout`) in more than one decision group."""
    return (config.execution.early_exit and config.num_route_updates > 0
            and len(config.decision_chunks(sim_params.max_degree)) > 1)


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
    ranker: RankerRecord | None = None  # fields [B, T, ...]: the top-K ranker's scores and targets, where recorded
    target_hops: jax.Array | None = None  # [B, T] int32 hops of each target's known route (the jitted drivers)
    compaction: CompactionReport | None = None  # where the rollout ran with a `Compaction`


def _fill_after_end(records: DecisionRecord, num_steps: jax.Array, graph: PlannerGraph) -> DecisionRecord:
    """Records [T, ...] of one episode with every decision from `num_steps` on replaced by the
    `inactive_record` of its final graph."""
    after = inactive_record(graph, jax.tree.map(lambda r: r[0], records.ranker))
    ran = jnp.arange(records.active.shape[0]) < num_steps
    return jax.tree.map(lambda r, a: jnp.where(ran.reshape((-1,) + (1,) * a.ndim), r, a[None]), records, after)


def _remat(config: RolloutConfig, fn: Callable) -> Callable:
    """`fn` (a decision), rematerialised in reverse mode if `config.execution.remat_decisions`."""
    return jax.checkpoint(fn) if config.execution.remat_decisions else fn


def rollout_episode(
    agent: Agent, params: Params, config: RolloutConfig, sim_params: SimParams,
    episode: EpisodeBatch, key: jax.Array, mode: Mode,
) -> tuple[EpisodeCarry, DecisionRecord]:
    """Runs one episode (unbatched); returns the final carry and the stacked decision records."""
    text, h0, c0 = agent.apply({"params": params}, episode.tokens, episode.token_mask, method=Agent.encode)
    carry = start_episode(agent, config, sim_params, episode, h0, c0, key)
    ctx = Context(agent, params, config, sim_params, episode, text, mode)
    if not exits_early(ctx):
        step_fn = _remat(config, lambda c, t: decision_step(ctx, c, t))
        return jax.lax.scan(step_fn, carry, jnp.arange(config.max_decisions))

    # Decisions after the end would record `inactive_record`s of the final graph: fill the
    # buffer with those afterwards, and loop only while the episode (under vmap: any) runs.
    def body(state):
        step, c, records = state
        c, record = decision_step(ctx, c, step)
        return step + 1, c, jax.tree.map(lambda buf, r: buf.at[step].set(r), records, record)

    empty = jax.tree.map(
        lambda x: jnp.zeros((config.max_decisions, *x.shape), x.dtype),
        inactive_record(carry.graph, ranker_template(agent, config, sim_params)),
    )
    num_steps, carry, records = jax.lax.while_loop(
        lambda state: (state[0] < config.max_decisions) & ~state[1].sim_state.ended, body, (0, carry, empty)
    )
    return carry, _fill_after_end(records, num_steps, carry.graph)


def rollout(
    agent: Agent, params: Params, config: RolloutConfig, sim_params: SimParams,
    batch: EpisodeBatch, key: jax.Array, mode: Mode, compaction: Compaction | None = None,
) -> RolloutOutput:
    """Rolls out a batch of episodes (vmapped). Jittable with `agent`, `config`, `mode` and
    `compaction` static.

    A sampled rollout with `config.execution.early_exit` scans the decisions over the batch and runs each
    decision's route updates at batch level, only as many rounds as the batch needs
    (`_batch_route_updates`); otherwise each episode is rolled out by `rollout_episode` under
    vmap. Both give the same outputs (tested), and the same gradients.

    Args:
      batch: an EpisodeBatch with a leading [B] axis.
      key: a `jax.random.key`; split per episode.
      compaction: the decision groups' rows (`Compaction`; a sampled rollout for which
        `compacts` holds): the outputs are those of the rollout without it unless
        `RolloutOutput.compaction.overflow` is set.
    """
    keys = jax.random.split(key, batch.scan.shape[0])
    if compaction is not None and not (mode is Mode.SAMPLE and compacts(agent, config, sim_params)):
        raise ValueError("compaction applies to sampled rollouts with batch-level route updates in several "
                         "decision groups (`compacts`)")
    if mode is Mode.SAMPLE and config.execution.early_exit and config.num_route_updates > 0:
        return _rollout_batch_updates(agent, params, config, sim_params, batch, keys, compaction)
    carry, records = jax.vmap(
        lambda e, k: rollout_episode(agent, params, config, sim_params, e, k, mode)
    )(batch, keys)
    return _output(carry, records)


def _rollout_batch_updates(
    agent: Agent, params: Params, config: RolloutConfig, sim_params: SimParams,
    batch: EpisodeBatch, keys: jax.Array, compaction: Compaction | None = None,
) -> RolloutOutput:
    """The sampled `rollout`, decisions scanned over the batch (a scan of vmapped decisions is
    the vmapped scan of `rollout_episode`), with the route updates taken out of the vmap.

    With `compaction`, each group whose rows shrink starts by gathering the running episodes
    (their carries, episodes and instruction encodings) into its rows, a differentiable gather
    per block. A finished episode's later decisions record its `inactive_record` and change
    nothing but its key, which no output reads, so a group's records of the rows it leaves out
    are the `inactive_record` of their last carry, and their outputs that carry's (`_retire`);
    the records the groups computed are scattered back to batch order at the end. Every
    output, the loss and its gradient are those of the uncompacted rollout (tested).
    """
    text, h0, c0 = encode_batch(agent, params, batch)
    chunks = config.decision_chunks(sim_params.max_degree)
    full_nodes, full_edges = config.capacity(sim_params.max_degree)
    batch_size = batch.scan.shape[0]
    carry = jax.vmap(lambda e, h, c, k: start_episode(agent, config, sim_params, e, h, c, k, chunks[0][2:]))(
        batch, h0, c0, keys)

    def decide_one(c, step, episode, episode_text):
        return decide(Context(agent, params, config, sim_params, episode, episode_text, Mode.SAMPLE), c, step)

    decide_batch = _remat(config, jax.vmap(decide_one, in_axes=(0, None, 0, 0)))

    def group_step(episodes: EpisodeBatch, episode_text: jax.Array):
        def step_fn(carry: EpisodeCarry, step: jax.Array):
            carry, record, pending = decide_batch(carry, step, episodes, episode_text)
            # After the last decision the decoder state feeds no output: no updates.
            pending = pending._replace(update=pending.update & (step < config.max_decisions - 1))
            decoder = _batch_route_updates(
                agent, params, episode_text, episodes.token_mask, sim_params, carry.decoder, pending)
            return carry._replace(decoder=decoder), record
        return step_fn

    def widen(carry: EpisodeCarry, nodes: int, edges: int) -> EpisodeCarry:
        return carry._replace(graph=jax.vmap(lambda g: graph_lib.pad(g, nodes, edges))(carry.graph))

    def retire(retired, rows, carry):
        return _retire(retired, rows, carry, full_nodes, ranker_template(agent, config, sim_params))

    if compaction is not None:
        compaction.check(batch_size, len(chunks))
    shards = 1 if compaction is None else compaction.shards
    block = batch_size // shards
    episodes, episode_text = batch, text
    rows = None  # [shards, r] each carried row's row in its block (`block`: padding); None: the batch itself
    retired = None  # (records, outcomes) [B] of every row's latest carry once a group left rows out
    running, overflow = [], jnp.zeros((), bool)
    parts = []
    for g, (first, end, nodes, edges) in enumerate(chunks):
        if compaction is not None:
            live = _split(~carry.sim_state.ended, shards)  # [shards, r]
            count = jnp.sum(live.astype(jnp.int32), axis=1)
            running.append(jnp.max(count))
            size = compaction.rows[g]
            if size < live.shape[1]:
                overflow = overflow | jnp.any(count > size)
                retired = retire(retired, rows, carry)
                # Running rows first, in order; the rest of the group's rows are finished ones.
                pos = jnp.argsort((~live).astype(jnp.int32), axis=1, stable=True)[:, :size].astype(jnp.int32)
                own = jnp.broadcast_to(jnp.arange(live.shape[1], dtype=jnp.int32), live.shape) if rows is None else rows
                rows = jnp.where(jnp.arange(size)[None, :] < count[:, None], jnp.take_along_axis(own, pos, axis=1), block)
                carry, episodes, episode_text = _take_rows((carry, episodes, episode_text), pos)
        carry, records = jax.lax.scan(group_step(episodes, episode_text), widen(carry, nodes, edges),
                                      jnp.arange(first, end))
        parts.append((rows, _pad_records(records, full_nodes)))
    report = None if compaction is None else CompactionReport(running=jnp.stack(running), overflow=overflow)
    if rows is None:  # every group held the whole batch
        records = jax.tree.map(lambda *xs: jnp.concatenate(xs), *[r for _, r in parts])
        carry = widen(carry, full_nodes, full_edges)
        return _output(carry, jax.tree.map(lambda r: jnp.swapaxes(r, 0, 1), records)).replace(compaction=report)
    after, outcome = retire(retired, rows, carry)
    columns = []
    for group_rows, records in parts:
        records = jax.tree.map(lambda r: jnp.swapaxes(r, 0, 1), records)  # [r, T_g, ...]
        if group_rows is not None:
            filled = jax.tree.map(lambda a, r: jnp.broadcast_to(a[:, None], (batch_size, *r.shape[1:])), after, records)
            records = _put_rows(filled, group_rows, records)
        columns.append(records)
    records = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=1), *columns)
    return _assemble(outcome, records).replace(compaction=report)


class _Outcome(NamedTuple):
    """What a rollout's outputs take from an episode's final carry ([B] leading axis)."""

    trajectory: Trajectory
    graph_overflow: jax.Array
    num_dropped: jax.Array
    num_invalid_steps: jax.Array


def _outcome(carry: EpisodeCarry) -> _Outcome:
    return _Outcome(trajectory=carry.trajectory, graph_overflow=carry.graph.overflow,
                    num_dropped=carry.graph.num_dropped, num_invalid_steps=carry.sim_state.num_invalid_steps)


def _split(x: jax.Array, shards: int) -> jax.Array:
    """[R, ...] -> [shards, R / shards, ...]: the rows of each block."""
    return x.reshape(shards, x.shape[0] // shards, *x.shape[1:])


def _merge(x: jax.Array) -> jax.Array:
    """[shards, r, ...] -> [shards * r, ...]."""
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


def _take_rows(tree, pos: jax.Array):
    """Every leaf's rows [R, ...] at positions `pos` [shards, r] within each block -> [shards * r, ...]
    (a gather per block: blocks sharded over devices stay on theirs)."""
    shards = pos.shape[0]
    return jax.tree.map(lambda x: _merge(jax.vmap(lambda xs, p: xs[p])(_split(x, shards), pos)), tree)


def _put_rows(buffer, rows: jax.Array, tree):
    """`buffer`'s rows [B, ...] with those at `rows` [shards, r] within each block (an index past
    the block: none) set to `tree`'s [shards * r, ...]."""
    shards = rows.shape[0]

    def put(buf, value):
        return _merge(jax.vmap(lambda b, i, v: b.at[i].set(v, mode="drop"))(
            _split(buf, shards), rows, _split(value, shards)))

    return jax.tree.map(put, buffer, tree)


def _retire(retired, rows: jax.Array | None, carry: EpisodeCarry, max_nodes: int, ranker: RankerRecord | None):
    """`retired` (each row's `inactive_record` at `max_nodes` slots and its `_Outcome`, [B]) with
    the carried rows' (`rows`, see `_put_rows`; None: the carry is the batch) replaced by their
    current carry's: what a row records and outputs once no later group holds it."""
    mine = (_pad_records(jax.vmap(lambda g: inactive_record(g, ranker))(carry.graph), max_nodes), _outcome(carry))
    return mine if rows is None else _put_rows(retired, rows, mine)


def _pad_records(records: DecisionRecord, max_nodes: int) -> DecisionRecord:
    """Records [..., N'] of a graph held in N' <= `max_nodes` slots as if it had `max_nodes`:
    the new slots are no valid action."""
    extra = max_nodes - records.logits.shape[-1]
    widths = [(0, 0)] * (records.logits.ndim - 1) + [(0, extra)]
    return records.replace(logits=jnp.pad(records.logits, widths, constant_values=LARGE_NEGATIVE),
                           action_mask=jnp.pad(records.action_mask, widths))


def _route_update_round(agent: Agent, params: Params, text: jax.Array, token_mask: jax.Array,
                        sim_params: SimParams, decoder: DecoderState, hop: Hop) -> DecoderState:
    """One round of route updates over the batch: [B] decoders, [B] hops."""
    return jax.vmap(lambda t, m, d, h: update_decoder(agent, params, t, m, sim_params, d, h))(
        text, token_mask, decoder, hop)


def _batch_route_updates(agent: Agent, params: Params, text: jax.Array, token_mask: jax.Array,
                         sim_params: SimParams, decoder: DecoderState, pending: Hop) -> DecoderState:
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
    return _assemble(_outcome(carry), records)


def _assemble(outcome: _Outcome, records: DecisionRecord) -> RolloutOutput:
    return RolloutOutput(
        trajectory=outcome.trajectory, logits=records.logits, action_mask=records.action_mask,
        action=records.action, target=records.target, active=records.active, stop=records.stop,
        num_nodes=records.num_nodes, route_hops=records.route_hops, action_added=records.action_added,
        graph_overflow=outcome.graph_overflow, num_dropped=outcome.num_dropped,
        stopped=jnp.any(records.stop, axis=1), num_invalid_steps=outcome.num_invalid_steps,
        ranker=records.ranker, target_hops=records.target_hops,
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
    text, h0, c0 = encode_batch(agent, params, batch)

    def take(tree, index):
        return jax.tree.map(lambda x: x[index], tree)

    def start(index):  # [W] episode indices (in range) -> their first carries
        return jax.vmap(lambda e, h, c, k: start_episode(agent, config, sim_params, e, h, c, k))(
            take(batch, index), h0[index], c0[index], keys[index])

    def decide(carry, step, episode, episode_text):
        ctx = Context(agent, params, config, sim_params, episode, episode_text, Mode.ARGMAX)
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
            lambda: jax.vmap(select)(refill, start(jnp.minimum(new_index, num_episodes - 1)), carry),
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
    empty_record = inactive_record(take(carry.graph, 0), ranker_template(agent, config, sim_params))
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


def _cross_entropy(logits: jax.Array, mask: jax.Array, target: jax.Array, active: jax.Array) -> jax.Array:
    logp = masked_log_softmax(logits, mask)  # [B, T, N]
    picked = jnp.take_along_axis(logp, target[..., None], axis=-1)[..., 0]
    weight = active.astype(jnp.float32)
    return -jnp.sum(picked * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def ranker_loss(output: RolloutOutput) -> jax.Array:
    """[] mean cross-entropy of the top-K ranker (the local logits) against the local
    baseline's targets over active decisions; 0 where the rollout recorded no ranker."""
    if output.ranker is None:
        return jnp.zeros((), jnp.float32)
    r = output.ranker
    return _cross_entropy(r.logits, r.action_mask, r.target, output.active)


def imitation_loss(output: RolloutOutput, ranker_weight: float = 1.0) -> jax.Array:
    """[] the training objective: mean cross-entropy of the policy against the targets over
    active decisions, plus `ranker_weight` times `ranker_loss` where the rollout recorded a
    ranker (an EGP agent whose top-K drops candidates; `RolloutConfig.ranker_loss`)."""
    loss = _cross_entropy(output.logits, output.action_mask, output.target, output.active)
    if output.ranker is not None:
        loss = loss + ranker_weight * ranker_loss(output)
    return loss
