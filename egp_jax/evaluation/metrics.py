"""Navigation metrics on padded trajectories, jittable and vmappable.

Semantics are those of the official R2R evaluation (Matterport3DSimulator `tasks/R2R/eval.py`)
and of the R4R reference code (Jain et al. 2019; Ilharco et al. 2019), as fixed in docs/design.md:

* d is the shortest-path distance on the navigation graph, goal = last reference viewpoint;
* NE = d(final, goal); SR = [NE < 3.0] (strict); OE = min over the trajectory of d(p, goal),
  OSR = [OE < 3.0]; TL = sum of d over consecutive trajectory entries;
  SPL = S * L / max(TL, L) with L = d(reference start, goal);
* on the trajectory with consecutive repeats removed (P): DTW with cost d(p_i, r_j),
  nDTW = exp(-DTW / (3.0 * |R|)), SDTW = nDTW * S (S as in SR: strict, where the R4R code
  uses <=); CLS = PC * LS with PC = mean over r in R of exp(-min over p of d(p, r) / 3.0),
  EPL = PC * PL(R), LS = EPL / (EPL + |EPL - PL(P)|), PL = sum of d over consecutive entries.

Degenerate cases, which no R2R/R4R reference path reaches, are defined rather than NaN:
SPL = S when L = TL = 0; LS = 1 when EPL = PL(P) = 0; nDTW = 0 for an empty trajectory or
reference. The offline scorer (`egp_jax.evaluation.scoring`) uses the same definitions in float64.

Masks are the source of truth: entries need not be a prefix, valid ones are read in order.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from egp_jax.env.world import SimParams

__all__ = [
    "SUCCESS_DISTANCE", "SUMMARY_KEYS", "batch_metrics", "compact", "dtw", "episode_metrics", "EpisodeMetrics",
    "ndtw", "remove_repeats", "summarize",
]

SUCCESS_DISTANCE = 3.0  # metres: the success threshold, also the nDTW / CLS scale d_th
SUMMARY_KEYS = (
    "num_episodes",
    "trajectory_length",
    "nav_error",
    "oracle_error",
    "success_rate",
    "oracle_success_rate",
    "spl",
    "ndtw",
    "sdtw",
    "cls",
)


@struct.dataclass
class EpisodeMetrics:
    """One episode's scores (a batch carries a leading [B] axis on every field)."""

    nav_error: jax.Array  # [] float32 metres, d(final, goal)
    oracle_error: jax.Array  # [] float32 metres, min over the trajectory of d(p, goal)
    success: jax.Array  # [] bool nav_error < 3.0
    oracle_success: jax.Array  # [] bool oracle_error < 3.0
    trajectory_length: jax.Array  # [] float32 metres
    spl: jax.Array  # [] float32
    ndtw: jax.Array  # [] float32
    sdtw: jax.Array  # [] float32
    cls: jax.Array  # [] float32
    num_hops: jax.Array  # [] int32 moves between distinct consecutive viewpoints


