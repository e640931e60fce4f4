"""R4R (Room-for-Room, Jain et al. 2019) built from R2R (numpy, not jittable).

The rule of google-research `r4r/r4r_generate_data.py` with its conventional settings
(distance threshold 3.0 m, no heading threshold): within each scan, for every ordered pair
(first, second) of R2R entries, the pair is joined when the shortest-path distance from the
first path's last viewpoint to the second path's first viewpoint is at most 3.0 m. Self-pairs
are considered too, as in the original loop (no real R2R path ends within 3 m of its start).
A joined entry has

* `path` = first.path[:-1] + the shortest connecting path + second.path[1:];
* `distance` = first.distance + connecting distance + second.distance;
* `instructions` = [x + y for x in first.instructions for y in second.instructions] (plain
  string concatenation, as the original);
* `heading` = first.heading, `scan`, and `path_id` = its position in the output;
* the original's extra fields `shortest_path_distance`, `shortest_path` (start of first to end
  of second), `first_path_id`, `second_path_id`.

Scans are visited in order of first appearance in the input, and pairs in input order, as the
original does, so the output is deterministic. Shortest paths come from `World.next_hops`
(ties between equally short routes could break differently from networkx; on the real val
splits every joined path equals the networkx transcription's).

On the real R2R release this reproduces the counts of Jain et al. 2019 exactly: train 25,921
paths / 233,532 instructions, val_seen 115 / 1,035, val_unseen 5,026 / 45,234 (the
google-research README prints 233,613 and 45,162 from another run of its script).
"""
from __future__ import annotations

import json
import pathlib

import numpy as np

from egp_jax import fileio
from egp_jax.env.episodes import load_r2r_entries, resolve_path, validate_entries
from egp_jax.env.world import World, load_world
from egp_jax.errors import DataError

__all__ = ["JOIN_DISTANCE", "build_r4r", "r4r_cli", "r4r_counts"]

JOIN_DISTANCE = 3.0  # metres: the largest end-to-start gap that joins two R2R paths


def _route(next_hop: np.ndarray, a: int, b: int) -> list[int]:
    """Shortest path a -> b (both ends included) from a next-hop table [V, V]."""
    route = [a]
    while route[-1] != b:
        step = int(next_hop[route[-1], b])
        if step == route[-1]:
            raise DataError(f"no path between viewpoints {a} and {b}")
        route.append(step)
    return route


def build_r4r(entries: list[dict], world: World, source: str = "<entries>") -> list[dict]:
    """Joins R2R entries into R4R entries (not jittable).

    Args:
      entries: validated R2R entries with reference paths and `distance` (not the test split).
      world: holds every scan of the entries.
      source: named in error messages.

    Returns:
      R4R entries in the R2R format plus the original generator's extra fields.

    Raises:
      DataError: an entry without a reference path or `distance`, or one `build_episodes`
        would reject (unknown scan or viewpoint, non-adjacent path steps).
    """
    validate_entries(entries, source)
    by_scan: dict[str, list[tuple[dict, list[int]]]] = {}
    for i, entry in enumerate(entries):
        where = f"{source}: entry {i} (path_id {entry['path_id']})"
        if len(entry["path"]) < 2 or "distance" not in entry:
            raise DataError(f"{where}: R4R needs reference paths with a 'distance' (is this the test split?)")
        _, indices = resolve_path(entry, world, where)
        by_scan.setdefault(entry["scan"], []).append((entry, indices))
    next_hop = world.next_hops()
    outputs: list[dict] = []
    for scan, values in by_scan.items():
        s = world.scan_index(scan)
        ids = world.viewpoint_ids[s]
        dist = world.distances[s]
        ends = np.array([p[-1] for _, p in values])
        starts = np.array([p[0] for _, p in values])
        gap = dist[ends[:, None], starts[None, :]]  # [first, second]
        for a, b in zip(*np.nonzero(gap <= JOIN_DISTANCE)):
            first, first_path = values[a]
            second, second_path = values[b]
            link = _route(next_hop[s], first_path[-1], second_path[0])
            joined = first_path[:-1] + link + second_path[1:]
            direct = _route(next_hop[s], first_path[0], second_path[-1])
            outputs.append(
                {
                    "path_id": len(outputs),
                    "scan": scan,
                    "path": [ids[v] for v in joined],
                    "heading": first["heading"],
                    "distance": first["distance"] + float(gap[a, b]) + second["distance"],
                    "instructions": [x + y for x in first["instructions"] for y in second["instructions"]],
                    "shortest_path_distance": float(dist[first_path[0], second_path[-1]]),
                    "shortest_path": [ids[v] for v in direct],
                    "first_path_id": first["path_id"],
                    "second_path_id": second["path_id"],
                }
            )
    return outputs


def r4r_counts(r4r_entries: list[dict]) -> dict[str, int]:
    """Numbers of paths and instructions."""
    return {
        "paths": len(r4r_entries),
        "instructions": sum(len(e["instructions"]) for e in r4r_entries),
    }


def r4r_cli(
    connectivity_dir: str | pathlib.Path, r2r_path: str | pathlib.Path, out_path: str | pathlib.Path
) -> dict[str, int]:
    """`egp r4r`: writes the R4R file built from one R2R split (not jittable).

    Loads only the scans the split uses and returns `{"paths": ..., "instructions": ...}` (the
    CLI prints it as JSON).
    """
    entries = load_r2r_entries(r2r_path)
    world = load_world(connectivity_dir, {e["scan"] for e in entries})
    r4r = build_r4r(entries, world, source=str(r2r_path))
    pathlib.Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write_text(out_path, json.dumps(r4r))
    return r4r_counts(r4r)
