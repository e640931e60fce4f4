"""How many node and edge slots an agent's graph can fill on a preset's scans.

`graph.default_capacity` is a bound that no episode can break: it assumes every location has the
world's largest degree (13 on the Matterport3D graphs), so 20 decisions get 254 node slots. Real
locations have about 4 neighbours, and every slot costs the planner, the route tables and the
supervision at every decision. This measures what the scans allow instead: from `--starts`
random viewpoints of every scan, a greedy explorer visits, at each of the preset's decisions, the
frontier node that reveals the most new nodes (a jumping agent may visit any frontier node), and
the graph's nodes and edges are counted as the agent's graph counts them (a visited-visited pair
holds two edges, a visited-frontier pair one; every neighbour enters, as with top-K >= the
degree). A preset may hold its graph in fewer slots than the bound; an episode that overflows
them is flagged and counted (`num_graph_overflow`), never silent.

    python -m experiments.bench.capacity --config r4r_cpu [--starts 10] [--out runs/bench/capacity.json]
"""
from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from egp_jax import fileio
from egp_jax import presets
from egp_jax.planning import graph as graph_lib
from egp_jax.training import train as train_lib

__all__ = ["greedy_explorer", "main", "measure"]


def greedy_explorer(neighbors: list[set[int]], start: int, decisions: int) -> tuple[int, int]:
    """(nodes, edges) of the graph after `decisions` greedy visits from `start`."""
    visited = {start}
    nodes = {start} | neighbors[start]
    for _ in range(decisions):
        frontier = nodes - visited
        if not frontier:
            break
        best = max(sorted(frontier), key=lambda f: len(neighbors[f] - nodes))
        visited.add(best)
        nodes |= neighbors[best]
    pairs = {frozenset((v, u)) for v in visited for u in neighbors[v]}
    return len(nodes), sum(2 if pair <= visited else 1 for pair in pairs)


def measure(config_name: str, starts: int, seed: int = 0) -> dict:
    cfg = presets.get(config_name)
    sim_params = train_lib.prepare_dataset(cfg, progress=False).sim_params
    nb, nm = np.asarray(sim_params.neighbors), np.asarray(sim_params.neighbor_mask)
    real = np.asarray(sim_params.viewpoint_mask)
    rng = np.random.default_rng(seed)
    counts = []
    for s in range(nb.shape[0]):
        viewpoints = np.flatnonzero(real[s])
        neighbors = [set(int(u) for u in nb[s, v][nm[s, v]] if u != v) for v in range(nb.shape[1])]
        for start in rng.choice(viewpoints, min(starts, len(viewpoints)), replace=False):
            counts.append(greedy_explorer(neighbors, int(start), cfg.rollout.max_decisions))
    nodes, edges = np.array(counts).T
    summary = lambda x: {"mean": float(x.mean()), "p99": float(np.percentile(x, 99)), "max": int(x.max())}  # noqa: E731
    return {
        "config": cfg.name, "decisions": cfg.rollout.max_decisions, "episodes": len(counts),
        "max_degree": sim_params.max_degree, "mean_degree": float(nm.sum(-1)[real].mean()),
        "nodes": summary(nodes), "edges": summary(edges),
        "capacity": list(cfg.rollout.capacity(sim_params.max_degree)),  # the preset's slots
        "bound": list(graph_lib.default_capacity(cfg.rollout.max_decisions, sim_params.max_degree, cfg.rollout.top_k)),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="r4r_cpu", help="preset whose scans and decisions are measured")
    parser.add_argument("--starts", type=int, default=10, help="random start viewpoints per scan")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="write the result as JSON here")
    args = parser.parse_args(argv)
    result = measure(args.config, args.starts)
    print(json.dumps(result, indent=1))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fileio.atomic_write_text(args.out, json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
