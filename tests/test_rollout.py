"""The EGP and local-agent rollouts: one trace, legal moves, STOP, no-ops, gradients, overflow."""
import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent import step as step_lib
from egp_jax.agent.networks import PolicyKind
from egp_jax.agent.rollout import Mode
from egp_jax.agent.supervision import Supervision
from tests.rollout_cases import BATCH, CONFIG, make_case


@functools.lru_cache(maxsize=None)
def _rollout_fn(policy, config, mode):
    """The jitted rollout of `make_case(policy)` under `config`: one trace and compile per
    module for the tests that run the same program (each costs seconds)."""
    _, sim_params, agent, _, _ = make_case(policy)
    return jax.jit(lambda p, b, k: rollout_lib.rollout(agent, p, config, sim_params, b, k, mode))


@pytest.fixture(scope="module", params=[PolicyKind.EGP, PolicyKind.LOCAL], ids=["egp", "local"])
def rolled(request):
    world, sim_params, agent, params, batch = make_case(request.param)
    fn = _rollout_fn(request.param, CONFIG, Mode.SAMPLE)
    outs = [jax.device_get(fn(params, batch, jax.random.key(s))) for s in range(3)]
    return request.param, world, sim_params, agent, params, batch, outs


def test_moves_only_between_adjacent_viewpoints(rolled):
    _, world, _, _, _, batch, outs = rolled
    for out in outs:
        assert np.all(out.num_invalid_steps == 0)
        for b in range(BATCH):
            vps = out.trajectory.viewpoint[b][out.trajectory.mask[b]]
            s = int(batch.scan[b])
            assert vps[0] == int(batch.start[b])
            for a, c in zip(vps[:-1], vps[1:]):
                assert c in world.neighbors[s, a][world.neighbor_mask[s, a]], (a, c)


def test_trajectory_holds_every_hop(rolled):
    _, _, _, _, _, _, outs = rolled
    for out in outs:
        np.testing.assert_array_equal(out.trajectory.mask.sum(1), 1 + out.route_hops.sum(1))
        assert not out.trajectory.overflow.any()


def test_stop_ends_the_episode_and_later_decisions_are_inactive(rolled):
    _, _, _, _, _, _, outs = rolled
    for out in outs:
        for b in range(BATCH):
            stops = np.flatnonzero(out.stop[b])
            assert len(stops) <= 1
            if len(stops):
                t = stops[0]
                assert out.active[b, : t + 1].all() and not out.active[b, t + 1 :].any()
                assert out.route_hops[b, t:].sum() == 0
            else:
                assert out.active[b].all()


def test_actions_and_targets_are_valid(rolled):
    _, _, _, _, _, _, outs = rolled
    for out in outs:
        a = np.take_along_axis(out.action_mask, out.action[..., None], -1)[..., 0]
        t = np.take_along_axis(out.action_mask, out.target[..., None], -1)[..., 0]
        assert a[out.active].all() and t[out.active].all()
        assert np.isfinite(out.logits).all()
        # The target's route length: the hops walked where the agent took the target (0 at STOP).
        took = out.active & (out.action == out.target)
        assert (took & ~out.stop).any()
        np.testing.assert_array_equal(out.target_hops[took], out.route_hops[took])
        assert not out.target_hops[~out.active].any()


def test_local_agent_moves_one_hop_per_decision(rolled):
    policy, _, _, _, _, _, outs = rolled
    if policy is not PolicyKind.LOCAL:
        pytest.skip("graph jumps are EGP's")
    for out in outs:
        assert out.route_hops.max() <= 1


