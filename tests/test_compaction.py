"""Batch compaction of training's rollout (`rollout.Compaction`) and the train step that runs it
(`state.CompactingTrainStep`): the same outputs, loss and gradients as the uncompacted rollout,
a variant too small for its batch flagged and the step re-run wider, and per-device blocks on a
data-parallel mesh (no episode moves between devices)."""
import dataclasses
import os
import pathlib
import re
import subprocess
import sys
import textwrap

import jax
import numpy as np
import optax
import pytest

from egp_jax import config as config_lib
from egp_jax import presets
from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.networks import PolicyKind
from egp_jax.agent.rollout import Compaction, Mode
from egp_jax.config import OptimConfig
from egp_jax import parallel
from egp_jax.training import state as state_lib
from tests.rollout_cases import BATCH, CONFIG, make_case

REPO = pathlib.Path(__file__).resolve().parents[1]
# An HLO collective that moves data between devices (an all-reduce only combines values).
MOVES = r"\b(?:all-gather|all-to-all|collective-permute|reduce-scatter)(?:-start)?\("
# Three decision groups ([0, 2), [2, 4), [4, 5)): two boundaries where rows can shrink.
GROUPED = CONFIG.executed(capacity_chunks=3)
# Initialisations and rollout keys (found by trying seeds) under which the sampled episodes end
# in every group, so that each boundary leaves episodes out; EGP's jumps walk multi-hop routes.
CASES = {
    # lengths [3 5 1 5 1 4]: 4 episodes running at decision 2, 2 at decision 4; the train
    # step's (`state_key`): [2 5 3 3 1 5], 4 and 2
    PolicyKind.EGP: dict(seed=3, key=7, fits=(BATCH, 5, 2), too_small=(BATCH, 3, 2), state_key=0),
    # lengths [5 3 2 4 1 2]: 3 running at decision 2, 1 at decision 4; the train step's:
    # [5 3 2 5 1 1], 3 and 2
    PolicyKind.LOCAL: dict(seed=1, key=5, fits=(BATCH, 4, 1), too_small=(BATCH, 2, 1), state_key=5),
}
EXACT = ("action", "target", "active", "stop", "route_hops", "action_added", "target_hops", "num_nodes",
         "stopped", "graph_overflow", "num_dropped", "num_invalid_steps")


def _params(agent, config, sim_params, batch, seed):
    params = rollout_lib.init_params(agent, config, sim_params, jax.tree.map(lambda x: x[0], batch), jax.random.key(seed))
    return jax.tree.map(lambda x: 3.0 * x, params)


def _leaf(tree, path):
    for key in path:
        tree = getattr(tree, key.name) if isinstance(key, jax.tree_util.GetAttrKey) else tree[key.key]
    return tree


def assert_same_rollout(compacted, full):
    """The driver-equality tests' tolerances (tests/test_rollout_drivers.py) for the floats;
    every action, target, count and trajectory exactly."""
    assert full.compaction is None or not full.compaction.overflow
    for path, a in jax.tree_util.tree_leaves_with_path(compacted.replace(compaction=None)):
        b, name = _leaf(full, path), jax.tree_util.keystr(path)
        if path[0].name in EXACT or path[0].name == "trajectory":
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            np.testing.assert_allclose(a, b, rtol=5e-5, atol=5e-5, err_msg=name)


def assert_same_gradients(grads, grads_ref):
    scale = max(float(np.max(np.abs(g))) for g in jax.tree.leaves(grads_ref))
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        np.testing.assert_allclose(g, _leaf(grads_ref, path), rtol=1e-4, atol=5e-6 * scale,
                                   err_msg=jax.tree_util.keystr(path))


