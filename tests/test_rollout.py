"""The EGP and local-agent rollouts: one trace, legal moves, STOP, no-ops, gradients, overflow."""
import dataclasses

import chex
import jax
import numpy as np
import pytest

from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.networks import PolicyKind
from egp_jax.agent.rollout import Mode
from tests.rollout_cases import BATCH, CONFIG, make_case


@pytest.fixture(scope="module", params=[PolicyKind.EGP, PolicyKind.LOCAL], ids=["egp", "local"])
def rolled(request):
    world, sim_params, agent, params, batch = make_case(request.param)
    fn = jax.jit(lambda p, b, k: rollout_lib.rollout(agent, p, CONFIG, sim_params, b, k, Mode.SAMPLE))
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


def test_local_agent_moves_one_hop_per_decision(rolled):
    policy, _, _, _, _, _, outs = rolled
    if policy is not PolicyKind.LOCAL:
        pytest.skip("graph jumps are EGP's")
    for out in outs:
        assert out.route_hops.max() <= 1


def test_gradients_finite_and_reach_parameters(rolled):
    policy, _, sim_params, agent, params, batch, _ = rolled
    loss_fn = lambda p: rollout_lib.imitation_loss(
        rollout_lib.rollout(agent, p, CONFIG, sim_params, batch, jax.random.key(7), Mode.SAMPLE)
    )
    grads = jax.jit(jax.grad(loss_fn))(params)
    chex.assert_tree_all_finite(grads)
    dead = []
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        if not np.any(np.asarray(g) != 0):
            dead.append(jax.tree_util.keystr(path))
    # EGP's local logits only rank candidates for top-K (no loss on them); the local agent has
    # no planner in its loss. Everything else must receive gradient.
    allowed = ("action_query", "'stop'") if policy is PolicyKind.EGP else ("planner", "embedder")
    assert all(any(a in d for a in allowed) for d in dead), dead


def test_rollout_traces_once_and_argmax_is_deterministic():
    _, sim_params, agent, params, batch = make_case()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def fn(p, b, k):
        return rollout_lib.rollout(agent, p, CONFIG, sim_params, b, k, Mode.ARGMAX)

    chex.clear_trace_counter()
    a = fn(params, batch, jax.random.key(0))
    b = fn(params, batch, jax.random.key(1))  # the key is unused in argmax mode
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
    run = lambda cfg: jax.jit(lambda p, b, k: rollout_lib.rollout(agent, p, cfg, sim_params, b, k, Mode.ARGMAX))(
        params, batch, jax.random.key(0)
    )
    a, b = run(CONFIG), run(big)
    np.testing.assert_array_equal(np.asarray(a.trajectory.viewpoint), np.asarray(b.trajectory.viewpoint))
    n = nodes
    np.testing.assert_allclose(np.asarray(a.logits), np.asarray(b.logits)[..., :n], rtol=1e-4, atol=1e-4)


def test_max_jump_hops_cuts_the_global_actions_to_neighbours():
    """The jumps-off diagnostic (`max_jump_hops=1`): EGP acts on frontier nodes one hop away
    and STOP only; unrestricted, the same untrained agent does jump."""
    world, sim_params, agent, params, batch = make_case()
    near = dataclasses.replace(CONFIG, max_jump_hops=1)
    for config, jumps in ((CONFIG, True), (near, False)):
        fn = jax.jit(lambda p, b, k, c=config: rollout_lib.rollout(agent, p, c, sim_params, b, k, Mode.SAMPLE))
        hops = np.concatenate([np.asarray(fn(params, batch, jax.random.key(s)).route_hops) for s in range(3)])
        assert bool(hops.max() > 1) is jumps, hops
    out = jax.device_get(fn(params, batch, jax.random.key(0)))
    assert np.all(out.route_hops <= 1) and np.all(out.num_invalid_steps == 0)
