"""The `train` section: the jitted train step (`egp_jax.training.state.make_train_step`) at
`train_batch` with its FLOPs, FLOP/s, compiled memory and real work, its forward half alone, and
full training iterations at `iteration_batch` (batch choice, assembly and transfer, step). Not
jittable.
"""
from __future__ import annotations

from typing import Any

import jax
import numpy as np

from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.rollout import Mode
from egp_jax.training import state as state_lib
from experiments.bench.flops import count_flops
from experiments.bench.harness import compile_timed, memory_bytes, repeat, xla_cost
from experiments.bench.sections.work import first_step_key, real_work, sampler
from experiments.bench.workload import Bench

__all__ = ["measure_train"]


def measure_train(bench: Bench) -> dict[str, Any]:
    """The jitted train step (`egp_jax.training.state.make_train_step`) at `train_batch`, its forward
    half alone, and full training iterations at `iteration_batch`."""
    cfg, agent, sp, s = bench.cfg, bench.agent, bench.dataset.sim_params, bench.settings
    optimizer = state_lib.make_optimizer(cfg.optim)
    step_fn = state_lib.make_train_step(agent, cfg.rollout, cfg.optim)

    def chained(compiled, next_batch):  # one step after another, as the training loop runs them
        holder = {"state": bench.train_state(optimizer), "step": 0}

        def call():
            holder["state"], metrics = compiled(holder["state"], sp, next_batch(holder["step"]))
            holder["step"] += 1
            return metrics
        return call

    # One jitted sampled rollout (one compile) whose outputs give the route-update rounds and the real work.
    sample = sampler(agent, cfg.rollout, sp)

    def update_rounds(rolled) -> float:
        """Mean route-update rounds per decision (the trip count of the sampled rollout's
        while loops, `_batch_route_updates`) of a sampled rollout's outputs."""
        hops = np.where(rolled.active, rolled.route_hops, 0)[:, :-1]  # the last decision updates nothing
        rounds = np.minimum(np.maximum(hops - 1, 0), cfg.rollout.num_route_updates).max(axis=0)
        return float(rounds.sum() / cfg.rollout.max_decisions)

    out: dict[str, Any] = {}
    batch = bench.batch(s.train_batch)
    compiled, compile_time = compile_timed(step_fn, bench.train_state(optimizer), sp, batch)
    t = repeat({"step": chained(compiled, lambda _: batch)}, s)["step"]
    rolled = sample(bench.params, batch, first_step_key(bench.train_state(optimizer)))
    flops = count_flops(step_fn, bench.train_state(optimizer), sp, batch, while_trips=update_rounds(rolled))
    out["step"] = {"batch": s.train_batch, **t, "compile": compile_time, "memory": memory_bytes(compiled),
                   "flops": flops, "xla_cost": xla_cost(compiled), "flops_per_s": flops["total"] / t["median_s"],
                   "real_work": real_work(cfg.rollout, sp.max_degree, rolled)}

    if s.measure_forward:
        # The student-forced rollout and the loss without the gradient: the step minus this is
        # the backward pass and the update.
        def forward(params, sim_params, batch, key):
            rolled = rollout_lib.rollout(agent, params, cfg.rollout, sim_params, batch, key, Mode.SAMPLE)
            return rollout_lib.imitation_loss(rolled)

        key = jax.random.key(4)
        fwd, fwd_compile = compile_timed(forward, bench.params, sp, batch, key)
        t = repeat({"forward": lambda: fwd(bench.params, sp, batch, key)}, s)["forward"]
        out["forward"] = {"batch": s.train_batch, **t, "compile": fwd_compile,
                          "flops": count_flops(forward, bench.params, sp, batch, key,
                                               while_trips=update_rounds(sample(bench.params, batch, key)))}

    # A full iteration as the training loop runs it: choose the episodes, assemble and transfer
    # the batch, run the step (the loop fetches the metrics only at log time).
    episodes = bench.episodes

    def iteration_batch(step):
        return episodes.batch(state_lib.batch_indices(cfg.seed, step, len(episodes), s.iteration_batch))

    if s.iteration_batch == s.train_batch:
        it_compiled, it_compile = compiled, compile_time  # the same program
    else:
        it_compiled, it_compile = compile_timed(step_fn, bench.train_state(optimizer), sp, iteration_batch(0))
    t = repeat({"iteration": chained(it_compiled, iteration_batch)}, s)["iteration"]
    out["iteration"] = {"batch": s.iteration_batch, **t, "compile": it_compile}
    return out