# Compaction is off by default (docs/notes/perf_compaction.md): `make test` checks its plans, its
# config field and the collective counter; its equalities (both agents' rollouts, the compacting
# train step with its re-runs, the data-parallel blocks) compile whole training programs and run
# in `make test-all` (about six minutes of a 2-core host).
@pytest.mark.slow
@pytest.mark.parametrize("policy", [PolicyKind.EGP, PolicyKind.LOCAL], ids=["egp", "local"])
def test_compacted_rollout_gives_the_outputs_loss_and_gradient_of_the_full_one(policy):
    case = CASES[policy]
    _, sim_params, agent, _, batch = make_case(policy, GROUPED)
    assert rollout_lib.compacts(agent, GROUPED, sim_params)
    params = _params(agent, GROUPED, sim_params, batch, case["seed"])
    key = jax.random.key(case["key"])

    def run(compaction):
        def loss(p):
            out = rollout_lib.rollout(agent, p, GROUPED, sim_params, batch, key, Mode.SAMPLE, compaction)
            return rollout_lib.imitation_loss(out), out
        return jax.device_get(jax.jit(jax.value_and_grad(loss, has_aux=True))(params))

    (loss_ref, full), grads_ref = run(None)
    (loss, compacted), grads = run(Compaction(case["fits"]))
    # The case leaves episodes out at both boundaries, with padding rows where the group has
    # more rows than running episodes (EGP at decision 2, LOCAL at decision 2).
    firsts = [first for first, _, _, _ in GROUPED.decision_chunks(sim_params.max_degree)]
    running = full.active[:, firsts].sum(0)
    np.testing.assert_array_equal(compacted.compaction.running, running)
    assert not compacted.compaction.overflow
    assert running[0] == BATCH and running[1] < case["fits"][1] and running[2] < running[1]
    assert policy is PolicyKind.LOCAL or (full.route_hops[full.active] > 2).any()
    assert_same_rollout(compacted, full)
    np.testing.assert_allclose(loss, loss_ref, rtol=1e-5)
    assert_same_gradients(grads, grads_ref)

    # Fewer rows than running episodes: flagged, with the count that did not fit.
    small = jax.device_get(jax.jit(lambda p: rollout_lib.rollout(
        agent, p, GROUPED, sim_params, batch, key, Mode.SAMPLE, Compaction(case["too_small"])))(params))
    assert small.compaction.overflow and small.compaction.running[1] == running[1] > case["too_small"][1]


def test_compaction_plans_are_checked():
    assert Compaction((6, 4, 1)).scanned(GROUPED, 4) == 6 * 2 + 4 * 2 + 1
    assert Compaction((3, 2, 2), shards=2).scanned(GROUPED, 4) == 2 * (3 * 2 + 2 * 2 + 2)
    Compaction((3, 2, 2), shards=2).check(6, 3)
    for rows, shards in (((6, 4), 1), ((5, 4, 1), 1), ((6, 2, 3), 1), ((6, 0, 0), 1), ((3, 1, 1), 4)):
        with pytest.raises(ValueError, match="compaction"):
            Compaction(rows, shards).check(6, 3)
    _, sim_params, agent, params, batch = make_case(PolicyKind.EGP)
    assert not rollout_lib.compacts(agent, CONFIG, sim_params)  # one decision group: nothing to compact
    with pytest.raises(ValueError, match="compaction"):
        rollout_lib.rollout(agent, params, GROUPED, sim_params, batch, jax.random.key(0), Mode.ARGMAX,
                            Compaction((6, 4, 1)))


def test_config_without_the_compaction_field_loads_with_it_off():
    data = config_lib.to_dict(presets.get("synth"))
    del data["rollout"]["execution"]["compaction"]
    assert config_lib.from_dict(data).rollout.execution.compaction is False
    old = (REPO / "tests" / "fixtures" / "run_a93d58b" / "config.json").read_text()
    assert "compaction" not in old and config_lib.from_json(old).rollout.execution.compaction is False


# --- The train step (`CompactingTrainStep`) --------------------------------------------------------

OPTIM = OptimConfig(learning_rate=1e-3, grad_clip_norm=1.0)