def test_gradients_finite_and_reach_parameters(rolled):
    """Every parameter receives gradient but those the agent's loss cannot reach: the local
    agent has no planner in its loss. EGP is trained here with K = 2 below the grid's degree 4,
    so its local logits, which rank candidates for top-K, get the ranker's loss too (with K = 16
    the ranking decides nothing and they get none: `RolloutConfig.ranker_loss`); the ranker's
    targets are checked on the same rollout (`_check_ranker`), to compile it once."""
    policy, world, sim_params, agent, params, batch, _ = rolled
    config = CONFIG
    if policy is PolicyKind.EGP:
        assert sim_params.max_degree > 2
        assert jax.eval_shape(lambda p: rollout_lib.rollout(
            agent, p, CONFIG, sim_params, batch, jax.random.key(7), Mode.SAMPLE), params).ranker is None
        config = dataclasses.replace(CONFIG, top_k=2, supervision=Supervision.SHORTEST)

    def loss_fn(p):
        out = rollout_lib.rollout(agent, p, config, sim_params, batch, jax.random.key(7), Mode.SAMPLE)
        return rollout_lib.imitation_loss(out), out

    (_, out), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(params)
    chex.assert_tree_all_finite(grads)
    dead = []
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        if not np.any(np.asarray(g) != 0):
            dead.append(jax.tree_util.keystr(path))
    allowed = () if policy is PolicyKind.EGP else ("planner", "embedder")
    assert all(any(a in d for a in allowed) for d in dead), dead
    if policy is PolicyKind.EGP:
        _check_ranker(world, sim_params, batch, config, jax.device_get(out))
    else:
        assert out.ranker is None


def _check_ranker(world, sim_params, batch, config, out):
    """The ranker's records of a shortest-path-supervised EGP rollout with K below the degree:
    at each active decision the target is STOP at the goal, else a neighbour minimising its edge
    plus its true distance to the goal (recomputed here from the world tables)."""
    d = sim_params.max_degree
    assert out.ranker.logits.shape == (BATCH, config.max_decisions, d + 1)
    hit = np.take_along_axis(out.ranker.action_mask, out.ranker.target[..., None], -1)[..., 0]
    assert hit[out.active].all()  # every active decision's target is a real candidate or STOP
    assert not out.ranker.action_mask[~out.active].any()
    checked = dropped = 0
    for b in range(BATCH):
        s, goal = int(batch.scan[b]), int(batch.goal[b])
        position = 0  # index into the trajectory of the decision's viewpoint
        for t in np.flatnonzero(out.active[b]):
            here = int(out.trajectory.viewpoint[b, position])
            target = int(out.ranker.target[b, t])
            if here == goal:
                assert target == d and out.ranker.in_graph[b, t]
            else:
                nbrs, real = world.neighbors[s, here], world.neighbor_mask[s, here]
                cost = np.where(real, world.distances[s, here, nbrs] + world.distances[s, nbrs, goal], np.inf)
                assert target < d and real[target]
                np.testing.assert_allclose(cost[target], cost.min(), rtol=1e-5)
                dropped += int(not out.ranker.in_graph[b, t])
            checked += 1
            position += int(out.route_hops[b, t])
    assert checked >= BATCH
    assert dropped > 0  # untrained, K = 2 of 4 does leave the target out at times (what the loss is for)


def test_rollout_traces_once_and_argmax_is_deterministic():
    _, _, _, params, batch = make_case()
    fn = _rollout_fn(PolicyKind.EGP, CONFIG, Mode.ARGMAX)
    a = fn(params, batch, jax.random.key(0))
    b = fn(params, batch, jax.random.key(1))  # the key is unused in argmax mode
    assert fn._cache_size() == 1  # another key, the same program
    np.testing.assert_array_equal(np.asarray(a.trajectory.viewpoint), np.asarray(b.trajectory.viewpoint))


def test_capacity_overflow_is_flagged_not_silent():
    small = dataclasses.replace(CONFIG, max_nodes=3, max_edges=4)
    _, sim_params, agent, params, batch = make_case(config=small)
    out = jax.jit(lambda p, b, k: rollout_lib.rollout(agent, p, small, sim_params, b, k, Mode.SAMPLE))(
        params, batch, jax.random.key(0)
    )
    assert np.asarray(out.graph_overflow).any()
    assert np.all(np.asarray(out.num_dropped)[np.asarray(out.graph_overflow)] > 0)
    assert np.all(np.asarray(out.num_invalid_steps) == 0)


