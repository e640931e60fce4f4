"""Where the planner's time goes: a `jax.profiler` trace of its forward + backward pass, each
executed XLA op's time attributed to the JAX operation it came from.

    python -m experiments.bench.profile --nodes 134 --batch 28      # R2R capacity, as in training
    python -m experiments.bench.profile --nodes 1024 --batch 8      # the scaling curve's last point

The graphs are the benchmark's random ones (E = 2N, `run.random_graph_arrays`), the planner the
`r2r` preset's. XLA:CPU records one trace event per executed op (thunk); the compiled HLO's
`op_name` metadata maps it back to the JAX source (`pool/...` is GNN_L, `plan/...` GNN_P; ops
under `transpose(` are the backward pass). Prints the costliest operations and the totals per
part; writes the trace (for TensorBoard / Perfetto) and the HLO under `--out`. Op times add up
over both threads, so they exceed the wall time.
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

from egp_jax.masking import masked_log_softmax
from egp_jax.planner import EGPPlanner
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
    """HLO instruction name -> the `op_name` metadata of the JAX operation it came from."""
    return {m.group(1): m.group(2) for m in re.finditer(r'^\s*%?([\w.\-]+) = .*?op_name="([^"]*)"', hlo_text, re.M)}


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


def profile(nodes: int, batch: int, reps: int, out: pathlib.Path, top: int) -> dict:
    compiled, args = planner_step(nodes, batch)
    jax.block_until_ready(compiled(*args))
    out.mkdir(parents=True, exist_ok=True)
    (out / "planner.hlo.txt").write_text(compiled.as_text())
    trace_dir = out / "trace"
    start = time.perf_counter()
    jax.profiler.start_trace(str(trace_dir))
    for _ in range(reps):
        jax.block_until_ready(compiled(*args))
    jax.profiler.stop_trace()
    wall = (time.perf_counter() - start) / reps
    trace_file = sorted(trace_dir.glob("**/*.trace.json.gz"), key=lambda p: p.stat().st_mtime)[-1]
    events = json.load(gzip.open(trace_file))["traceEvents"]
    sources = op_sources(compiled.as_text())
    by_label: collections.Counter = collections.Counter()
    by_kind: collections.Counter = collections.Counter()
    for event in events:
        if event.get("ph") != "X" or event["name"] not in sources:
            continue
        us = event["dur"] / reps
        by_label[_label(sources[event["name"]])] += us
        by_kind[re.sub(r"\.\d+$", "", event["name"])] += us
    total = sum(by_label.values())
    parts: collections.Counter = collections.Counter()
    for label, us in by_label.items():
        parts[_part(label)] += us
    print(f"planner forward + backward, N = {nodes}, E = {2 * nodes}, batch {batch}: wall {wall * 1e3:.1f} ms a call, "
          f"op time {total / 1e3:.1f} ms (both threads)")
    for name, us in parts.most_common():
        print(f"  {us / 1e3:8.1f} ms  {100 * us / total:5.1f} %  {name}")
    print("costliest operations:")
    for label, us in by_label.most_common(top):
        print(f"  {us / 1e3:8.1f} ms  {100 * us / total:5.1f} %  {label[:100]}")
    print("by kind of XLA op:")
    for kind, us in by_kind.most_common(8):
        print(f"  {us / 1e3:8.1f} ms  {100 * us / total:5.1f} %  {kind}")
    print(f"trace: {trace_file}")
    return {"wall_s": wall, "op_ms": total / 1e3, "parts_ms": {k: v / 1e3 for k, v in parts.items()}}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--nodes", type=int, default=134, help="graph capacity N (E = 2N)")
    parser.add_argument("--batch", type=int, default=28, help="graphs per call")
    parser.add_argument("--reps", type=int, default=3, help="profiled calls (times are per call)")
    parser.add_argument("--top", type=int, default=25, help="operations listed")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/profile"))
    args = parser.parse_args(argv)
    profile(args.nodes, args.batch, args.reps, args.out, args.top)


if __name__ == "__main__":
    main()
