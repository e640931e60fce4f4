"""The `rollout` section: episodes/s of the jitted evaluation rollout (batch after batch, scanning
every slot, streamed) against the host loop (`experiments.bench.host_loop`) at several batch
sizes, their ratios, the agreement of their outputs, compile times, FLOP/s and how much of the
scanned work the episodes needed. Not jittable.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np

from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.rollout import Mode
from experiments.bench.flops import count_flops
from experiments.bench.harness import compile_timed, memory_bytes, repeat, xla_cost
from experiments.bench.host_loop import HostLoopRollout
from experiments.bench.workload import Bench

__all__ = ["agreement", "measure_rollout", "work_statistics", "worst_agreement"]


def agreement(ref, host) -> dict[str, float]:
    """How far the host loop's outputs are from the jitted rollout's (should be identical)."""
    same_traj = []
    for b in range(ref.trajectory.mask.shape[0]):
        r = np.asarray(ref.trajectory.viewpoint[b])[np.asarray(ref.trajectory.mask[b])]
        h = host.trajectory.viewpoint[b][host.trajectory.mask[b]]
        same_traj.append(r.shape == h.shape and bool(np.all(r == h)))
    active = np.asarray(ref.active)
    same_actions = np.all(np.where(active, np.asarray(ref.action), 0) == np.where(active, host.action, 0), axis=1)
    both = np.asarray(ref.action_mask) & host.action_mask & same_actions[:, None, None] & active[..., None]
    diff = np.abs(np.asarray(ref.logits) - host.logits)[both]
    return {"same_trajectory": float(np.mean(same_traj)), "same_actions": float(np.mean(same_actions)),
            "max_logit_diff": float(diff.max()) if diff.size else 0.0}


def worst_agreement(agreements: list[dict[str, float]]) -> dict[str, float]:
    """The least agreement over several batches: the lowest fractions, the largest difference."""
    return {k: max(a[k] for a in agreements) if k == "max_logit_diff" else min(a[k] for a in agreements)
            for k in agreements[0]}


def work_statistics(out, config) -> dict[str, float]:
    """How much of what the scanned rollout computes the episodes needed.

    Under vmap every episode runs `max_decisions` decisions and `num_route_updates` decoder
    updates per decision. A batch needs a decision while any episode is active, and a round of
    route updates while any episode's jump has that many intermediate hops.
    """
    active = np.asarray(out.active)
    hops = np.where(active, np.asarray(out.route_hops), 0)
    intermediate = np.minimum(np.maximum(hops - 1, 0), config.num_route_updates)
    return {
        "mean_decisions": float(active.sum(1).mean()),
        "mean_route_hops": float(hops[active].mean()) if active.any() else 0.0,
        "max_route_hops": int(hops.max()),
        "max_nodes": int(np.asarray(out.num_nodes)[active].max()) if active.any() else 0,
        "decisions_computed": int(config.max_decisions),
        "decisions_needed_by_batch": int(active.any(0).sum()),
        "route_updates_computed": int(config.max_decisions * config.num_route_updates),
        "route_updates_needed_by_batch": int(intermediate.max(0).sum()),
        "route_updates_needed_per_episode": float(intermediate.sum(1).mean()),
    }


def measure_rollout(bench: Bench) -> dict[str, Any]:
    """Jitted evaluation rollout against the host loop, per batch size.

    Each batch size B runs K = max(`rollout_min_batches`, ceil(`rollout_min_episodes` / B))
    batches of different episodes. The jitted rollout is timed three ways: batch after batch
    (`early_exit`: while-loops stop once no episode of the batch needs another decision or route
    update), batch after batch scanning every slot (`early_exit=False`, whose FLOPs are exact and
    give the roofline), and all K * B episodes streamed through B slots (`rollout_stream`, as
    `make eval` runs it: a slot starts the next episode as soon as its own ends). The host loop
    runs the K batches one after another, as the original code does.
    """
    cfg, agent, sp = bench.cfg, bench.agent, bench.dataset.sim_params
    key = jax.random.key(1)
    host = HostLoopRollout(agent, cfg.rollout, sp)
    scan_config = cfg.rollout.executed(early_exit=False)

    def jitted(params, sim_params, batch, key):
        return rollout_lib.rollout(agent, params, cfg.rollout, sim_params, batch, key, Mode.ARGMAX)

    def jitted_scan(params, sim_params, batch, key):
        return rollout_lib.rollout(agent, params, scan_config, sim_params, batch, key, Mode.ARGMAX)

    def split_stream(streamed, num_batches):  # [K * B] episodes -> K outputs of [B], as the batches
        return [jax.tree.map(lambda x: x.reshape(num_batches, -1, *x.shape[1:])[k], streamed) for k in range(num_batches)]

    out = {}
    s = bench.settings
    for size in s.rollout_batches:
        num_batches = max(s.rollout_min_batches, -(-s.rollout_min_episodes // size))
        batches = [bench.batch(size, seed=i) for i in range(num_batches)]
        everything = jax.tree.map(lambda *x: np.concatenate(x), *batches)

        def streamed(params, sim_params, batch, key, slots=size):  # as `make eval` runs a model
            return rollout_lib.rollout_stream(agent, params, cfg.rollout, sim_params, batch, key, slots)

        compiled, compile_time = compile_timed(jitted, bench.params, sp, batches[0], key)
        compiled_scan, scan_compile = compile_timed(jitted_scan, bench.params, sp, batches[0], key)
        compiled_stream, stream_compile = compile_timed(streamed, bench.params, sp, everything, key)
        refs = [jax.device_get(compiled(bench.params, sp, b, key)) for b in batches]
        scans = [jax.device_get(compiled_scan(bench.params, sp, b, key)) for b in batches]
        streams = split_stream(jax.device_get(compiled_stream(bench.params, sp, everything, key)), num_batches)
        t0 = time.perf_counter()
        firsts = [host(bench.params, b) for b in batches]
        host_first = time.perf_counter() - t0
        t = repeat({"jit": lambda: [compiled(bench.params, sp, b, key) for b in batches],
                    "jit_scan": lambda: [compiled_scan(bench.params, sp, b, key) for b in batches],
                    "jit_stream": lambda: compiled_stream(bench.params, sp, everything, key),
                    "host": lambda: [host(bench.params, b) for b in batches]}, s)
        flops = count_flops(jitted_scan, bench.params, sp, batches[0], key)
        episodes = size * len(batches)
        work = [work_statistics(r, cfg.rollout) for r in refs]
        out[str(size)] = {
            "batch": size, "num_batches": len(batches), "episodes": episodes,
            "jit": {**t["jit"], "episodes_per_s": episodes / t["jit"]["median_s"]},
            "jit_scan": {**t["jit_scan"], "episodes_per_s": episodes / t["jit_scan"]["median_s"]},
            "jit_stream": {**t["jit_stream"], "episodes_per_s": episodes / t["jit_stream"]["median_s"]},
            "host": {**t["host"], "episodes_per_s": episodes / t["host"]["median_s"],
                     "first_call_s": host_first},
            "speedup_jit_over_host": t["host"]["median_s"] / t["jit"]["median_s"],
            "speedup_stream_over_host": t["host"]["median_s"] / t["jit_stream"]["median_s"],
            "speedup_early_exit": t["jit_scan"]["median_s"] / t["jit"]["median_s"],
            "compile": compile_time, "compile_scan": scan_compile, "compile_stream": stream_compile,
            "memory": memory_bytes(compiled),
            "flops_scan": flops, "xla_cost_scan": xla_cost(compiled_scan),
            "flops_per_s_scan": flops["total"] * len(batches) / t["jit_scan"]["median_s"],
            "agreement": worst_agreement([agreement(r, h) for r, h in zip(refs, firsts)]),
            "agreement_scan": worst_agreement([agreement(r, x) for r, x in zip(refs, scans)]),
            "agreement_stream": worst_agreement([agreement(r, x) for r, x in zip(refs, streams)]),
            "work": {k: float(np.mean([w[k] for w in work])) for k in work[0]},
        }
    return out
