"""Tests for egp_jax.evaluation.metrics: hand-computed values, a plain DTW reference, masks and padding."""
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egp_jax.env.world import ScanGraph, World
from egp_jax.evaluation.metrics import (
    SUMMARY_KEYS,
    EpisodeMetrics,
    batch_metrics,
    compact,
    dtw,
    episode_metrics,
    ndtw,
    remove_repeats,
    summarize,
)

E = math.exp


def _line_world(n=8):
    """Viewpoints 0..n-1 on a line, unit edges: d(i, j) = |i - j|."""
    positions = np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=1)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    return World.from_graphs([ScanGraph("line", tuple(f"v{i}" for i in range(n)), positions, np.zeros(n), edges)])


def _pad(values, size, fill):
    out = np.full(size, fill, np.int32)
    out[: len(values)] = values
    return out, np.arange(size) < len(values)


_metrics_fn = jax.jit(episode_metrics)

REF = [0, 1, 2, 3]
# Hand-computed on the line graph with reference 0-1-2-3 (goal 3, L = 3, PL(R) = 3).
# Columns: trajectory, TL, NE, OE, SR, OSR, SPL, nDTW, CLS, hops.
_PC_STOP = (1 + E(-1 / 3) + E(-2 / 3) + E(-1)) / 4
_PC_SHORT = (3 + E(-1 / 3)) / 4
HAND_CASES = [
    # Exact reference.
    ([0, 1, 2, 3], 3.0, 0.0, 0.0, 1, 1, 1.0, 1.0, 1.0, 3),
    # Stop at the start: NE = 3.0 is not a success (strict <). DTW = 0+1+2+3 = 6; LS = 1/2.
    ([0], 0.0, 3.0, 3.0, 0, 0, 0.0, E(-6 / 12), _PC_STOP / 2, 0),
    # A repeat is removed before DTW/CLS; stops 1 m short: SPL = 3 / max(2, 3); DTW = 1.
    ([0, 1, 1, 2], 2.0, 1.0, 1.0, 1, 1, 1.0, E(-1 / 12),
     _PC_SHORT * (3 * _PC_SHORT) / (3 * _PC_SHORT + abs(3 * _PC_SHORT - 2)), 2),
    # Overshoot and come back: SPL = 3/5, DTW = 1 (the extra 2 on 3), CLS = 1 * 3 / (3 + 2).
    ([0, 1, 2, 3, 2, 3], 5.0, 0.0, 0.0, 1, 1, 0.6, E(-1 / 12), 0.6, 5),
    # Walk past the goal to 6: NE = 3 fails, OSR holds; DTW = 1 + 2 + 3; CLS = 3 / (3 + 3).
    ([0, 1, 2, 3, 4, 5, 6], 6.0, 3.0, 0.0, 0, 1, 0.0, E(-6 / 12), 0.5, 6),
    # Back and forth: DTW = 2 (0 on r1 or 1 on r0, then 2 on r3).
    ([0, 1, 0, 1, 2], 4.0, 1.0, 1.0, 1, 1, 0.75, E(-2 / 12),
     _PC_SHORT * (3 * _PC_SHORT) / (3 * _PC_SHORT + abs(3 * _PC_SHORT - 4)), 4),
]


@pytest.mark.parametrize("traj, tl, ne, oe, sr, osr, spl, ndtw_value, cls_value, hops", HAND_CASES)
def test_hand_computed_line_graph(traj, tl, ne, oe, sr, osr, spl, ndtw_value, cls_value, hops):
    world = _line_world()
    distances = world.sim_params().distances[0]
    t, tm = _pad(traj, 10, 0)
    r, rm = _pad(REF, 6, 3)
    m = _metrics_fn(distances, t, tm, r, rm)
    got = [m.trajectory_length, m.nav_error, m.oracle_error, m.success, m.oracle_success, m.spl, m.ndtw, m.cls]
    expected = [tl, ne, oe, sr, osr, spl, ndtw_value, cls_value]
    np.testing.assert_allclose(np.array(got, np.float64), expected, atol=1e-6)
    np.testing.assert_allclose(float(m.sdtw), ndtw_value * sr, atol=1e-6)
    assert int(m.num_hops) == hops
    assert m.success.dtype == jnp.bool_ and m.num_hops.dtype == jnp.int32
    np.testing.assert_allclose(float(ndtw(distances, t, tm, r, rm)), ndtw_value, atol=1e-6)


