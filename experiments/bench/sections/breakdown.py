"""The `breakdown` section: each phase of one decision (`egp_jax.agent.step`) and the whole
`decision_step` timed alone, jitted and vmapped over mid-episode states, with compile times and
FLOP/s; plus the gradients of the decoder step and of the planner. Not jittable.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent import step as step_lib
from egp_jax.agent.networks import Agent
from egp_jax.agent.rollout import Mode
from egp_jax.planning import graph as graph_lib
from experiments.bench.flops import count_flops
from experiments.bench.harness import compile_timed, repeat
from experiments.bench.workload import Bench

__all__ = ["measure_breakdown"]


def _mid_episode(bench: Bench, batch):
    """Carries of `breakdown_decisions` decisions of the jitted rollout (a realistic graph)."""
    cfg = dataclasses.replace(bench.cfg.rollout, max_decisions=bench.settings.breakdown_decisions)
    cfg_full = bench.cfg.rollout
    # Same capacity as the full rollout, fewer decisions.
    agent, sp = bench.agent, bench.dataset.sim_params
    max_nodes, max_edges = cfg_full.capacity(sp.max_degree)
    cfg = dataclasses.replace(cfg, max_nodes=max_nodes, max_edges=max_edges, max_route_hops=cfg_full.route_hops)
    keys = jax.random.split(jax.random.key(3), batch.scan.shape[0])

    @jax.jit
    def run(params, sim_params, batch):
        def one(e, k):
            carry, _ = rollout_lib.rollout_episode(agent, params, cfg, sim_params, e, k, Mode.ARGMAX)
            # The episode ended at its decision budget; un-end it so the pieces see a live state.
            return carry._replace(sim_state=carry.sim_state.replace(ended=jnp.zeros((), bool)))

        return jax.vmap(one)(batch, keys)

    return run(bench.params, sp, batch)


def measure_breakdown(bench: Bench) -> dict[str, Any]:
    """Times each phase of the decision (`egp_jax.agent.step`: observe and embed, grow the graph,
    score the actions, known routes, supervision target, walk) and the whole `decision_step`
    alone, jitted and vmapped over `breakdown_batch` mid-episode states, with its compile time;
    plus the gradients of the decoder step and of the planner.

    The phases run at the rollout's capacity (N node slots), so their cost does not depend on
    how many slots the mid-episode graphs fill.
    """
    s, cfg, agent, sp, params = bench.settings, bench.cfg.rollout, bench.agent, bench.dataset.sim_params, bench.params
    batch = bench.batch(s.breakdown_batch, seed=1)
    carry = jax.block_until_ready(_mid_episode(bench, batch))
    decision = jnp.int32(s.breakdown_decisions)

    def context(p, e, text, config=cfg):
        return step_lib.Context(agent, p, config, sp, e, text, Mode.ARGMAX)

    def batched(fn):  # vmapped over the episodes; parameters (first argument) shared
        return lambda p, *args: jax.vmap(lambda *a: fn(p, *a))(*args)

    def encode(p, e):
        return agent.apply({"params": p}, e.tokens, e.token_mask, method=Agent.encode)

    def observe(p, c, text, e):
        return step_lib.observe_and_embed(context(p, e, text), c)

    def grow(p, c, text, e, seen):
        return step_lib.grow_graph(context(p, e, text), c.graph, c.sim_state, seen, decision)

    def score(p, g, text, e, seen):
        return step_lib.score_actions(context(p, e, text), g, seen)

    def routes(p, g, text, e, action_mask):
        ctx = context(p, e, text)
        return step_lib.known_routes(ctx, g, step_lib.routed_slots(ctx, g, action_mask))

    def target(p, c, g, text, e, action_mask, known):
        return step_lib.supervision_target(context(p, e, text), c, g, action_mask, known)

    def walk(p, c, text, e, hops, hop_mask):
        return step_lib.walk_route(context(p, e, text), c, hops, hop_mask)

    def walk_moves_only(p, c, text, e, hops, hop_mask):
        return step_lib.walk_route(context(p, e, text, dataclasses.replace(cfg, update_along_route=False)), c, hops, hop_mask)

    def whole(p, c, text, e):
        return step_lib.decision_step(context(p, e, text), c, decision)

    def decode(p, decoder, text, e, obs):
        return step_lib.decode(context(p, e, text), decoder, obs)

    def plan(p, g, r):
        return agent.apply({"params": p}, g, r, method=Agent.plan).logits

    def grad_decode(p, decoder, text, e, obs):
        h = lambda q: jnp.sum(batched(decode)(q, decoder, text, e, obs)[0].h)  # noqa: E731
        return jax.grad(h)(p)

    def grad_plan(p, g, r):
        first = jax.nn.one_hot(0, g.max_nodes)[None, :]
        return jax.grad(lambda q: jnp.sum(batched(plan)(q, g, r) * first))(p)

    # The inputs of each phase, produced by the phases before it.
    text, _, _ = jax.jit(batched(encode))(params, batch)
    seen = jax.jit(batched(observe))(params, carry, text, batch)
    graph = jax.jit(batched(grow))(params, carry, text, batch, seen)
    logits, action_mask = jax.jit(batched(score))(params, graph, text, batch, seen)
    known = jax.jit(batched(routes))(params, graph, text, batch, action_mask)
    plan_context = jnp.concatenate([seen.out.h, seen.out.text_context], axis=-1)
    action = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    hops, hop_mask = jax.vmap(lambda g, a: graph_lib.route(g, g.current, a, cfg.route_hops))(graph, action)
    hop_mask = hop_mask & (action != graph.current)[:, None]
    moved = carry._replace(graph=graph)

    pieces = {
        "encode (once per episode)": (batched(encode), (params, batch)),
        "observe and embed": (batched(observe), (params, carry, text, batch)),
        "grow the graph": (batched(grow), (params, carry, text, batch, seen)),
        "score the actions (planner)": (batched(score), (params, graph, text, batch, seen)),
        "known routes to every slot": (batched(routes), (params, graph, text, batch, action_mask)),
        "supervision target (given routes)": (batched(target), (params, carry, graph, text, batch, action_mask,
                                                               known)),
        "walk, moves only": (batched(walk_moves_only), (params, moved, text, batch, hops, hop_mask)),
        "walk, moves + decoder updates": (batched(walk), (params, moved, text, batch, hops, hop_mask)),
        "decision_step (all of the above)": (batched(whole), (params, carry, text, batch)),
        "gradient of the decoder step": (grad_decode, (params, carry.decoder, text, batch, seen.obs)),
        "gradient of the planner": (grad_plan, (params, graph, plan_context)),
    }
    out = {"batch": s.breakdown_batch, "capacity": cfg.capacity(bench.dataset.sim_params.max_degree), "num_route_updates": cfg.num_route_updates,
           "mean_nodes": float(jnp.mean(graph.num_nodes)), "pieces": {}}
    piece_settings = dataclasses.replace(s, budget_s=min(s.budget_s, 2.0))
    for name, (fn, args) in pieces.items():
        if s.breakdown_pieces is not None and name not in s.breakdown_pieces:
            continue
        compiled, compile_time = compile_timed(fn, *args)
        t = repeat({name: lambda: compiled(*args)}, piece_settings)[name]
        flops = count_flops(fn, *args)
        out["pieces"][name] = {**t, "compile_s": compile_time["total_s"], "flops": flops["total"],
                               "flops_per_s": flops["total"] / t["median_s"]}
    return out
