"""Profiler traces of compiled programs: each executed XLA op's time attributed to the JAX
operation it came from (`trace_op_times`), and the labels and parts the benchmark and the
profiler group them by.

XLA:CPU records one trace event per executed op (thunk); the compiled HLO's `op_name` metadata
maps it back to the JAX source (ops under `transpose(` are the backward pass). Op times add up
over both threads, so they exceed the wall time.
"""
from __future__ import annotations

import collections
import gzip
import json
import pathlib
import re
import time

import jax

from egp_jax import fileio

__all__ = ["label", "op_sources", "part", "step_part", "trace_op_times"]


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


def label(op_name: str) -> str:
    """A readable name for an op: direction (forward / backward) and the JAX source path."""
    direction = "backward" if "transpose(" in op_name else "forward"
    name = re.sub(r"^jit\([^)]*\)/", "", op_name)
    name = re.sub(r"(transpose\()?(jvp\()?(vmap\()*EGPPlanner\)*/", "", name)
    return f"{direction} {name.replace('vmap(channels)/', '')}"


def part(label: str) -> str:
    """The planner's part an op label belongs to: GNN_L, GNN_P, or the rest."""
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
    fileio.atomic_write_text(out / "program.hlo.txt", hlo)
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