def test_success_threshold_is_strict():
    # Two viewpoints 2.999 m and 3.0 m from the goal.
    positions = np.array([[0.0, 0, 0], [0.001, 0, 0], [3.0, 0, 0]])
    graph = ScanGraph("s", ("a", "b", "g"), positions, np.zeros(3), np.array([[0, 1], [1, 2]]))
    distances = World.from_graphs([graph]).sim_params().distances[0]
    r, rm = _pad([0, 1, 2], 3, 2)
    for traj, expected in (([0, 1], True), ([0, 1, 0], False), ([0], False)):
        m = _metrics_fn(distances, *_pad(traj, 4, 0), r, rm)
        assert bool(m.success) == expected and bool(m.oracle_success) == (len(traj) > 1), traj


def _plain_dtw(cost):
    n, m = cost.shape
    table = np.full((n + 1, m + 1), np.inf)
    table[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            table[i, j] = cost[i - 1, j - 1] + min(table[i - 1, j], table[i, j - 1], table[i - 1, j - 1])
    return table[n, m]


def test_dtw_matches_plain_dynamic_program():
    """Any cost table (not only metric ones), any lengths, inside one padded shape."""
    rng = np.random.default_rng(0)
    v, h, p = 9, 7, 5
    fn = jax.jit(dtw)
    for _ in range(25):
        distances = rng.uniform(0.0, 5.0, (v, v)).astype(np.float32)
        n, m = rng.integers(1, h + 1), rng.integers(1, p + 1)
        traj = rng.integers(0, v, n)
        keep = np.concatenate([[True], traj[1:] != traj[:-1]])
        ref = rng.integers(0, v, m)
        t, tm = _pad(traj, h, 0)
        r, rm = _pad(ref, p, 0)
        expected = _plain_dtw(distances[np.ix_(traj[keep], ref)].astype(np.float64))
        np.testing.assert_allclose(float(fn(distances, t, tm, r, rm)), expected, rtol=1e-6)


def test_empty_sequences():
    distances = jnp.ones((3, 3))
    t = jnp.zeros(4, jnp.int32)
    assert math.isinf(float(dtw(distances, t, jnp.zeros(4, bool), t, jnp.ones(4, bool))))
    assert float(ndtw(distances, t, jnp.ones(4, bool), t, jnp.zeros(4, bool))) == 0.0


def test_compact_and_remove_repeats_with_scattered_masks():
    values = jnp.array([5, 9, 5, 5, 7, 7, 2], jnp.int32)
    mask = jnp.array([True, False, True, True, False, True, True])
    packed, packed_mask = compact(values, mask)
    assert packed.tolist() == [5, 5, 5, 7, 2, 2, 2] and packed_mask.tolist() == [1, 1, 1, 1, 1, 0, 0]
    unique, unique_mask = remove_repeats(values, mask)
    assert unique[: int(unique_mask.sum())].tolist() == [5, 7, 2] and unique_mask.tolist() == [1, 1, 1, 0, 0, 0, 0]


def test_masks_not_padding_decide():
    """More padding, other padding values and scattered masks leave every score unchanged."""
    distances = _line_world().sim_params().distances[0]
    traj, ref = [0, 1, 1, 2, 1, 2, 3, 4], [0, 1, 2, 3]
    base = _metrics_fn(distances, *_pad(traj, 8, 0), *_pad(ref, 4, 3))
    t = np.array([6, 0, 6, 1, 1, 6, 2, 1, 2, 3, 4, 6], np.int32)
    tm = t != 6
    r = np.array([7, 0, 1, 7, 2, 3, 7, 7], np.int32)
    rm = r != 7
    other = _metrics_fn(distances, t, tm, r, rm)
    chex.assert_trees_all_close(base, other, atol=1e-6)


def test_no_reference_gives_zero_scores():
    distances = _line_world().sim_params().distances[0]
    t, tm = _pad([2, 3], 4, 0)
    r, rm = _pad([2], 4, 2)
    m = _metrics_fn(distances, t, tm, r, rm, jnp.array(False))
    assert float(m.ndtw) == 0 and not bool(m.success) and float(m.trajectory_length) == 0
    assert int(m.num_hops) == 1


def _random_world(rng, sizes):
    graphs = []
    for s, n in enumerate(sizes):
        positions = rng.uniform(0.0, 6.0, (n, 3)) * np.array([1.0, 1.0, 0.2])
        order = rng.permutation(n)
        tree = [(order[k], order[rng.integers(k)]) for k in range(1, n)]
        extra = [tuple(rng.choice(n, 2, replace=False)) for _ in range(n // 2)]
        edges = {(min(a, b), max(a, b)) for a, b in tree + extra}
        graphs.append(ScanGraph(f"s{s}", tuple(f"s{s}v{i}" for i in range(n)), positions, np.zeros(n),
                                np.array(sorted(edges), np.int64)))
    return World.from_graphs(graphs)


def _random_walk(rng, world, s, start, length):
    walk = [start]
    for _ in range(length):
        row = world.neighbors[s, walk[-1]][world.neighbor_mask[s, walk[-1]]]
        walk.append(walk[-1] if rng.random() < 0.15 else int(rng.choice(row)))
    return walk


def test_batch_metrics_agree_with_the_float64_scorer():
    """The jitted batch metrics equal the offline scorer on random trajectories (1e-5)."""
    from egp_jax.evaluation.scoring import score_episode

    rng = np.random.default_rng(1)
    world = _random_world(rng, [9, 14, 6])
    sim_params = world.sim_params()
    b, h, p = 24, 16, 8
    scan = rng.integers(0, world.num_scans, b)
    trajs, refs = [], []
    for s in scan:
        n = int(world.num_viewpoints[s])
        ref = [x for x in _random_walk(rng, world, s, int(rng.integers(n)), int(rng.integers(1, p)))]
        ref = [v for k, v in enumerate(ref) if k == 0 or v != ref[k - 1]]
        trajs.append(_random_walk(rng, world, s, ref[0], int(rng.integers(0, h))))
        refs.append(ref)
    t, tm = map(np.stack, zip(*[_pad(x, h, 0) for x in trajs]))
    r, rm = map(np.stack, zip(*[_pad(x, p, x[-1]) for x in refs]))
    fn = jax.jit(chex.assert_max_traces(batch_metrics, n=1))
    got = fn(sim_params, jnp.asarray(scan, jnp.int32), t, tm, r, rm)
    fn(sim_params, jnp.asarray(scan, jnp.int32), t, tm, r, rm)
    chex.assert_shape(got.ndtw, (b,))
    for k in range(b):
        expected = score_episode(world.distances[scan[k]], trajs[k], refs[k])
        for key, value in expected.items():
            value_got = float(getattr(got, key)[k])
            np.testing.assert_allclose(value_got, float(value), rtol=1e-5, atol=1e-5, err_msg=key)


def test_summarize_counts_only_valid_episodes():
    ones = jnp.ones(3)
    metrics = EpisodeMetrics(
        nav_error=jnp.array([1.0, 2.0, 9.0]), oracle_error=ones, success=jnp.array([True, False, True]),
        oracle_success=jnp.array([True, True, False]), trajectory_length=jnp.array([4.0, 6.0, 0.0]),
        spl=jnp.array([0.5, 0.0, 1.0]), ndtw=ones, sdtw=ones, cls=ones, num_hops=jnp.ones(3, jnp.int32),
    )
    summary = summarize(metrics, valid_mask=np.array([True, True, False]))
    assert tuple(summary) == SUMMARY_KEYS
    assert summary["num_episodes"] == 2
    assert summary["nav_error"] == pytest.approx(1.5) and summary["trajectory_length"] == pytest.approx(5.0)
    assert summary["success_rate"] == pytest.approx(0.5) and summary["oracle_success_rate"] == pytest.approx(1.0)
    assert summary["spl"] == pytest.approx(0.25)
    assert summarize(metrics)["num_episodes"] == 3
