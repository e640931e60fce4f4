"""The EGP and local-agent rollouts: one trace, legal moves, STOP, no-ops, gradients, overflow."""
import dataclasses

import chex
import jax
import numpy as np
import pytest

from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.networks import Agent, AgentConfig, PolicyKind
from egp_jax.agent.rollout import Mode, RolloutConfig
from egp_jax.planning.planner import PlannerConfig
from tests.grid_world import grid_dataset

TINY_AGENT = AgentConfig(
    embed_dim=8, hidden_dim=16, visual_dim=16, node_dim=8,
    planner=PlannerConfig(num_proxies=3, pool_dim=8, plan_dim=8, pool_steps=1, plan_steps=1, num_channels=2),
)
CONFIG = RolloutConfig(max_decisions=5, top_k=16)
BATCH = 6


def _setup(policy=PolicyKind.EGP, config=CONFIG):
    world, sim_params, vocab, episodes = grid_dataset()
    agent = Agent(dataclasses.replace(TINY_AGENT, vocab_size=len(vocab), policy=policy))
    batch = episodes.batch(np.arange(BATCH))
    params = rollout_lib.init_params(agent, config, sim_params, jax.tree.map(lambda x: x[0], batch), jax.random.key(0))
    return world, sim_params, agent, params, batch


@pytest.fixture(scope="module", params=[PolicyKind.EGP, PolicyKind.LOCAL], ids=["egp", "local"])
def rolled(request):
    world, sim_params, agent, params, batch = _setup(request.param)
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
    _, sim_params, agent, params, batch = _setup()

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
    _, sim_params, agent, params, batch = _setup(config=small)
    out = jax.jit(lambda p, b, k: rollout_lib.rollout(agent, p, small, sim_params, b, k, Mode.SAMPLE))(
        params, batch, jax.random.key(0)
    )
    assert np.asarray(out.graph_overflow).any()
    assert np.all(np.asarray(out.num_dropped)[np.asarray(out.graph_overflow)] > 0)
    assert np.all(np.asarray(out.num_invalid_steps) == 0)


def test_more_node_capacity_does_not_change_the_rollout():
    _, sim_params, agent, params, batch = _setup()
    nodes, edges = CONFIG.capacity(sim_params.max_degree)
    big = dataclasses.replace(CONFIG, max_nodes=nodes + 9, max_edges=edges + 13)
    run = lambda cfg: jax.jit(lambda p, b, k: rollout_lib.rollout(agent, p, cfg, sim_params, b, k, Mode.ARGMAX))(
        params, batch, jax.random.key(0)
    )
    a, b = run(CONFIG), run(big)
    np.testing.assert_array_equal(np.asarray(a.trajectory.viewpoint), np.asarray(b.trajectory.viewpoint))
    n = nodes
    np.testing.assert_allclose(np.asarray(a.logits), np.asarray(b.logits)[..., :n], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("policy", [PolicyKind.EGP, PolicyKind.LOCAL], ids=["egp", "local"])
@pytest.mark.parametrize("max_route_updates", [None, 1], ids=["all_updates", "one_update"])
def test_early_exit_gives_the_same_rollout_as_scanning_every_slot(policy, max_route_updates):
    config = dataclasses.replace(CONFIG, max_route_updates=max_route_updates)
    _, sim_params, agent, _, batch = _setup(policy, config)
    # Initialisations (found by trying seeds) under which the greedy episodes end at different
    # decisions and EGP's jumps walk multi-hop routes: what the early-exit loops skip.
    seed = {PolicyKind.EGP: 3, PolicyKind.LOCAL: 2}[policy]
    params = rollout_lib.init_params(agent, config, sim_params, jax.tree.map(lambda x: x[0], batch), jax.random.key(seed))
    params = jax.tree.map(lambda x: 3.0 * x, params)
    run = lambda cfg: jax.device_get(jax.jit(  # noqa: E731
        lambda p, b: rollout_lib.rollout(agent, p, cfg, sim_params, b, jax.random.key(0), Mode.ARGMAX)
    )(params, batch))
    fast, full = run(config), run(dataclasses.replace(config, early_exit=False))
    lengths = full.active.sum(1)
    assert lengths.min() < lengths.max() < CONFIG.max_decisions + 1
    assert policy is PolicyKind.LOCAL or (full.route_hops > 2).any()
    for path, a in jax.tree_util.tree_leaves_with_path(fast):
        b = full
        for key in path:
            b = getattr(b, key.name)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5, err_msg=jax.tree_util.keystr(path))