def compact(values: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Moves the valid entries to the front, in order; padding repeats the last valid one.

    Args:
      values: [H] int32.
      mask: [H] bool.

    Returns:
      ([H] int32 compacted values, [H] bool prefix mask with the same count as `mask`).
    """
    h = values.shape[0]
    slot = jnp.where(mask, jnp.cumsum(mask) - 1, h)
    # Slot h is out of range: the scatter drops the invalid entries.
    packed = jnp.zeros_like(values).at[slot].set(values, mode="drop")
    count = jnp.sum(mask)
    packed_mask = jnp.arange(h) < count
    last = packed[jnp.maximum(count - 1, 0)]
    return jnp.where(packed_mask, packed, last), packed_mask


def remove_repeats(values: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The valid entries with consecutive repeats removed, compacted to a prefix.

    Args:
      values: [H] int32.
      mask: [H] bool.

    Returns:
      ([H] int32, [H] bool prefix mask).
    """
    packed, packed_mask = compact(values, mask)
    previous = jnp.concatenate([packed[:1], packed[:-1]])
    first = jnp.arange(values.shape[0]) == 0
    keep = packed_mask & (first | (packed != previous))
    return compact(packed, keep)


def _path_length(distances: jax.Array, nodes: jax.Array, prefix_mask: jax.Array) -> jax.Array:
    hop = distances[nodes[:-1], nodes[1:]]
    return jnp.sum(jnp.where(prefix_mask[1:], hop, 0.0))


def _dtw(cost: jax.Array, num_rows: jax.Array, num_cols: jax.Array) -> jax.Array:
    """DTW over a [H, P] cost matrix read on its first rows x cols, by anti-diagonals.

    Cell D[i, j] (1-based, D[0, 0] = 0, inf elsewhere on the border) is
    cost[i-1, j-1] + min(D[i-1, j], D[i, j-1], D[i-1, j-1]), the same sums as the reference
    code. Diagonal k = i + j holds D[i, k - i] at slot i, so one scan step computes a whole
    diagonal from the previous two: H + P sequential steps of [H + 1]-wide work. Cells beyond
    the valid rows / columns are computed but never feed D[num_rows, num_cols].
    """
    h, p = cost.shape
    rows = jnp.arange(h + 1)
    inf = jnp.asarray(jnp.inf, cost.dtype)
    padded = jnp.pad(cost, ((1, 0), (1, 0)), constant_values=inf)  # [H+1, P+1], padded[i, j] = cost[i-1, j-1]
    diag0 = jnp.where(rows == 0, 0.0, inf).astype(cost.dtype)  # k = 0: D[0, 0]
    diag1 = jnp.full((h + 1,), inf, cost.dtype)  # k = 1: D[0, 1], D[1, 0]
    target = num_rows + num_cols

    def step(carry, k):
        prev2, prev1, found = carry
        cols = k - rows
        inside = (rows >= 1) & (cols >= 1) & (cols <= p)
        up = jnp.concatenate([jnp.full((1,), inf, cost.dtype), prev1[:-1]])  # D[i-1, j]
        diag = jnp.concatenate([jnp.full((1,), inf, cost.dtype), prev2[:-1]])  # D[i-1, j-1]
        best = jnp.minimum(jnp.minimum(up, prev1), diag)  # prev1[i] is D[i, j-1]
        c = padded[rows, jnp.clip(cols, 0, p)]
        current = jnp.where(inside, c + best, inf)
        found = jnp.where(k == target, current[num_rows], found)
        return (prev1, current, found), None

    (_, _, value), _ = jax.lax.scan(step, (diag0, diag1, inf), jnp.arange(2, h + p + 1))
    return value


def dtw(
    distances: jax.Array,
    trajectory: jax.Array,
    trajectory_mask: jax.Array,
    reference: jax.Array,
    reference_mask: jax.Array,
) -> jax.Array:
    """Dynamic time warping distance between a trajectory (repeats removed) and a reference.

    Args:
      distances: [V, V] float32 shortest-path metres.
      trajectory: [H] int32 viewpoints; consecutive repeats are removed first.
      trajectory_mask: [H] bool.
      reference: [P] int32 viewpoints, used as given.
      reference_mask: [P] bool.

    Returns:
      [] float32, inf when either sequence is empty.
    """
    traj, traj_mask = remove_repeats(trajectory, trajectory_mask)
    ref, ref_mask = compact(reference, reference_mask)
    cost = distances[traj[:, None], ref[None, :]]
    return _dtw(cost, jnp.sum(traj_mask), jnp.sum(ref_mask))


def ndtw(
    distances: jax.Array,
    trajectory: jax.Array,
    trajectory_mask: jax.Array,
    reference: jax.Array,
    reference_mask: jax.Array,
) -> jax.Array:
    """Normalised DTW, exp(-DTW / (3.0 * |R|)), on the trajectory with repeats removed.

    Cheap enough to vmap over candidate routes: O(H * P) work in H + P scan steps.

    Args:
      distances: [V, V] float32 shortest-path metres.
      trajectory: [H] int32.
      trajectory_mask: [H] bool.
      reference: [P] int32.
      reference_mask: [P] bool.

    Returns:
      [] float32 in [0, 1]; 0 when either sequence is empty.
    """
    value = dtw(distances, trajectory, trajectory_mask, reference, reference_mask)
    num_ref = jnp.sum(reference_mask)
    ok = jnp.isfinite(value) & (num_ref > 0)
    scale = SUCCESS_DISTANCE * jnp.maximum(num_ref, 1).astype(value.dtype)
    return jnp.where(ok, jnp.exp(-jnp.where(ok, value, 0.0) / scale), 0.0)


def episode_metrics(
    distances: jax.Array,
    trajectory: jax.Array,
    trajectory_mask: jax.Array,
    path: jax.Array,
    path_mask: jax.Array,
    has_reference: jax.Array | None = None,
) -> EpisodeMetrics:
    """All metrics of one episode (jittable, vmap over episodes).

    Args:
      distances: [V, V] float32 shortest-path metres of the episode's scan.
      trajectory: [H] int32 every viewpoint the agent stood at, start first.
      trajectory_mask: [H] bool, at least one entry.
      path: [P] int32 reference path; its last valid entry is the goal.
      path_mask: [P] bool, at least one entry.
      has_reference: [] bool; where False every score is 0 (num_hops is still counted).

    Returns:
      EpisodeMetrics with [] fields.
    """
    dtype = distances.dtype
    traj, traj_mask = remove_repeats(trajectory, trajectory_mask)
    ref, ref_mask = compact(path, path_mask)
    num_traj = jnp.sum(traj_mask)
    num_ref = jnp.sum(ref_mask)
    goal = ref[jnp.maximum(num_ref - 1, 0)]
    final = traj[jnp.maximum(num_traj - 1, 0)]

    to_goal = distances[traj, goal]  # [H]
    nav_error = distances[final, goal]
    oracle_error = jnp.min(jnp.where(traj_mask, to_goal, jnp.inf))
    success = nav_error < SUCCESS_DISTANCE
    oracle_success = oracle_error < SUCCESS_DISTANCE

    trajectory_length = _path_length(distances, traj, traj_mask)
    shortest = distances[ref[0], goal]
    longest = jnp.maximum(trajectory_length, shortest)
    safe = jnp.where(longest > 0, longest, 1.0)
    spl_value = jnp.where(longest > 0, shortest / safe, 1.0)
    spl = jnp.where(success, spl_value, 0.0)

    cost = distances[traj[:, None], ref[None, :]]  # [H, P]
    dtw_value = _dtw(cost, num_traj, num_ref)
    ok = jnp.isfinite(dtw_value) & (num_ref > 0)
    scale = SUCCESS_DISTANCE * jnp.maximum(num_ref, 1).astype(dtype)
    ndtw_value = jnp.where(ok, jnp.exp(-jnp.where(ok, dtw_value, 0.0) / scale), 0.0)
    sdtw = jnp.where(success, ndtw_value, 0.0)

    nearest = jnp.min(jnp.where(traj_mask[:, None], cost, jnp.inf), axis=0)  # [P]
    covered = jnp.where(ref_mask, jnp.exp(-nearest / SUCCESS_DISTANCE), 0.0)
    coverage = jnp.sum(covered) / jnp.maximum(num_ref, 1).astype(dtype)
    expected = coverage * _path_length(distances, ref, ref_mask)
    denominator = expected + jnp.abs(expected - trajectory_length)
    safe_den = jnp.where(denominator > 0, denominator, 1.0)
    length_score = jnp.where(denominator > 0, expected / safe_den, 1.0)
    cls = coverage * length_score

    keep = jnp.ones((), bool) if has_reference is None else jnp.asarray(has_reference, bool)
    zero = jnp.zeros((), dtype)
    return EpisodeMetrics(
        nav_error=jnp.where(keep, nav_error, zero),
        oracle_error=jnp.where(keep, oracle_error, zero),
        success=success & keep,
        oracle_success=oracle_success & keep,
        trajectory_length=jnp.where(keep, trajectory_length, zero),
        spl=jnp.where(keep, spl, zero),
        ndtw=jnp.where(keep, ndtw_value, zero),
        sdtw=jnp.where(keep, sdtw, zero),
        cls=jnp.where(keep, cls, zero),
        num_hops=jnp.maximum(num_traj - 1, 0).astype(jnp.int32),
    )


def batch_metrics(
    sim_params: SimParams,
    scan: jax.Array,
    trajectory: jax.Array,
    trajectory_mask: jax.Array,
    path: jax.Array,
    path_mask: jax.Array,
    has_reference: jax.Array | None = None,
) -> EpisodeMetrics:
    """`episode_metrics` over a batch, each episode on its own scan's distances (jittable).

    Args:
      sim_params: the World tables; `distances[scan]` is gathered per episode.
      scan: [B] int32.
      trajectory: [B, H] int32.
      trajectory_mask: [B, H] bool.
      path: [B, P] int32.
      path_mask: [B, P] bool.
      has_reference: [B] bool or None.

    Returns:
      EpisodeMetrics with [B] fields.
    """
    keep = jnp.ones(scan.shape, bool) if has_reference is None else has_reference

    def one(s, traj, traj_mask, ref, ref_mask, k):
        return episode_metrics(sim_params.distances[s], traj, traj_mask, ref, ref_mask, k)

    return jax.vmap(one)(scan, trajectory, trajectory_mask, path, path_mask, keep)


def summarize(metrics: EpisodeMetrics, valid_mask: jax.Array | np.ndarray | None = None) -> dict[str, float]:
    """Means over the valid episodes, with the scorer's keys (not jittable: Python floats).

    Args:
      metrics: EpisodeMetrics with [B] fields.
      valid_mask: [B] bool episodes to count (e.g. `has_reference`, or real rows of a padded
        batch); None counts all.

    Returns:
      `SUMMARY_KEYS` -> value; rates as fractions; 0.0 means when no episode is valid.
    """
    n = int(np.asarray(metrics.nav_error).shape[0])
    valid = np.ones(n, bool) if valid_mask is None else np.asarray(valid_mask, bool)
    count = int(valid.sum())

    def mean(x) -> float:
        x = np.asarray(x, np.float64)
        return float(np.sum(np.where(valid, x, 0.0)) / max(count, 1))

    return {
        "num_episodes": count,
        "trajectory_length": mean(metrics.trajectory_length),
        "nav_error": mean(metrics.nav_error),
        "oracle_error": mean(metrics.oracle_error),
        "success_rate": mean(metrics.success),
        "oracle_success_rate": mean(metrics.oracle_success),
        "spl": mean(metrics.spl),
        "ndtw": mean(metrics.ndtw),
        "sdtw": mean(metrics.sdtw),
        "cls": mean(metrics.cls),
    }
