"""R2R-like paths on the procedural buildings: shortest paths between sampled endpoints (numpy).

R2R paths are shortest paths of 4 to 7 viewpoints, 5 to 20-odd metres, between a start and a goal
drawn at random; most of them cross from room to room. Here the number of hops is drawn first
(`HOP_WEIGHTS`, close to R2R's mix of 4 to 6 hops), then a (start, goal) pair with that many hops
on its shortest path and a length within `DISTANCE_RANGE`; pairs whose path stays in one room
are kept less often (`_KEEP_BY_ROOM_CHANGES`). A pair is used once per building, in either
direction, so `val_seen` paths are new paths in training buildings. The start heading is uniform,
rounded to 3 decimals as in the R2R files.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from egp_jax.env.synth.houses import FloorPlan, NavGraph, RoomType
from egp_jax.env.world import all_pairs_shortest_paths

__all__ = ["DISTANCE_RANGE", "HOP_WEIGHTS", "PathSample", "room_changes", "Routes", "sample_paths", "shortest_routes"]

HOP_WEIGHTS = {3: 0.04, 4: 0.34, 5: 0.30, 6: 0.32}  # hops -> share (4 to 7 viewpoints)
DISTANCE_RANGE = (5.0, 20.0)  # metres
_KEEP_BY_ROOM_CHANGES = (0.15, 0.7, 1.0)  # by 0, 1, 2+ room changes along the path
_MAX_TRIES_PER_PATH = 200


@dataclasses.dataclass(frozen=True)
class Routes:
    """Shortest-path tables over a building's included viewpoints (numpy, not jittable).

    Indices are NavGraph viewpoint indices (file order); rows of excluded viewpoints are inf.
    """

    distance: np.ndarray  # [V, V] float64 metres, inf when unreachable or excluded
    next_hop: np.ndarray  # [V, V] int64 first hop of a shortest path i -> j (i when i == j)
    hops: np.ndarray  # [V, V] int64 hops on that path (-1 when unreachable)

    def path(self, start: int, goal: int) -> list[int]:
        out = [start]
        while out[-1] != goal:
            out.append(int(self.next_hop[out[-1], goal]))
        return out


def shortest_routes(graph: NavGraph) -> Routes:
    """All-pairs shortest paths over the included graph, with 3-D edge lengths."""
    n = graph.num_viewpoints
    inc = np.flatnonzero(graph.included)
    edges = graph.edges()
    lengths = np.linalg.norm(graph.positions[edges[:, 0]] - graph.positions[edges[:, 1]], axis=-1)
    local = np.full(n, -1, dtype=np.int64)
    local[inc] = np.arange(len(inc))
    dist_local = all_pairs_shortest_paths(len(inc), local[edges], lengths)
    dist = np.full((n, n), np.inf)
    dist[np.ix_(inc, inc)] = dist_local
    step = np.full((n, n), np.inf)
    step[edges[:, 0], edges[:, 1]] = lengths
    step[edges[:, 1], edges[:, 0]] = lengths
    via = step[:, :, None] + dist[None, :, :]  # [i, k, j]: edge i -> k, then k ~> j
    next_hop = np.argmin(via, axis=1)
    reach = np.isfinite(dist)
    next_hop = np.where(reach & ~np.eye(n, dtype=bool), next_hop, np.arange(n)[:, None])
    hops = np.where(np.eye(n, dtype=bool), 0, -1)
    cols = np.arange(n)[None, :]
    for _ in range(n):
        after = hops[next_hop, cols]
        new = np.where(np.eye(n, dtype=bool), 0, np.where(reach & (after >= 0), after + 1, -1))
        if np.array_equal(new, hops):
            break
        hops = new
    return Routes(distance=dist, next_hop=next_hop, hops=hops)


@dataclasses.dataclass(frozen=True)
class PathSample:
    """One sampled path."""

    path: tuple[int, ...]  # NavGraph viewpoint indices
    heading: float  # start heading, radians, 3 decimals
    distance: float  # metres


def _places(plan: FloorPlan, graph: NavGraph, path: list[int]) -> list[int]:
    """The room of each viewpoint, counting a stairwell (all floors) as one place."""
    out = []
    for v in path:
        room = int(graph.room[v])
        out.append(-1 if plan.rooms[room].kind is RoomType.STAIRS else room)
    return out


def room_changes(plan: FloorPlan, graph: NavGraph, path: list[int]) -> int:
    places = [p for i, p in enumerate(_places(plan, graph, path)) if graph.door[path[i]] < 0]
    return sum(1 for a, b in zip(places[:-1], places[1:]) if a != b)


def sample_paths(
    rng: np.random.Generator,
    plan: FloorPlan,
    graph: NavGraph,
    routes: Routes,
    count: int,
    taken: set[tuple[int, int]],
) -> list[PathSample]:
    """Draws up to `count` new paths; `taken` (unordered endpoint pairs) is updated in place.

    Returns fewer paths only when the building runs out of eligible pairs.
    """
    lo, hi = DISTANCE_RANGE
    eligible = (routes.distance >= lo) & (routes.distance <= hi)
    groups = {h: np.argwhere(eligible & (routes.hops == h)) for h in HOP_WEIGHTS}
    out: list[PathSample] = []
    tries = 0
    while len(out) < count and tries < _MAX_TRIES_PER_PATH * count:
        tries += 1
        options = [h for h in HOP_WEIGHTS if len(groups[h])]
        if not options:
            break
        weights = np.array([HOP_WEIGHTS[h] for h in options])
        h = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        s, g = (int(v) for v in groups[h][int(rng.integers(len(groups[h])))])
        key = (min(s, g), max(s, g))
        if key in taken:
            continue
        path = routes.path(s, g)
        keep = _KEEP_BY_ROOM_CHANGES[min(room_changes(plan, graph, path), 2)]
        if rng.random() >= keep:
            continue
        taken.add(key)
        heading = round(float(rng.uniform(0.0, 2.0 * np.pi)), 3) % round(2.0 * np.pi, 3)
        out.append(PathSample(tuple(path), heading, float(routes.distance[s, g])))
    return out
