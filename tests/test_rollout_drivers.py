"""The rollout's drivers give the same episodes: early exit against scanning every slot,
training's batch-level route updates (and their hand-written VJP) against the scanned rollout,
continuous batching against the batched rollout."""
import dataclasses

import jax
import numpy as np
import pytest

from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.networks import PolicyKind
from egp_jax.agent.rollout import Mode
from tests.rollout_cases import BATCH, CONFIG, make_case


# The local agent moves one hop at a time (no route to update along), so it runs once. The
# one-update case is `make test-all`'s only (slow): in `make test`, tests/test_bench.py's
# `shortest_topk3_overflow` case checks the early-exit rollout with one route update against
# the host loop, an independent reference, and this pair of compiles costs ~25 s.
@pytest.mark.parametrize(("policy", "max_route_updates"),
                         [(PolicyKind.EGP, None), pytest.param(PolicyKind.EGP, 1, marks=pytest.mark.slow),
                          (PolicyKind.LOCAL, None)],
                         ids=["egp-all_updates", "egp-one_update", "local"])
def test_early_exit_gives_the_same_rollout_as_scanning_every_slot(policy, max_route_updates):
    config = dataclasses.replace(CONFIG, max_route_updates=max_route_updates)
    _, sim_params, agent, _, batch = make_case(policy, config)
    # Initialisations (found by trying seeds) under which the greedy episodes end at different
    # decisions and EGP's jumps walk multi-hop routes: what the early-exit loops skip.
    seed = {PolicyKind.EGP: 3, PolicyKind.LOCAL: 2}[policy]
    params = rollout_lib.init_params(agent, config, sim_params, jax.tree.map(lambda x: x[0], batch), jax.random.key(seed))
    params = jax.tree.map(lambda x: 3.0 * x, params)
    run = lambda cfg: jax.device_get(jax.jit(  # noqa: E731
        lambda p, b: rollout_lib.rollout(agent, p, cfg, sim_params, b, jax.random.key(0), Mode.ARGMAX)
    )(params, batch))
    fast, full = run(config), run(config.executed(early_exit=False))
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
    It is checked as training runs it: rematerialised decisions (`remat_decisions`) scanned in
    groups of growing capacity (`capacity_chunks`), which change what reverse mode stores, never
    what it computes. Two compiles, each of a whole rollout's gradient: the suite's costliest
    test. The memory the two settings save is not asserted here (it needs a third such compile,
    of the rollout without them); `experiments.bench.remat` measures remat's share.
    """
    config = CONFIG
    _, sim_params, agent, _, batch = make_case(PolicyKind.EGP, config)
    params = rollout_lib.init_params(agent, config, sim_params, jax.tree.map(lambda x: x[0], batch), jax.random.key(3))
    params = jax.tree.map(lambda x: 3.0 * x, params)

    def run(cfg):
        def loss(p):
            out = rollout_lib.rollout(agent, p, cfg, sim_params, batch, jax.random.key(5), Mode.SAMPLE)
            return rollout_lib.imitation_loss(out), out
        return jax.device_get(jax.jit(jax.value_and_grad(loss, has_aux=True))(params))

    # Two groups (one boundary where the graph's slots grow) test what training's three do; each
    # group is another traced and compiled copy of the decision, so three cost a third more.
    chunked_config = config.executed(capacity_chunks=2, remat_decisions=True)
    assert chunked_config.execution.early_exit and chunked_config.num_route_updates > 0  # the batched route updates
    assert len({c[2] for c in chunked_config.decision_chunks(sim_params.max_degree)}) == 2
    (loss, chunked), grads = run(chunked_config)
    (loss_ref, full), grads_ref = run(config.executed(early_exit=False, remat_decisions=True))
    hops = np.where(full.active, full.route_hops, 0)
    assert (hops > 2).any(), "no jump with several intermediate hops: one round would do"
    # Different programs (fewer padded slots, another loop structure) round differently in the
    # last bits (float32; more so when the tests compile without LLVM's optimisations), so
    # logits agree to ~2e-5; every action, target and trajectory is the same.
    for path, a in jax.tree_util.tree_leaves_with_path(chunked):
        b = full
        for key in path:
            b = getattr(b, key.name)
        np.testing.assert_allclose(a, b, rtol=5e-5, atol=5e-5, err_msg=jax.tree_util.keystr(path))
    scale = max(float(np.max(np.abs(g))) for g in jax.tree.leaves(grads_ref))
    np.testing.assert_allclose(loss, loss_ref, rtol=1e-5)
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        ref = grads_ref
        for key in path:
            ref = ref[key.key]
        np.testing.assert_allclose(g, ref, rtol=1e-4, atol=5e-6 * scale, err_msg=jax.tree_util.keystr(path))


@pytest.mark.parametrize("policy", [PolicyKind.EGP, PolicyKind.LOCAL], ids=["egp", "local"])
def test_streamed_rollout_equals_the_batched_one(policy):
    """Continuous batching through fewer slots than episodes changes no output of any episode
    (EGP with K = 2 below the grid's degree, so that the top-K ranker's records ride along)."""
    config = dataclasses.replace(CONFIG, top_k=2) if policy is PolicyKind.EGP else CONFIG
    _, sim_params, agent, _, batch = make_case(policy, config)
    seed = {PolicyKind.EGP: 3, PolicyKind.LOCAL: 2}[policy]  # episodes of different lengths
    params = rollout_lib.init_params(agent, config, sim_params, jax.tree.map(lambda x: x[0], batch), jax.random.key(seed))
    params = jax.tree.map(lambda x: 3.0 * x, params)
    key = jax.random.key(7)
    full = jax.device_get(jax.jit(
        lambda p: rollout_lib.rollout(agent, p, config, sim_params, batch, key, Mode.ARGMAX))(params))
    assert (full.ranker is not None) is (policy is PolicyKind.EGP)
    lengths = full.active.sum(1)
    assert lengths.min() < lengths.max(), "equal lengths: no slot would be refilled out of order"
    # Fewer slots than episodes (refilled out of order) and more slots than episodes (some never
    # filled); each count is another compile, so the local agent, whose policy is the only
    # difference to the slot bookkeeping, runs the first alone.
    for slots in (4, BATCH + 3) if policy is PolicyKind.EGP else (4,):
        streamed = jax.device_get(jax.jit(
            lambda p: rollout_lib.rollout_stream(agent, p, config, sim_params, batch, key, slots))(params))
        for path, a in jax.tree_util.tree_leaves_with_path(streamed):
            b = full
            for k in path:
                b = getattr(b, k.name)
            # Other batch shapes round differently (logits of size ~10 agree to ~4e-5).
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4, err_msg=f"{slots} slots: {jax.tree_util.keystr(path)}")