def test_batch_route_updates_give_the_scanned_rollout_and_its_gradient():
    """Training's rollout (the route updates in rounds outside the vmap, with a hand-written
    VJP) has the outputs, loss and gradient of the rollout that scans every update slot.
    Rematerialised decisions (`remat_decisions`, here on the reference and on a second fast run)
    and decisions scanned in groups of growing capacity (`capacity_chunks`) change what reverse
    mode stores, never what it computes; the compiled temporaries shrink
    (XLA's memory analysis: deterministic, not a timing)."""
    config = CONFIG
    _, sim_params, agent, _, batch = _setup(PolicyKind.EGP, config)
    params = rollout_lib.init_params(agent, config, sim_params, jax.tree.map(lambda x: x[0], batch), jax.random.key(3))
    params = jax.tree.map(lambda x: 3.0 * x, params)

    def run(cfg):
        def loss(p):
            out = rollout_lib.rollout(agent, p, cfg, sim_params, batch, jax.random.key(5), Mode.SAMPLE)
            return rollout_lib.imitation_loss(out), out
        compiled = jax.jit(jax.value_and_grad(loss, has_aux=True)).lower(params).compile()
        return jax.device_get(compiled(params)), compiled.memory_analysis().temp_size_in_bytes

    ((loss, fast), grads), temp = run(config)
    ((loss_remat, _), grads_remat), temp_remat = run(dataclasses.replace(config, remat_decisions=True))
    # Decisions in groups whose graphs have fewer slots (`capacity_chunks`) change nothing either.
    chunked_config = dataclasses.replace(config, capacity_chunks=3)
    assert len({c[2] for c in chunked_config.decision_chunks(sim_params.max_degree)}) == 3
    ((loss_chunked, chunked), grads_chunked), _ = run(chunked_config)
    ((loss_ref, full), grads_ref), _ = run(dataclasses.replace(config, early_exit=False, remat_decisions=True))
    hops = np.where(full.active, full.route_hops, 0)
    assert (hops > 2).any(), "no jump with several intermediate hops: one round would do"
    # Sums over fewer padded slots round differently in the last bits (float32), so the
    # chunked logits agree to 1e-5; every action, target and trajectory is the same.
    for name, out, tol in (("fast", fast, 1e-6), ("chunked", chunked, 5e-5)):
        for path, a in jax.tree_util.tree_leaves_with_path(out):
            b = full
            for key in path:
                b = getattr(b, key.name)
            np.testing.assert_allclose(a, b, rtol=tol, atol=tol, err_msg=f"{name} {jax.tree_util.keystr(path)}")
    scale = max(float(np.max(np.abs(g))) for g in jax.tree.leaves(grads_ref))
    for name, value, g_tree in (("fast", loss, grads), ("fast, remat", loss_remat, grads_remat),
                                ("chunked", loss_chunked, grads_chunked)):
        np.testing.assert_allclose(value, loss_ref, rtol=1e-5 if name == "chunked" else 1e-6, err_msg=name)
        for path, g in jax.tree_util.tree_leaves_with_path(g_tree):
            ref = grads_ref
            for key in path:
                ref = ref[key.key]
            np.testing.assert_allclose(g, ref, rtol=1e-4, atol=1e-6 * scale, err_msg=f"{name} {jax.tree_util.keystr(path)}")
    assert temp_remat < temp, (temp_remat, temp)


@pytest.mark.parametrize("policy", [PolicyKind.EGP, PolicyKind.LOCAL], ids=["egp", "local"])
def test_streamed_rollout_equals_the_batched_one(policy):
    """Continuous batching through fewer slots than episodes changes no output of any episode."""
    _, sim_params, agent, _, batch = _setup(policy)
    seed = {PolicyKind.EGP: 3, PolicyKind.LOCAL: 2}[policy]  # episodes of different lengths
    params = rollout_lib.init_params(agent, CONFIG, sim_params, jax.tree.map(lambda x: x[0], batch), jax.random.key(seed))
    params = jax.tree.map(lambda x: 3.0 * x, params)
    key = jax.random.key(7)
    full = jax.device_get(jax.jit(
        lambda p: rollout_lib.rollout(agent, p, CONFIG, sim_params, batch, key, Mode.ARGMAX))(params))
    lengths = full.active.sum(1)
    assert lengths.min() < lengths.max(), "equal lengths: no slot would be refilled out of order"
    for slots in (1, 2, 4, BATCH + 3):
        streamed = jax.device_get(jax.jit(
            lambda p: rollout_lib.rollout_stream(agent, p, CONFIG, sim_params, batch, key, slots))(params))
        for path, a in jax.tree_util.tree_leaves_with_path(streamed):
            b = full
            for k in path:
                b = getattr(b, k.name)
            # Other batch shapes round differently (logits of size ~10 agree to ~4e-5).
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4, err_msg=f"{slots} slots: {jax.tree_util.keystr(path)}")



def test_max_jump_hops_cuts_the_global_actions_to_neighbours():
    """The jumps-off diagnostic (`max_jump_hops=1`): EGP acts on frontier nodes one hop away
    and STOP only; unrestricted, the same untrained agent does jump."""
    world, sim_params, agent, params, batch = _setup()
    near = dataclasses.replace(CONFIG, max_jump_hops=1)
    for config, jumps in ((CONFIG, True), (near, False)):
        fn = jax.jit(lambda p, b, k, c=config: rollout_lib.rollout(agent, p, c, sim_params, b, k, Mode.SAMPLE))
        hops = np.concatenate([np.asarray(fn(params, batch, jax.random.key(s)).route_hops) for s in range(3)])
        assert bool(hops.max() > 1) is jumps, hops
    out = jax.device_get(fn(params, batch, jax.random.key(0)))
    assert np.all(out.route_hops <= 1) and np.all(out.num_invalid_steps == 0)
