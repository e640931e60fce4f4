"""Simulator properties: only neighbour moves, headings, angle features, padding invariance."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egp_jax.env import simulator
from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.world import FeatureTable, ScanGraph, World


def _graph(name, positions, edges):
    positions = np.asarray(positions, dtype=np.float64)
    return ScanGraph(
        scan=name,
        viewpoint_ids=tuple(f"{name}_{i:02d}" for i in range(len(positions))),
        positions=positions,
        heights=np.full(len(positions), 1.5),
        edges=np.asarray(edges, dtype=np.int64).reshape(-1, 2),
    )


# A plus-shaped scan: 0 at the origin, 1 north (+y), 2 east (+x), 3 south, 4 west, 5 up a stair.
PLUS = _graph("plus", [[0, 0, 0], [0, 2, 0], [2, 0, 0], [0, -2, 0], [-2, 0, 0], [0, 2, 2]],
              [[0, 1], [0, 2], [0, 3], [0, 4], [1, 5]])
LINE = _graph("line", [[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1], [1, 2]])


def _features(world, feature_size=4):
    rows = np.zeros((world.num_scans, world.max_viewpoints), np.int32)
    tables = [np.zeros((1, 36, feature_size), np.float32)]
    k = 1
    for s in range(world.num_scans):
        for v in range(world.num_viewpoints[s]):
            rows[s, v] = k
            # feature[view] = (scan, viewpoint, view, 1) makes every lookup identifiable
            t = np.zeros((1, 36, feature_size), np.float32)
            t[0, :, 0], t[0, :, 1], t[0, :, 2], t[0, :, 3] = s, v, np.arange(36), 1.0
            tables.append(t)
            k += 1
    return FeatureTable(rows=rows, table=np.concatenate(tables))


def _episode(scan, start, heading=0.0):
    z = jnp.zeros((), jnp.int32)
    return EpisodeBatch(
        scan=jnp.int32(scan), start=jnp.int32(start), heading=jnp.float32(heading), goal=z,
        path=jnp.zeros((2,), jnp.int32), path_mask=jnp.ones((2,), bool),
        tokens=jnp.zeros((3,), jnp.int32), token_mask=jnp.ones((3,), bool), index=z,
        has_reference=jnp.ones((), bool),
    )


@pytest.fixture(scope="module")
def plus_world():
    world = World.from_graphs([PLUS, LINE])
    return world, world.sim_params(_features(world))


@pytest.mark.parametrize(
    "target, heading_deg",
    [(1, 0.0), (2, 90.0), (3, 180.0), (4, 270.0)],
)
def test_step_faces_the_neighbour(plus_world, target, heading_deg):
    _, params = plus_world
    state = simulator.step(params, simulator.reset(params, _episode(0, 0)), jnp.int32(target))
    assert bool(state.last_step_valid)
    assert int(state.viewpoint) == target
    np.testing.assert_allclose(float(state.heading), math.radians(heading_deg), atol=1e-5)
    assert int(state.num_steps) == 1


@pytest.mark.parametrize("target", [5, 0, 17])  # not adjacent, itself, out of range
def test_step_to_non_neighbour_is_a_flagged_noop(plus_world, target):
    _, params = plus_world
    state0 = simulator.reset(params, _episode(0, 0, heading=1.0))
    state = simulator.step(params, state0, jnp.int32(target))
    assert not bool(state.last_step_valid)
    assert int(state.viewpoint) == 0 and float(state.heading) == pytest.approx(1.0)
    assert int(state.num_invalid_steps) == 1 and int(state.num_steps) == 0


def test_step_after_end_is_a_noop(plus_world):
    _, params = plus_world
    state = simulator.end(simulator.reset(params, _episode(0, 0)))
    state = simulator.step(params, state, jnp.int32(1))
    assert int(state.viewpoint) == 0 and int(state.num_invalid_steps) == 1


def test_observe_candidates_views_and_angles(plus_world):
    world, params = plus_world
    # facing east (90 deg): north is 90 deg to the left, i.e. relative heading -90 deg
    obs = simulator.observe(params, simulator.reset(params, _episode(0, 0, heading=math.pi / 2)))
    mask = np.asarray(obs.candidate_mask)
    cands = np.asarray(obs.candidates)[mask]
    assert sorted(cands.tolist()) == [1, 2, 3, 4]
    angles = np.asarray(obs.candidate_angles)[mask]
    feats = np.asarray(obs.candidate_features)[mask]
    expected_view = {1: 12 + 0, 2: 12 + 3, 3: 12 + 6, 4: 12 + 9}  # level views at 0/90/180/270
    expected_rel = {1: -90.0, 2: 0.0, 3: 90.0, 4: 180.0}
    for c, a, f in zip(cands, angles, feats):
        assert f[2] == expected_view[c] and f[0] == 0 and f[1] == 0
        rel = math.radians(expected_rel[c])
        np.testing.assert_allclose(a[:32], math.sin(rel), atol=1e-5)
        np.testing.assert_allclose(a[32:64], math.cos(rel), atol=1e-5)
        np.testing.assert_allclose(a[64:96], 0.0, atol=1e-6)
        np.testing.assert_allclose(a[96:], 1.0, atol=1e-6)
    # padded candidate slots carry nothing
    assert np.all(np.asarray(obs.candidate_features)[~mask] == 0)


def test_stair_candidate_has_elevation_and_upper_view(plus_world):
    _, params = plus_world
    obs = simulator.observe(params, simulator.reset(params, _episode(0, 1)))
    mask = np.asarray(obs.candidate_mask)
    cands = np.asarray(obs.candidates)
    k = int(np.flatnonzero(mask & (cands == 5))[0])
    assert np.asarray(obs.candidate_features)[k, 2] >= 24  # the +30 degree band
    np.testing.assert_allclose(np.asarray(obs.candidate_angles)[k, 64], math.sin(math.pi / 2), atol=1e-5)


def test_padding_of_scans_never_changes_results():
    small = World.from_graphs([LINE])
    big = World.from_graphs([PLUS, LINE], max_viewpoints=40)
    ps, pb = small.sim_params(_features(small)), big.sim_params(_features(big))
    os_ = simulator.observe(ps, simulator.reset(ps, _episode(0, 1, 0.3)))
    ob = simulator.observe(pb, simulator.reset(pb, _episode(1, 1, 0.3)))
    # The neighbour table is as wide as the largest degree: LINE's 2 alone, PLUS's 4 beside it.
    assert ps.max_degree == 2 and pb.max_degree == 4
    m = np.asarray(os_.candidate_mask)
    d = m.shape[0]
    assert np.array_equal(m, np.asarray(ob.candidate_mask)[:d]) and not np.asarray(ob.candidate_mask)[d:].any()
    for name in ["candidates", "candidate_angles", "candidate_heading", "candidate_distance"]:
        np.testing.assert_allclose(np.asarray(getattr(os_, name))[m], np.asarray(getattr(ob, name))[:d][m])
    # feature column 0 holds the scan index, which differs by construction; the rest must agree
    np.testing.assert_allclose(np.asarray(os_.candidate_features)[m][:, 1:], np.asarray(ob.candidate_features)[:d][m][:, 1:])
    np.testing.assert_allclose(np.asarray(ps.distances[0, :3, :3]), np.asarray(pb.distances[1, :3, :3]))


def test_shortest_walk_in_scan_vmapped_over_mixed_scans(plus_world):
    world, params = plus_world
    episodes = jax.tree.map(lambda *x: jnp.stack(x), _episode(0, 3), _episode(1, 0))
    targets = jnp.array([5, 2], jnp.int32)

    def walk(episode, target):
        def body(sim_state, _):
            nxt = simulator.shortest_next(params, sim_state, target)
            moved = simulator.step(params, sim_state, nxt)
            sim_state = jax.tree.map(lambda a, b: jnp.where(nxt == sim_state.viewpoint, a, b), sim_state, moved)
            return sim_state, sim_state.viewpoint

        return jax.lax.scan(body, simulator.reset(params, episode), None, length=4)

    final, visited = jax.jit(jax.vmap(walk))(episodes, targets)
    assert np.asarray(visited).tolist() == [[0, 1, 5, 5], [1, 2, 2, 2]]
    assert np.asarray(final.num_invalid_steps).tolist() == [0, 0]
    np.testing.assert_allclose(
        np.asarray(params.distances[0, 3, 5]), 2 + 2 + 2, rtol=1e-6
    )
