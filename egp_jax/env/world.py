"""Navigation graphs: the Matterport3D connectivity reader, the padded `World` and `SimParams`.

This is the only module that reads connectivity JSON (`<scan>_connectivity.json`, a list with one
entry per viewpoint: `image_id`, `pose` 4x4 row-major with x, y, z at indices 3, 7, 11,
`included`, `visible`, `unobstructed`, `height`). The navigation graph is undirected: nodes are
the included viewpoints, edges join `unobstructed` pairs of included viewpoints, and an edge's
length is the 3-D distance between the poses' translations.

Index conventions (used everywhere in egp_jax):
  * a scan is an integer `scan` in `[0, S)`, its position in `World.scans`;
  * a viewpoint is a *local* integer in `[0, V)` within its scan, in the order of the included
    entries of the connectivity file; slots `>= num_viewpoints[scan]` are padding;
  * `neighbors[s, v, :]` lists the neighbours of `v` sorted by viewpoint id string (the order
    the Matterport3D simulator reports navigable locations in is by heading; we sort by id so
    that the table is deterministic and independent of heading), padded with `v` itself and
    masked by `neighbor_mask`.

The numpy side (`World`, `load_world`) is not jittable; `World.sim_params()` turns it into the
`SimParams` pytree that the jitted simulator, metrics and models read.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from egp_jax.errors import DataError

__all__ = [
    "MAX_DEGREE", "UNREACHABLE", "all_pairs_shortest_paths", "available_scans", "connectivity_path", "FeatureTable",
    "load_world", "read_connectivity", "ScanGraph", "SimParams", "World",
]

MAX_DEGREE = 16  # the largest degree a World accepts (the real maximum is 13)
UNREACHABLE = 1.0e6  # metres; the finite stand-in for "no path" in SimParams.distances


@dataclasses.dataclass(frozen=True)
class ScanGraph:
    """One scan's navigation graph as read from its connectivity file (numpy, not jittable)."""

    scan: str
    viewpoint_ids: tuple[str, ...]  # [V_s] included viewpoints, file order
    positions: np.ndarray  # [V_s, 3] float64
    heights: np.ndarray  # [V_s] float64 camera height above the floor
    edges: np.ndarray  # [num_edges, 2] int64, i < j, undirected

    @property
    def num_viewpoints(self) -> int:
        return len(self.viewpoint_ids)


def read_connectivity(path: str | pathlib.Path) -> ScanGraph:
    """Reads one `<scan>_connectivity.json` file.

    Args:
      path: the file; the scan name is taken from the file name.

    Returns:
      The scan's graph over its included viewpoints.

    Raises:
      DataError: malformed JSON or an entry without the fields of the format.
    """
    path = pathlib.Path(path)
    scan = path.name.removesuffix("_connectivity.json")
    try:
        entries = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: cannot read connectivity JSON: {err}") from err
    if not isinstance(entries, list) or not entries:
        raise DataError(f"{path}: expected a non-empty list of viewpoint entries")
    n = len(entries)
    try:
        included = np.array([bool(e["included"]) for e in entries])
        poses = np.array([e["pose"] for e in entries], dtype=np.float64)
        unobstructed = np.array([e["unobstructed"] for e in entries], dtype=bool)
        heights = np.array([float(e.get("height", 0.0)) for e in entries])
        ids = [str(e["image_id"]) for e in entries]
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(f"{path}: malformed viewpoint entry ({type(err).__name__}: {err})") from err
    if poses.shape != (n, 16):
        raise DataError(f"{path}: every pose must have 16 numbers, got array of shape {poses.shape}")
    if unobstructed.shape != (n, n):
        raise DataError(f"{path}: every 'unobstructed' list must have {n} entries")
    if len(set(ids)) != n:
        raise DataError(f"{path}: duplicate image_id entries")
    keep = np.flatnonzero(included)
    positions = poses[keep][:, [3, 7, 11]]
    sub = unobstructed[np.ix_(keep, keep)]
    sub = sub | sub.T  # the files are symmetric; make sure, as the official loader treats it undirected
    np.fill_diagonal(sub, False)
    i, j = np.nonzero(np.triu(sub))
    return ScanGraph(
        scan=scan,
        viewpoint_ids=tuple(ids[k] for k in keep),
        positions=positions,
        heights=heights[keep],
        edges=np.stack([i, j], axis=1).astype(np.int64),
    )