def step_case(policy, mesh=None):
    """The EGP / local agent's grouped train step on the grid world: (config, agent, args)."""
    config = GROUPED.executed(compaction=True)
    _, sim_params, agent, _, batch = make_case(policy, config)
    case = CASES[policy]
    state = state_lib.init_train_state(agent, config, OPTIM, sim_params, jax.tree.map(lambda x: x[0], batch),
                                       jax.random.key(case["state_key"]), mesh)
    state = state.replace(params=_params(agent, config, sim_params, batch, case["seed"]))
    if mesh is not None:
        state, sim_params, batch = (parallel.replicate(state, mesh), parallel.replicate(sim_params, mesh),
                                    parallel.shard_batch(batch, mesh))
    return config, agent, (state, sim_params, batch)


def first_moments(state):
    """Adam's first moment after a first step: (1 - b1) times the (clipped) gradient."""
    return jax.tree.leaves(optax.tree.get(state.opt_state, "mu"))


def assert_same_params(params, mu, params_ref, mu_ref):
    """The gradients (read from Adam's first moments) to the rollout tests' tolerances, and the
    updated parameters wherever the gradient is clearly non-zero: Adam's first update is
    lr * g / (|g| + eps) per entry, so where g is near zero a rounding difference in it moves
    the entry by up to 2 lr (tests/test_parallel.py)."""
    scale = max(float(np.max(np.abs(m))) for m in mu_ref)
    for m, m_ref in zip(mu, mu_ref):
        np.testing.assert_allclose(m, m_ref, rtol=1e-4, atol=5e-6 * scale)
    for x, x_ref, m_ref in zip(jax.tree.leaves(params), jax.tree.leaves(params_ref), mu_ref):
        clear = np.abs(m_ref) > 1e-2 * scale
        np.testing.assert_allclose(x[clear], x_ref[clear], rtol=1e-6, atol=1e-3 * OPTIM.learning_rate)


def assert_same_step(a, b):
    (state_a, metrics_a), (state_b, metrics_b) = jax.device_get((a, b))
    np.testing.assert_array_equal(jax.random.key_data(state_a.key), jax.random.key_data(state_b.key))
    assert int(state_a.step) == int(state_b.step)
    for name in ("decisions_per_episode", "num_graph_overflow", "num_invalid_steps"):
        np.testing.assert_array_equal(getattr(metrics_a, name), getattr(metrics_b, name), err_msg=name)
    np.testing.assert_allclose(metrics_a.loss, metrics_b.loss, rtol=1e-5)
    np.testing.assert_allclose(metrics_a.grad_norm, metrics_b.grad_norm, rtol=1e-4)
    assert_same_params(state_a.params, first_moments(state_a), state_b.params, first_moments(state_b))


@pytest.fixture(scope="module")
def plain_step():
    """The uncompacted step of the EGP case (`make_train_step`) and its result."""
    config, agent, args = step_case(PolicyKind.EGP)
    return config, agent, args, jax.device_get(state_lib.make_train_step(agent, config, OPTIM)(*args))


@pytest.mark.slow
def test_a_step_that_overflows_its_variant_runs_again_wider(plain_step):
    """A variant chosen from a history of shorter episodes overflows on this batch: the step
    runs again, wider, and returns what the uncompacted step returns; the next step, chosen
    from that step's counts, compacts and fits."""
    config, agent, args, expected = plain_step
    step = state_lib.CompactingTrainStep(agent, config, OPTIM, window=1, min_history=1)
    step.record([BATCH, 1, 1])  # as if the last step's episodes had almost all ended by decision 2
    assert step.choose(BATCH, step.weights(args[1])) == Compaction((BATCH, 1, 1))
    assert_same_step(step(*args), expected)
    assert step.reruns == 1 and step.steps == 1
    assert step.variant_steps == {Compaction((BATCH, 1, 1)): 1, Compaction((BATCH,) * 3): 1}
    np.testing.assert_array_equal(step.history[-1], [BATCH, 4, 2])  # the exact counts of the wider run
    # The same batch again, its variant chosen from the counts just seen: compacted, no re-run.
    assert_same_step(step(*args), expected)
    assert step.reruns == 1 and step.variant_steps[Compaction((BATCH, 4, 2))] == 1
    fields = step.log_fields()
    assert fields["compaction_reruns"] == 1 and fields["compaction_rerun_rate"] == 0.5
    assert fields["compaction_variants"] == {"6,1,1": 1, "6,4,2": 1, "6,6,6": 1}
    # Running decisions: 2 x 19 of 15 + 30 + 22 scanned (the overflowed run's included).
    assert fields["running_decisions"] == pytest.approx(2 * 19 / (15 + 30 + 22))
    assert step.log_fields()["running_decisions"] is None  # a window: nothing since


