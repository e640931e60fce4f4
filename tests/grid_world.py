"""A small hand-made world (two grid scans of different sizes) with episodes and features.

Shared by the model tests, so they run everywhere without the real data or the generator.
"""
from __future__ import annotations

import functools

import numpy as np

from egp_jax.env.episodes import build_episodes
from egp_jax.env.tokenizer import Vocabulary
from egp_jax.env.world import FeatureTable, ScanGraph, World

WORDS = "walk go left right past the sofa kitchen stop at door turn into hall bedroom".split()


def grid_graph(name: str, rows: int, cols: int, spacing: float = 2.0) -> ScanGraph:
    positions, edges = [], []
    for r in range(rows):
        for c in range(cols):
            positions.append([c * spacing, r * spacing, 0.0])
            k = r * cols + c
            if c + 1 < cols:
                edges.append([k, k + 1])
            if r + 1 < rows:
                edges.append([k, k + cols])
            if c + 1 < cols and r + 1 < rows and (r + c) % 2 == 0:
                edges.append([k, k + cols + 1])
    n = rows * cols
    return ScanGraph(
        scan=name, viewpoint_ids=tuple(f"{name}{i:03d}" for i in range(n)),
        positions=np.array(positions, float), heights=np.full(n, 1.5), edges=np.array(edges),
    )


def random_features(world: World, feature_size: int, seed: int = 0) -> FeatureTable:
    rng = np.random.default_rng(seed)
    total = int(world.num_viewpoints.sum())
    rows = np.zeros((world.num_scans, world.max_viewpoints), np.int32)
    k = 1
    for s in range(world.num_scans):
        rows[s, : world.num_viewpoints[s]] = np.arange(k, k + world.num_viewpoints[s])
        k += world.num_viewpoints[s]
    table = np.concatenate([np.zeros((1, 36, feature_size)), rng.normal(size=(total, 36, feature_size))])
    return FeatureTable(rows=rows, table=table.astype(np.float32))


def _shortest_path(world: World, scan: int, a: int, b: int) -> list[int]:
    path = [a]
    nh = world.next_hops()[scan]
    while path[-1] != b:
        path.append(int(nh[path[-1], b]))
    return path


def episodes_entries(world: World, num_paths: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    entries = []
    for p in range(num_paths):
        s = int(rng.integers(world.num_scans))
        n = int(world.num_viewpoints[s])
        while True:
            a, b = (int(x) for x in rng.integers(n, size=2))
            path = _shortest_path(world, s, a, b)
            if 3 <= len(path) <= 5:
                break
        ids = world.viewpoint_ids[s]
        entries.append({
            "path_id": p, "scan": world.scans[s], "path": [ids[v] for v in path],
            "heading": float(rng.uniform(0, 2 * np.pi)), "distance": float(world.distances[s, a, b]),
            "instructions": [" ".join(rng.choice(WORDS, size=int(rng.integers(4, 10)))) for _ in range(2)],
        })
    return entries


@functools.lru_cache(maxsize=None)
def grid_dataset(feature_size: int = 8, num_paths: int = 12, max_viewpoints: int | None = None):
    """(world, sim_params, vocab, episode_set): scans of 3x4 and 4x4 viewpoints."""
    world = World.from_graphs([grid_graph("gridA", 3, 4), grid_graph("gridB", 4, 4)], max_viewpoints=max_viewpoints)
    vocab = Vocabulary.build(WORDS, min_count=1)
    episodes = build_episodes(episodes_entries(world, num_paths), world, vocab, max_tokens=12, max_path_len=6)
    return world, world.sim_params(random_features(world, feature_size)), vocab, episodes
