"""Where the time goes: a `jax.profiler` trace of a compiled program, each executed XLA op's time
attributed to the JAX operation it came from.

    python -m experiments.bench.profile --nodes 134 --batch 28      # the planner at R2R capacity
    python -m experiments.bench.profile --nodes 1024 --batch 8      # the scaling curve's last point
    python -m experiments.bench.profile --step --batch 28           # one whole train step
    python -m experiments.bench.profile --preset synth              # a preset's step on its own data

The planner mode profiles its forward + backward pass on the benchmark's random graphs (E = 2N,
`graphs.random_graph_arrays`) with the `r2r` preset's planner (`pool/...` is GNN_L, `plan/...`
GNN_P). The step mode profiles one `egp_jax.training.state.make_train_step` step of the `r2r` preset on the real
R2R graphs (`--data`, synthetic 2048-d features, as `make bench`) and splits it into the planner's
GNNs, the decoder at decisions and in the route updates, the encoder, the node embeddings, the
loop buffers (each decision's values saved by the scan for the backward pass, written forward
and read back backward) and the rest (graph bookkeeping, simulator, supervision, optimizer), forward and backward.
XLA:CPU records one trace event per executed op (thunk); the compiled HLO's `op_name` metadata
maps it back to the JAX source (ops under `transpose(` are the backward pass). Prints the
costliest operations and the totals per part; writes the trace (for TensorBoard / Perfetto) and
the HLO under `--out`. Op times add up over both threads, so they exceed the wall time.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from egp_jax.planning.masking import masked_log_softmax
from egp_jax.planning.planner import EGPPlanner
from egp_jax.presets import R2R
from egp_jax.training import state as state_lib
from egp_jax.xla_setup import single_threaded_eigen
from experiments.bench import graphs, trace, workload
from experiments.bench.sections.presets import preset_step

__all__ = ["main", "planner_step", "profile", "profile_preset_step", "profile_step"]


def planner_step(nodes: int, batch: int, full_graph: bool = False):
    """The compiled forward + backward pass of the scaling benchmark, and its arguments."""
    agent_cfg = R2R.agent
    planner = EGPPlanner(dataclasses.replace(agent_cfg.planner, full_graph=full_graph))
    arrays = graphs.random_graph_arrays(batch, nodes, 2 * nodes, agent_cfg.node_dim, agent_cfg.edge_dim)
    context = np.random.default_rng(1).normal(size=(batch, 2 * agent_cfg.hidden_dim)).astype(np.float32)
    one = jax.tree.map(lambda x: x[0], arrays)
    params = jax.jit(planner.init)(jax.random.key(0), graphs.planner_graph(one), context[0])["params"]

    def loss(p, arrays, context):
        logits = jax.vmap(lambda a, r: planner.apply({"params": p}, graphs.planner_graph(a), r).logits)(arrays, context)
        return -jnp.mean(masked_log_softmax(logits, arrays["node_mask"] & ~arrays["visited"])[:, -1])

    compiled = jax.jit(jax.value_and_grad(loss)).lower(params, arrays, context).compile()
    return compiled, (params, arrays, context)


def _report(title: str, by_part: collections.Counter, by_label: collections.Counter, top: int) -> dict:
    total = sum(by_part.values())
    print(title + f", op time {total / 1e3:.1f} ms (both threads)")
    for name, us in by_part.most_common():
        print(f"  {us / 1e3:8.1f} ms  {100 * us / total:5.1f} %  {name}")
    print("costliest operations:")
    for label, us in by_label.most_common(top):
        print(f"  {us / 1e3:8.1f} ms  {100 * us / total:5.1f} %  {label[:100]}")
    return {"op_ms": total / 1e3, "parts_ms": {k: v / 1e3 for k, v in by_part.items()}}


def profile(nodes: int, batch: int, reps: int, out: pathlib.Path, top: int) -> dict:
    """The planner's forward + backward pass at capacity `nodes`, `batch` graphs."""
    compiled, args = planner_step(nodes, batch)
    wall, by_op = trace.trace_op_times(compiled, args, reps, out)
    by_label: collections.Counter = collections.Counter()
    for op_name, us in by_op.items():
        by_label[trace.label(op_name)] += us
    parts: collections.Counter = collections.Counter()
    for label, us in by_label.items():
        parts[trace.part(label)] += us
    title = f"planner forward + backward, N = {nodes}, E = {2 * nodes}, batch {batch}: wall {wall * 1e3:.1f} ms a call"
    return {"wall_s": wall, **_report(title, parts, by_label, top)}


def _profile_train_step(compiled, args: tuple, reps: int, out: pathlib.Path, top: int, name: str) -> dict:
    """Traces a compiled train step and splits its op time by part of the step and by operation."""
    wall, by_op = trace.trace_op_times(compiled, args, reps, out)
    by_part: collections.Counter = collections.Counter()
    by_label: collections.Counter = collections.Counter()
    for op_name, us in by_op.items():
        by_part[trace.step_part(op_name)] += us
        by_label[trace.label(op_name)] += us
    return {"wall_s": wall, **_report(f"{name}: wall {wall:.3f} s a step", by_part, by_label, top)}


def profile_step(batch: int, reps: int, out: pathlib.Path, top: int, data_dir: pathlib.Path,
                 settings: workload.BenchSettings | None = None) -> dict:
    """One train step of the benchmark's configuration (default: the `r2r` preset, as `make bench`)."""
    setup = workload.setup(settings or workload.full_settings(), data_dir)
    optimizer = state_lib.make_optimizer(setup.cfg.optim)
    args = (setup.train_state(optimizer), setup.dataset.sim_params, setup.batch(batch))
    compiled = jax.jit(state_lib.make_train_step(setup.agent, setup.cfg.rollout, setup.cfg.optim)).lower(*args).compile()
    return _profile_train_step(compiled, args, reps, out, top, f"train step ({setup.cfg.name}), batch {batch}")


def profile_preset_step(name: str, reps: int, out: pathlib.Path, top: int, data_dir: str | None = None) -> dict:
    """One train step of preset `name` exactly as `egp train --config name` runs it: its own data
    (or `data_dir`), features and batch size, untrained parameters."""
    p = preset_step(name, data_dir)
    args = (p.state, p.sim_params, p.batch(0))
    return _profile_train_step(p.step_fn.lower(*args).compile(), args, reps, out, top,
                               f"train step ({p.cfg.name}), batch {p.cfg.batch_size}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--nodes", type=int, default=134, help="graph capacity N (E = 2N)")
    parser.add_argument("--batch", type=int, default=28, help="graphs per call")
    parser.add_argument("--reps", type=int, default=3, help="profiled calls (times are per call)")
    parser.add_argument("--top", type=int, default=25, help="operations listed")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/profile"))
    parser.add_argument("--step", action="store_true", help="profile one whole train step instead of the planner")
    parser.add_argument("--data", type=pathlib.Path, default=workload.DEFAULT_DATA, help="the real R2R data (--step)")
    parser.add_argument("--preset", default=None,
                        help="profile a preset's train step on its own data (e.g. synth, synth_local)")
    args = parser.parse_args(argv)
    if args.preset:
        profile_preset_step(args.preset, args.reps, args.out, args.top,
                            None if args.data == workload.DEFAULT_DATA else str(args.data))
    elif args.step:
        profile_step(args.batch, args.reps, args.out, args.top, args.data)
    else:
        profile(args.nodes, args.batch, args.reps, args.out, args.top)


if __name__ == "__main__":
    single_threaded_eigen()
    main()