@pytest.mark.slow
def test_without_compaction_the_step_is_make_train_steps(plain_step):
    config, agent, args, expected = plain_step
    off = config.executed(compaction=False)
    step = state_lib.make_compacting_train_step(agent, off, OPTIM)
    assert not step.enabled(args[1])
    assert step.log_fields() == {}
    grouped_once = state_lib.CompactingTrainStep(agent, CONFIG.executed(compaction=True), OPTIM)
    assert not grouped_once.enabled(args[1])  # one decision group: nothing to compact


# The 2-device side runs in a subprocess (the device count is fixed at start-up).
DRIVER = textwrap.dedent("""
    import re, sys
    import jax, numpy as np, optax
    from egp_jax.agent.networks import PolicyKind
    from egp_jax.agent.rollout import Compaction
    from egp_jax import parallel
    from egp_jax.training import state as state_lib
    from tests.test_compaction import MOVES, OPTIM, step_case

    assert jax.device_count() == 2, jax.devices()
    mesh = parallel.make_mesh(2)
    config, agent, args = step_case(PolicyKind.LOCAL, mesh)
    step = state_lib.CompactingTrainStep(agent, config, OPTIM, mesh, window=1, min_history=1)
    # Blocks of 3 episodes (lengths [5 3 2] and [5 1 1]): 2 and 1 running at decision 2, 1 and
    # 1 at decision 4; as if the last step had had as many.
    step.record([3, 2, 1])
    plan = step.choose(6, step.weights(args[1]))
    assert plan == Compaction((3, 2, 1), shards=2), plan
    state, metrics = step(*args)
    assert step.reruns == 0 and step.variant_steps == {plan: 1}, (step.reruns, step.variant_steps)
    hlo = step.programs[plan].as_text()
    moved = re.findall(MOVES, hlo)
    leaves = jax.tree.leaves(state.params)
    mu = jax.tree.leaves(optax.tree.get(state.opt_state, "mu"))
    np.savez(sys.argv[1], *[np.asarray(x) for x in leaves + mu], loss=np.asarray(metrics.loss),
             running=np.asarray(step.history[-1]), moved=np.array(len(moved)),
             replicated=np.array(all(x.sharding.is_fully_replicated for x in leaves)))
""")


@pytest.mark.slow
def test_data_parallel_compaction_keeps_each_devices_episodes(tmp_path):
    """On 2 devices the batch compacts block by block (one per device): no collective moves
    episodes between them, and the step is the one-device uncompacted step."""
    out = tmp_path / "two.npz"
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, str(out)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    config, agent, args = step_case(PolicyKind.LOCAL)
    expected, metrics = jax.device_get(state_lib.make_train_step(agent, config, OPTIM)(*args))
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    two = dict(np.load(out))
    np.testing.assert_array_equal(two["running"], [3, 2, 1])  # the most of one block per group
    assert int(two["moved"]) == 0 and bool(two["replicated"])
    np.testing.assert_allclose(two["loss"], metrics.loss, rtol=1e-5)
    n = len(jax.tree.leaves(expected.params))
    assert_same_params([two[f"arr_{i}"] for i in range(n)], [two[f"arr_{i}"] for i in range(n, 2 * n)],
                       expected.params, first_moments(expected))


def test_hlo_collectives_are_counted():
    """The data-parallel test's count of collectives sees one where there is one (so that its
    zero means something)."""
    text = "%all-gather.3 = f32[8,4]{1,0} all-gather(f32[4,4]{1,0} %p), dimensions={0}"
    assert len(re.findall(MOVES, text)) == 1
    assert not re.findall(MOVES, "%all-reduce.1 = f32[4]{0} all-reduce(f32[4]{0} %g), to_apply=%add")