def all_pairs_shortest_paths(num_nodes: int, edges: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Exact all-pairs shortest-path lengths (Floyd-Warshall, float64, vectorised over rows).

    Gives the same distances as the official evaluation's Dijkstra over the same edge lengths
    (up to float64 summation order, far below 1e-9 m).

    Returns:
      [num_nodes, num_nodes] float64, `np.inf` where no path exists.
    """
    dist = np.full((num_nodes, num_nodes), np.inf)
    np.fill_diagonal(dist, 0.0)
    if len(edges):
        dist[edges[:, 0], edges[:, 1]] = lengths
        dist[edges[:, 1], edges[:, 0]] = lengths
    for k in range(num_nodes):
        np.minimum(dist, dist[:, k : k + 1] + dist[k : k + 1, :], out=dist)
    return dist


@dataclasses.dataclass(frozen=True)
class World:
    """Many scans padded to one viewpoint capacity V (numpy, not jittable).

    Build with `load_world` or `World.from_graphs`; `sim_params()` gives the jittable tables.
    """

    scans: tuple[str, ...]  # [S]
    viewpoint_ids: tuple[tuple[str, ...], ...]  # [S][V_s]
    num_viewpoints: np.ndarray  # [S] int32
    positions: np.ndarray  # [S, V, 3] float64, zeros on padding
    heights: np.ndarray  # [S, V] float64
    neighbors: np.ndarray  # [S, V, D] int32, padded with the viewpoint itself
    neighbor_mask: np.ndarray  # [S, V, D] bool
    distances: np.ndarray  # [S, V, V] float64 shortest-path metres, inf when unreachable

    @property
    def num_scans(self) -> int:
        return len(self.scans)

    @property
    def max_viewpoints(self) -> int:
        return int(self.positions.shape[1])

    @property
    def viewpoint_mask(self) -> np.ndarray:
        """[S, V] bool: which slots are real viewpoints."""
        return np.arange(self.max_viewpoints)[None, :] < self.num_viewpoints[:, None]

    def scan_index(self, scan: str) -> int:
        """Index of `scan`; raises DataError naming the known scans' count when missing."""
        try:
            return self._scan_lookup()[scan]
        except KeyError:
            raise DataError(
                f"scan {scan!r} has no connectivity graph in this world ({self.num_scans} scans loaded)"
            ) from None

    def viewpoint_index(self, scan: str | int, viewpoint: str) -> int:
        """Local index of `viewpoint` in `scan`; raises DataError when it is not in the graph."""
        s = scan if isinstance(scan, int) else self.scan_index(scan)
        try:
            return self._viewpoint_lookup()[s][viewpoint]
        except KeyError:
            raise DataError(
                f"viewpoint {viewpoint!r} is not an included viewpoint of scan {self.scans[s]!r}"
            ) from None

    def _scan_lookup(self) -> dict[str, int]:
        cache = self.__dict__.get("_scan_lookup_cache")
        if cache is None:
            cache = {name: i for i, name in enumerate(self.scans)}
            object.__setattr__(self, "_scan_lookup_cache", cache)
        return cache

    def _viewpoint_lookup(self) -> list[dict[str, int]]:
        cache = self.__dict__.get("_viewpoint_lookup_cache")
        if cache is None:
            cache = [{vp: i for i, vp in enumerate(ids)} for ids in self.viewpoint_ids]
            object.__setattr__(self, "_viewpoint_lookup_cache", cache)
        return cache

    def next_hops(self) -> np.ndarray:
        """[S, V, V] int32: the neighbour of `i` that starts a shortest path to `j` (`i` itself
        when `i == j` or `j` is unreachable). Ties break towards the lowest neighbour slot."""
        s_, v_, d_ = self.neighbors.shape
        lengths = np.linalg.norm(
            self.positions[np.arange(s_)[:, None, None], self.neighbors] - self.positions[:, :, None, :],
            axis=-1,
        )  # [S, V, D]
        # cost[s, i, k, j] = len(i, n_k) + dist(n_k, j)
        out = np.empty((s_, v_, v_), dtype=np.int32)
        for s in range(s_):
            via = lengths[s][:, :, None] + self.distances[s][self.neighbors[s]]  # [V, D, V]
            via = np.where(self.neighbor_mask[s][:, :, None], via, np.inf)
            best = np.argmin(via, axis=1)  # [V, V]
            hop = np.take_along_axis(self.neighbors[s], best, axis=1)  # [V, V]
            stay = ~np.isfinite(self.distances[s]) | np.eye(v_, dtype=bool)
            out[s] = np.where(stay, np.arange(v_)[:, None], hop)
        return out

    @classmethod
    def from_graphs(
        cls, graphs: Sequence[ScanGraph], max_viewpoints: int | None = None, max_degree: int | None = None
    ) -> "World":
        """Pads scan graphs to one capacity and computes their shortest-path tables.

        Args:
          graphs: one per scan.
          max_viewpoints: the capacity V; by default the largest scan's size.
          max_degree: the neighbour-table width D; by default the largest degree in `graphs`
            (13 on the real R2R scans), which also bounds the agent's graph
            (`graph.default_capacity`), so no slot is wider than the data needs.

        Raises:
          DataError: a scan larger than `max_viewpoints`, or a degree above `max_degree` or
            MAX_DEGREE.
        """
        if not graphs:
            raise DataError("a World needs at least one scan")
        v_cap = max(g.num_viewpoints for g in graphs) if max_viewpoints is None else max_viewpoints
        adjacencies = []
        for g in graphs:
            adjacency: list[list[int]] = [[] for _ in range(g.num_viewpoints)]
            for a, b in g.edges:
                adjacency[a].append(int(b))
                adjacency[b].append(int(a))
            adjacencies.append(adjacency)
        limit = MAX_DEGREE if max_degree is None else min(max_degree, MAX_DEGREE)
        for g, adjacency in zip(graphs, adjacencies):
            for v, nbrs in enumerate(adjacency):
                if len(nbrs) > limit:
                    raise DataError(
                        f"scan {g.scan!r} viewpoint {g.viewpoint_ids[v]!r} has degree {len(nbrs)} > {limit}"
                    )
        if max_degree is None:
            max_degree = max([1] + [len(nbrs) for adjacency in adjacencies for nbrs in adjacency])
        s_ = len(graphs)
        positions = np.zeros((s_, v_cap, 3))
        heights = np.zeros((s_, v_cap))
        neighbors = np.tile(np.arange(v_cap, dtype=np.int32)[None, :, None], (s_, 1, max_degree))
        neighbor_mask = np.zeros((s_, v_cap, max_degree), dtype=bool)
        distances = np.full((s_, v_cap, v_cap), np.inf)
        for s, (g, adjacency) in enumerate(zip(graphs, adjacencies)):
            n = g.num_viewpoints
            if n > v_cap:
                raise DataError(f"scan {g.scan!r} has {n} viewpoints, above the capacity {v_cap}")
            positions[s, :n] = g.positions
            heights[s, :n] = g.heights
            for v, nbrs in enumerate(adjacency):
                nbrs = sorted(nbrs, key=lambda k: g.viewpoint_ids[k])
                neighbors[s, v, : len(nbrs)] = nbrs
                neighbor_mask[s, v, : len(nbrs)] = True
            lengths = np.linalg.norm(g.positions[g.edges[:, 0]] - g.positions[g.edges[:, 1]], axis=-1)
            distances[s, :n, :n] = all_pairs_shortest_paths(n, g.edges, lengths)
        return cls(
            scans=tuple(g.scan for g in graphs),
            viewpoint_ids=tuple(g.viewpoint_ids for g in graphs),
            num_viewpoints=np.array([g.num_viewpoints for g in graphs], dtype=np.int32),
            positions=positions,
            heights=heights,
            neighbors=neighbors,
            neighbor_mask=neighbor_mask,
            distances=distances,
        )

    def sim_params(self, features: "FeatureTable | None" = None) -> "SimParams":
        """The jittable tables (float32) for the simulator, metrics and models.

        Args:
          features: per-viewpoint view features aligned to this world (see
            `egp_jax.env.features`); None gives the "no vision" setting (F = 0).
        """
        if features is None:
            feature_rows = np.zeros((self.num_scans, self.max_viewpoints), dtype=np.int32)
            table = np.zeros((1, 36, 0), dtype=np.float32)
        else:
            feature_rows, table = features.rows, features.table
            if feature_rows.shape != (self.num_scans, self.max_viewpoints):
                raise DataError(
                    f"feature rows have shape {feature_rows.shape}, the world needs "
                    f"{(self.num_scans, self.max_viewpoints)}: build the features for this world"
                )
        distances = np.where(np.isfinite(self.distances), self.distances, UNREACHABLE)
        return SimParams(
            positions=jnp.asarray(self.positions, jnp.float32),
            viewpoint_mask=jnp.asarray(self.viewpoint_mask),
            neighbors=jnp.asarray(self.neighbors, jnp.int32),
            neighbor_mask=jnp.asarray(self.neighbor_mask),
            distances=jnp.asarray(distances, jnp.float32),
            next_hop=jnp.asarray(self.next_hops(), jnp.int32),
            feature_rows=jnp.asarray(feature_rows, jnp.int32),
            features=jnp.asarray(table, jnp.float32),
        )


@dataclasses.dataclass(frozen=True)
class FeatureTable:
    """Per-view image features aligned to a World (numpy, built by `egp_jax.env.features`)."""

    rows: np.ndarray  # [S, V] int32 row of `table` for each (scan, viewpoint); 0 on padding
    table: np.ndarray  # [R, 36, F] float32, views in simulator order 12 * elevation + heading


@struct.dataclass
class SimParams:
    """World tables for the jitted simulator, metrics and models (float32, read-only).

    S scans, V viewpoint slots, D neighbour slots (the largest degree), R feature rows, F feature size.
    """

    positions: jax.Array  # [S, V, 3] float32
    viewpoint_mask: jax.Array  # [S, V] bool
    neighbors: jax.Array  # [S, V, D] int32, local viewpoint indices, padded with self
    neighbor_mask: jax.Array  # [S, V, D] bool
    distances: jax.Array  # [S, V, V] float32 shortest-path metres, UNREACHABLE when none
    next_hop: jax.Array  # [S, V, V] int32 first hop of a shortest path i -> j (i when i == j)
    feature_rows: jax.Array  # [S, V] int32 row of `features`
    features: jax.Array  # [R, 36, F] float32

    @property
    def feature_size(self) -> int:
        return int(self.features.shape[-1])

    @property
    def max_viewpoints(self) -> int:
        return int(self.positions.shape[1])

    @property
    def max_degree(self) -> int:
        return int(self.neighbors.shape[2])


def connectivity_path(connectivity_dir: str | pathlib.Path, scan: str) -> pathlib.Path:
    return pathlib.Path(connectivity_dir) / f"{scan}_connectivity.json"


def available_scans(connectivity_dir: str | pathlib.Path) -> list[str]:
    """Scan names with a connectivity file in `connectivity_dir`, sorted."""
    d = pathlib.Path(connectivity_dir)
    if not d.is_dir():
        raise DataError(f"{d}: connectivity directory not found")
    return sorted(p.name.removesuffix("_connectivity.json") for p in d.glob("*_connectivity.json"))


def load_world(
    connectivity_dir: str | pathlib.Path,
    scans: Iterable[str] | None = None,
    max_viewpoints: int | None = None,
) -> World:
    """Reads the connectivity graphs of `scans` (default: every file in the directory).

    Not jittable. Loading all 90 real scans with their distance tables takes a few seconds.

    Raises:
      DataError: a scan without a connectivity file (naming the file), or a malformed file.
    """
    names = available_scans(connectivity_dir) if scans is None else sorted(set(scans))
    graphs = []
    for name in names:
        path = connectivity_path(connectivity_dir, name)
        if not path.is_file():
            raise DataError(f"scan {name!r} has no connectivity file: {path} does not exist")
        graphs.append(read_connectivity(path))
    return World.from_graphs(graphs, max_viewpoints=max_viewpoints)
