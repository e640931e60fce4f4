"""Where the time goes: a `jax.profiler` trace of a compiled program, each executed XLA op's time
attributed to the JAX operation it came from.

    python -m experiments.bench.profile --nodes 134 --batch 28      # the planner at R2R capacity
    python -m experiments.bench.profile --nodes 1024 --batch 8      # the scaling curve's last point
    python -m experiments.bench.profile --step --batch 28           # one whole train step

The planner mode profiles its forward + backward pass on the benchmark's random graphs (E = 2N,
`run.random_graph_arrays`) with the `r2r` preset's planner (`pool/...` is GNN_L, `plan/...`
GNN_P). The step mode profiles one `train.make_train_step` step of the `r2r` preset on the real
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
import gzip
import json
import pathlib
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from egp_jax import train as train_lib
from egp_jax.masking import masked_log_softmax
from egp_jax.planner import EGPPlanner
from egp_jax.xla_setup import single_threaded_eigen
from experiments.bench import run as bench
from experiments.configs import R2R


def planner_step(nodes: int, batch: int, full_graph: bool = False):
    """The compiled forward + backward pass of the scaling benchmark, and its arguments."""
    agent_cfg = R2R.agent
    planner = EGPPlanner(dataclasses.replace(agent_cfg.planner, full_graph=full_graph))
    arrays = bench.random_graph_arrays(batch, nodes, 2 * nodes, agent_cfg.node_dim, agent_cfg.edge_dim)
    context = np.random.default_rng(1).normal(size=(batch, 2 * agent_cfg.hidden_dim)).astype(np.float32)
    one = jax.tree.map(lambda x: x[0], arrays)
    params = jax.jit(planner.init)(jax.random.key(0), bench._planner_graph(one), context[0])["params"]

    def loss(p, arrays, context):
        logits = jax.vmap(lambda a, r: planner.apply({"params": p}, bench._planner_graph(a), r).logits)(arrays, context)
        return -jnp.mean(masked_log_softmax(logits, arrays["node_mask"] & ~arrays["visited"])[:, -1])

    compiled = jax.jit(jax.value_and_grad(loss)).lower(params, arrays, context).compile()
    return compiled, (params, arrays, context)


def op_sources(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> the `op_name` metadata of the JAX operation it came from.

    A fusion carries the `op_name` of one of its ops, often only the enclosing call's (e.g.
    `.../closed_call`); then the most common `op_name` among the fused ops that names a module
    method (`Agent.plan`, ...) is used instead, so the fusion's time lands with its network. A
    fusion that names none but reads or writes a slice of a loop buffer (a scan's saved values)
    gets `/dynamic_slice` or `/dynamic_update_slice` appended."""
    computations = {m.group(1): m.group(2) for m in re.finditer(
        r"^%?([\w.\-]+) \(.*?\) -> .*?\{\n(.*?)^\}", hlo_text, re.M | re.S)}
    sources = {}
    for m in re.finditer(r'^\s*(?:ROOT )?%?([\w.\-]+) = (.*?)op_name="([^"]*)"', hlo_text, re.M):
        name, body, op_name = m.groups()
        called = re.search(r"calls=%?([\w.\-]+)", body)
        if called and "Agent." not in op_name and called.group(1) in computations:
            inner = [o for o in re.findall(r'op_name="([^"]*)"', computations[called.group(1)]) if "Agent." in o]
            if inner:
                op_name = collections.Counter(inner).most_common(1)[0][0]
            elif " dynamic-update-slice(" in computations[called.group(1)]:
                op_name += "/dynamic_update_slice"
            elif " dynamic-slice(" in computations[called.group(1)]:
                op_name += "/dynamic_slice"
        sources[name] = op_name
    return sources


def _label(op_name: str) -> str:
    direction = "backward" if "transpose(" in op_name else "forward"
    name = re.sub(r"^jit\([^)]*\)/", "", op_name)
    name = re.sub(r"(transpose\()?(jvp\()?(vmap\()*EGPPlanner\)*/", "", name)
    return f"{direction} {name.replace('vmap(channels)/', '')}"


def _part(label: str) -> str:
    if " pool/" in label:
        return "GNN_L (pooling GNN)"
    if " plan/" in label or "['plan']" in label:
        return "GNN_P (planning GNN)"
    return "pooling, unpooling, policy"