def test_more_node_capacity_does_not_change_the_rollout():
    _, sim_params, agent, params, batch = make_case()
    nodes, edges = CONFIG.capacity(sim_params.max_degree)
    big = dataclasses.replace(CONFIG, max_nodes=nodes + 9, max_edges=edges + 13)
    a, b = (_rollout_fn(PolicyKind.EGP, cfg, Mode.ARGMAX)(params, batch, jax.random.key(0)) for cfg in (CONFIG, big))
    np.testing.assert_array_equal(np.asarray(a.trajectory.viewpoint), np.asarray(b.trajectory.viewpoint))
    n = nodes
    np.testing.assert_allclose(np.asarray(a.logits), np.asarray(b.logits)[..., :n], rtol=1e-4, atol=1e-4)


def test_max_jump_hops_cuts_the_global_actions_to_neighbours():
    """The jumps-off diagnostic (`max_jump_hops=1`): EGP acts on frontier nodes one hop away
    and STOP only; unrestricted, the same untrained agent does jump."""
    world, sim_params, agent, params, batch = make_case()
    near = dataclasses.replace(CONFIG, max_jump_hops=1)
    for config, jumps in ((CONFIG, True), (near, False)):
        fn = _rollout_fn(PolicyKind.EGP, config, Mode.SAMPLE)  # unrestricted: the `rolled` fixture's program
        hops = np.concatenate([np.asarray(fn(params, batch, jax.random.key(s)).route_hops) for s in range(3)])
        assert bool(hops.max() > 1) is jumps, hops
    out = jax.device_get(fn(params, batch, jax.random.key(0)))
    assert np.all(out.route_hops <= 1) and np.all(out.num_invalid_steps == 0)


@pytest.mark.parametrize("rule", [
    Supervision.GRAPH_NDTW,  # reads every gathered input: routes, their masks and distances, the current slot
    pytest.param(Supervision.GRAPH_FURTHEST, marks=pytest.mark.slow),
    pytest.param(Supervision.SHORTEST, marks=pytest.mark.slow),
], ids=lambda r: r.value)
def test_local_agent_routes_and_scores_its_actions_only(rule, monkeypatch):
    """The local agent's known routes and supervision targets cover its D + 1 actions alone
    (`step.routed_slots`): the same targets, choices and walks as routing every slot."""
    _, sim_params, agent, params, batch = make_case(PolicyKind.LOCAL)
    config = dataclasses.replace(CONFIG, supervision=rule)
    assert sim_params.max_degree + 1 < config.capacity(sim_params.max_degree)[0]  # a real subset

    def run(fn):
        return jax.device_get(fn(params, batch, jax.random.key(1)))

    actions_only = run(_rollout_fn(PolicyKind.LOCAL, config, Mode.SAMPLE))  # nDTW: the `rolled` fixture's program
    monkeypatch.setattr(step_lib, "routed_slots", lambda ctx, graph, action_mask: jnp.arange(graph.max_nodes))
    every_slot = run(jax.jit(lambda p, b, k: rollout_lib.rollout(agent, p, config, sim_params, b, k, Mode.SAMPLE)))
    active = actions_only.active
    assert active.sum() > BATCH and np.any(actions_only.target[active] != actions_only.action[active])
    for field in ("target", "action", "active", "route_hops"):
        np.testing.assert_array_equal(getattr(actions_only, field), getattr(every_slot, field), err_msg=field)
    np.testing.assert_array_equal(actions_only.trajectory.viewpoint, every_slot.trajectory.viewpoint)


# --- The top-K ranker (`RolloutConfig.ranker_loss`) ------------------------------------------------

def test_ranker_weight_is_on_exactly_when_top_k_can_drop_a_candidate():
    egp, local = PolicyKind.EGP, PolicyKind.LOCAL
    assert CONFIG.ranker_weight(egp, max_degree=4) == 0.0  # top_k 16 keeps every candidate
    low = dataclasses.replace(CONFIG, top_k=3)
    assert low.ranker_weight(egp, max_degree=4) == 1.0
    assert low.ranker_weight(egp, max_degree=3) == 0.0
    assert low.ranker_weight(local, max_degree=4) == 0.0  # its policy loss already trains these logits
    assert dataclasses.replace(low, ranker_loss=0.0).ranker_weight(egp, 4) == 0.0
    assert dataclasses.replace(CONFIG, ranker_loss=0.5).ranker_weight(egp, 4) == 0.5
    with pytest.raises(ValueError, match="ranker_loss"):
        dataclasses.replace(low, ranker_loss=-1.0).ranker_weight(egp, 4)
