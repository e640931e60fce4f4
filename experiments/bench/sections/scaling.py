"""The `scaling` section: planner forward + backward (the gradient of a cross-entropy on its
logits) time, compile time, compiled memory and FLOPs against graph capacity N (E = 2N), proxy
planning against `full_graph` planning; for the proxy planner also the op time of its parts
(`planner_parts`, one profiled call). Not jittable.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import pathlib
import tempfile
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from egp_jax.planning.masking import masked_log_softmax
from egp_jax.planning.planner import EGPPlanner
from experiments.bench import graphs, trace
from experiments.bench.flops import count_flops
from experiments.bench.harness import compile_timed, memory_bytes, repeat
from experiments.bench.workload import Bench

__all__ = ["add_ratios", "measure_scaling", "part_estimates", "planner_parts"]


def planner_parts(compiled, args) -> dict[str, float]:
    """One profiled call of a compiled planner step: the op time (both threads, ms) of GNN_L, of
    GNN_P and of the rest (pooling, unpooling, policy), from `experiments.bench.trace`."""
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        _, by_op = trace.trace_op_times(compiled, args, reps=1, out=pathlib.Path(tmp))
    parts = {"GNN_L": 0.0, "GNN_P": 0.0, "rest": 0.0}
    names = {"GNN_L (pooling GNN)": "GNN_L", "GNN_P (planning GNN)": "GNN_P"}
    for op_name, us in by_op.items():
        parts[names.get(trace.part(trace.label(op_name)), "rest")] += us / 1e3
    return parts


def measure_scaling(bench: Bench) -> dict[str, Any]:
    """Planner forward + backward (gradient of a cross-entropy on its logits) against N; for the
    proxy planner also the op time of its parts (one profiled call): GNN_L reads the whole graph,
    GNN_P plans on the N' proxies only."""
    s, agent_cfg = bench.settings, bench.cfg.agent
    context_dim = 2 * agent_cfg.hidden_dim
    out: dict[str, Any] = {"batch": s.scaling_batch, "edges_per_node": 2, "proxy": [], "full_graph": []}
    for mode in ("proxy", "full_graph"):
        planner = EGPPlanner(dataclasses.replace(agent_cfg.planner, full_graph=mode == "full_graph"))
        for n in s.scaling_sizes:
            e = 2 * n
            arrays = graphs.random_graph_arrays(s.scaling_batch, n, e, agent_cfg.node_dim, agent_cfg.edge_dim)
            context = np.random.default_rng(1).normal(size=(s.scaling_batch, context_dim)).astype(np.float32)
            params = jax.jit(planner.init)(jax.random.key(0), graphs.planner_graph(jax.tree.map(lambda x: x[0], arrays)),
                                           context[0])["params"]

            def loss(p, arrays, context):
                one = lambda a, r: planner.apply({"params": p}, graphs.planner_graph(a), r).logits  # noqa: E731
                logits = jax.vmap(one)(arrays, context)
                mask = arrays["node_mask"] & ~arrays["visited"]
                logp = masked_log_softmax(logits, mask)
                return -jnp.mean(logp[:, -1])

            fn = jax.value_and_grad(loss)
            compiled, compile_time = compile_timed(fn, params, arrays, context)
            # One repetition suffices for the slow points (full_graph at large N).
            t = repeat({"fb": lambda: compiled(params, arrays, context)}, s, min_reps=1)["fb"]
            out[mode].append({"nodes": n, "edges": e, **t, "compile_s": compile_time["total_s"],
                              "memory": memory_bytes(compiled),
                              "flops": count_flops(fn, params, arrays, context)["total"]})
            if mode == "proxy":
                out[mode][-1]["parts"] = part_estimates(planner_parts(compiled, (params, arrays, context)),
                                                        t["median_s"])
    for mode in ("proxy", "full_graph"):
        add_ratios(out[mode])
    return out


def part_estimates(op_ms: dict[str, float], median_s: float) -> dict[str, dict[str, float]]:
    """`{"op_ms": op_ms, "est_ms"}`: each part's share of the profiled op time (which adds up
    over both threads) applied to the measured median (wall) time, in ms."""
    total = sum(op_ms.values())
    return {"op_ms": op_ms, "est_ms": {k: v / total * median_s * 1e3 for k, v in op_ms.items()}}


def add_ratios(rows: list[dict[str, Any]]) -> None:
    """Adds to each row of one planner's curve (ascending N) its time against the smallest N's
    (`time_ratio_to_smallest`), its compiled bytes per node and edge slot
    (`memory_per_node_edge`) and, for rows with `parts`, each part's op time against the
    smallest N's (`parts.op_ratio_to_smallest`)."""
    if not rows:
        return
    base = rows[0]
    for r in rows:
        r["time_ratio_to_smallest"] = r["median_s"] / base["median_s"]
        r["memory_per_node_edge"] = r["memory"]["total"] / (r["nodes"] + r["edges"])
        if "parts" in r:
            r["parts"]["op_ratio_to_smallest"] = {
                k: v / base["parts"]["op_ms"][k] for k, v in r["parts"]["op_ms"].items()}