def trace_op_times(compiled, args, reps: int, out: pathlib.Path) -> tuple[float, collections.Counter]:
    """Runs `compiled(*args)` `reps` times under the profiler (after one untimed call); returns
    the wall seconds per call and the op time per call in microseconds, keyed by `op_name`."""
    jax.block_until_ready(compiled(*args))
    out.mkdir(parents=True, exist_ok=True)
    hlo = compiled.as_text()
    (out / "program.hlo.txt").write_text(hlo)
    trace_dir = out / "trace"
    start = time.perf_counter()
    jax.profiler.start_trace(str(trace_dir))
    for _ in range(reps):
        jax.block_until_ready(compiled(*args))
    jax.profiler.stop_trace()
    wall = (time.perf_counter() - start) / reps
    trace_file = sorted(trace_dir.glob("**/*.trace.json.gz"), key=lambda p: p.stat().st_mtime)[-1]
    events = json.load(gzip.open(trace_file))["traceEvents"]
    sources = op_sources(hlo)
    by_op: collections.Counter = collections.Counter()
    for event in events:
        if event.get("ph") == "X" and event["name"] in sources:
            by_op[sources[event["name"]]] += event["dur"] / reps
    print(f"trace: {trace_file}")
    return wall, by_op


def step_part(op_name: str) -> str:
    """The part of a train step an op belongs to (see the module docstring)."""
    direction = "backward" if "transpose(" in op_name else "forward"
    if "Agent.plan" in op_name:
        part = ("planner GNN_L" if "/pool/" in op_name else "planner GNN_P" if "/plan/" in op_name
                else "planner pooling, unpooling, policy")
    elif "Agent.decode" in op_name:
        # Route-update rounds are a while loop inside the decision scan's body.
        part = "decoder, route updates" if op_name.count("while/body") >= 2 else "decoder, decisions"
    elif "Agent.encode" in op_name:
        part = "instruction encoder"
    elif "Agent.embed_nodes" in op_name:
        part = "node embeddings"
    elif re.search(r"dynamic_update_slice$|dynamic_slice$", op_name):
        part = "loop buffers (scan residuals, saved states)"
    else:
        part = "other (graph, simulator, supervision, optimizer)"
    return f"{direction:8s} {part}"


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
    wall, by_op = trace_op_times(compiled, args, reps, out)
    by_label: collections.Counter = collections.Counter()
    for op_name, us in by_op.items():
        by_label[_label(op_name)] += us
    parts: collections.Counter = collections.Counter()
    for label, us in by_label.items():
        parts[_part(label)] += us
    title = f"planner forward + backward, N = {nodes}, E = {2 * nodes}, batch {batch}: wall {wall * 1e3:.1f} ms a call"
    return {"wall_s": wall, **_report(title, parts, by_label, top)}


def profile_step(batch: int, reps: int, out: pathlib.Path, top: int, data_dir: pathlib.Path,
                 settings: "bench.BenchSettings | None" = None) -> dict:
    """One train step of the benchmark's configuration (default: the `r2r` preset, as `make bench`)."""
    setup = bench.setup(settings or bench.full_settings(), data_dir)
    optimizer = train_lib.make_optimizer(setup.cfg.optim)
    args = (setup.train_state(optimizer), setup.dataset.sim_params, setup.batch(batch))
    compiled = jax.jit(train_lib.make_train_step(setup.agent, setup.cfg.rollout, setup.cfg.optim)).lower(*args).compile()
    wall, by_op = trace_op_times(compiled, args, reps, out)
    by_part: collections.Counter = collections.Counter()
    by_label: collections.Counter = collections.Counter()
    for op_name, us in by_op.items():
        by_part[step_part(op_name)] += us
        by_label[_label(op_name)] += us
    title = f"train step ({setup.cfg.name}), batch {batch}: wall {wall:.2f} s a step"
    return {"wall_s": wall, **_report(title, by_part, by_label, top)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--nodes", type=int, default=134, help="graph capacity N (E = 2N)")
    parser.add_argument("--batch", type=int, default=28, help="graphs per call")
    parser.add_argument("--reps", type=int, default=3, help="profiled calls (times are per call)")
    parser.add_argument("--top", type=int, default=25, help="operations listed")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/profile"))
    parser.add_argument("--step", action="store_true", help="profile one whole train step instead of the planner")
    parser.add_argument("--data", type=pathlib.Path, default=bench.DEFAULT_DATA, help="the real R2R data (--step)")
    args = parser.parse_args(argv)
    if args.step:
        profile_step(args.batch, args.reps, args.out, args.top, args.data)
    else:
        profile(args.nodes, args.batch, args.reps, args.out, args.top)


if __name__ == "__main__":
    single_threaded_eigen()
    main()
