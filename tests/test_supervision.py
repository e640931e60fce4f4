"""Supervision targets on hand-made episodes, and the carried DTW row against metrics.ndtw."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egp_jax.agent import supervision
from egp_jax.agent.supervision import Supervision, TargetInputs
from egp_jax.env.world import ScanGraph, World
from egp_jax.evaluation import metrics

# A corridor 0-1-2-3-4 (1 m apart) with a side room 5 off viewpoint 1 and 6 beyond it.
#        5 - 6
#        |
#  0 - 1 - 2 - 3 - 4
_POS = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0], [1, 1, 0], [2, 1, 0]]
_EDGES = [[0, 1], [1, 2], [2, 3], [3, 4], [1, 5], [5, 6]]
WORLD = World.from_graphs([ScanGraph(
    scan="corridor", viewpoint_ids=tuple(f"v{i}" for i in range(7)), positions=np.array(_POS, float),
    heights=np.ones(7), edges=np.array(_EDGES),
)])
DIST = jnp.asarray(WORLD.distances[0], jnp.float32)
PATH = jnp.array([0, 1, 2, 3, 3], jnp.int32)  # padded with the goal
PATH_MASK = jnp.array([True, True, True, True, False])


def _row(trajectory):
    row = supervision.dtw_init(PATH.shape[0])
    for vp in trajectory:
        row = supervision.dtw_extend(row, DIST[vp, PATH], PATH_MASK)
    return row


def _inputs(trajectory, nodes, current, routes, action_slots):
    """nodes: viewpoint per slot; routes: slot -> list of viewpoints walked from the current node."""
    n, r = len(nodes) + 1, 4  # one padded slot
    viewpoint = np.zeros(n, np.int32)
    viewpoint[: len(nodes)] = nodes
    route_vp = np.zeros((n, r), np.int32)
    route_mask = np.zeros((n, r), bool)
    route_dist = np.zeros(n, np.float32)
    for slot, hops in routes.items():
        route_vp[slot, : len(hops)] = hops
        route_mask[slot, : len(hops)] = True
        walk = [nodes[current]] + list(hops)
        route_dist[slot] = sum(float(DIST[a, b]) for a, b in zip(walk[:-1], walk[1:]))
    mask = np.zeros(n, bool)
    mask[list(action_slots)] = True
    return TargetInputs(
        action_mask=jnp.asarray(mask), current=jnp.int32(current), node_viewpoint=jnp.asarray(viewpoint),
        route_distance=jnp.asarray(route_dist), route_viewpoints=jnp.asarray(route_vp),
        route_mask=jnp.asarray(route_mask), distances=DIST, path=PATH, path_mask=PATH_MASK,
        goal=jnp.int32(3), dtw_row=_row(trajectory),
    )


# Slots: 0 -> v0, 1 -> v1, 2 -> v2, 3 -> v5 (the agent stands on v1 having come from v0).
ON_TRACK = dict(trajectory=[0, 1], nodes=[0, 1, 2, 5], current=1, routes={2: [2], 3: [5]}, action_slots=[1, 2, 3])
# The agent took the side room: stands on v5 (slot 3); frontier v2 (slot 2, via v1) and v6 (slot 4).
DETOUR = dict(trajectory=[0, 1, 5], nodes=[0, 1, 2, 5, 6], current=3, routes={2: [1, 2], 4: [6]},
              action_slots=[2, 3, 4])
# At the goal v3 (slot 3) with the frontier v4 (slot 4) ahead.
AT_GOAL = dict(trajectory=[0, 1, 2, 3], nodes=[0, 1, 2, 3, 4, 5], current=3, routes={4: [4], 5: [2, 1, 5]},
               action_slots=[3, 4, 5])
# Not yet on the reference: started at v6 (slot 0), frontier v5 (slot 1) only.
OFF_REFERENCE = dict(trajectory=[6], nodes=[6, 5], current=0, routes={1: [5]}, action_slots=[0, 1])


@pytest.mark.parametrize(
    "case, rule, expected",
    [
        (ON_TRACK, Supervision.GRAPH_NDTW, 2),
        (ON_TRACK, Supervision.GRAPH_FURTHEST, 2),
        (ON_TRACK, Supervision.SHORTEST, 2),
        (DETOUR, Supervision.GRAPH_NDTW, 2),  # back through v1 to v2: a two-hop graph jump
        (DETOUR, Supervision.GRAPH_FURTHEST, 2),
        (DETOUR, Supervision.SHORTEST, 2),
        (AT_GOAL, Supervision.GRAPH_NDTW, 3),  # STOP
        (AT_GOAL, Supervision.GRAPH_FURTHEST, 3),
        (AT_GOAL, Supervision.SHORTEST, 3),
        (OFF_REFERENCE, Supervision.GRAPH_NDTW, 1),
        (OFF_REFERENCE, Supervision.GRAPH_FURTHEST, 1),  # falls back to the shortest rule
        (OFF_REFERENCE, Supervision.SHORTEST, 1),
    ],
)
def test_targets_on_hand_made_episodes(case, rule, expected):
    assert int(jax.jit(supervision.target, static_argnums=0)(rule, _inputs(**case))) == expected


def test_ndtw_prefers_rejoining_the_reference_over_going_on():
    # From v2 having walked 0-1-2 the reference continues to v3; v5 would be a detour.
    case = dict(trajectory=[0, 1, 2], nodes=[0, 1, 2, 3, 5], current=2, routes={3: [3], 4: [1, 5]},
                action_slots=[2, 3, 4])
    x = _inputs(**case)
    assert int(supervision.ndtw_target(x)) == 3


@pytest.mark.parametrize("seed", range(5))
def test_dtw_row_matches_metrics_ndtw(seed):
    rng = np.random.default_rng(seed)
    walk = [int(rng.integers(7))]
    for _ in range(int(rng.integers(1, 8))):
        nbrs = WORLD.neighbors[0, walk[-1]][WORLD.neighbor_mask[0, walk[-1]]]
        walk.append(int(rng.choice(nbrs)))
    row = _row(walk)
    expected = metrics.ndtw(DIST, jnp.array(walk), jnp.ones(len(walk), bool), PATH, PATH_MASK)
    np.testing.assert_allclose(float(supervision.ndtw_from_row(row, PATH_MASK)), float(expected), rtol=1e-5)


def test_on_reference_walk_has_ndtw_one():
    np.testing.assert_allclose(float(supervision.ndtw_from_row(_row([0, 1, 2, 3]), PATH_MASK)), 1.0)


def test_parse_lists_valid_names():
    with pytest.raises(ValueError, match="graph_ndtw"):
        Supervision.parse("nope")
