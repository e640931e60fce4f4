"""The benchmark harness: the host-loop rollout equals the jitted one (and refuses what it does
not implement); FLOPs, real work and the scaling parts by hand; `--quick` runs end to end.

No timing is asserted here: speed is what `make bench` reports, not what a test decides.
"""
import dataclasses
import gzip
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egp_jax import provenance
from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.networks import Agent, AgentConfig, PolicyKind
from egp_jax.agent.rollout import ExecutionConfig, Mode, RolloutConfig
from egp_jax.agent.supervision import Supervision
from egp_jax.env.episodes import build_episodes
from egp_jax.env.tokenizer import Vocabulary
from egp_jax.env.world import World
from egp_jax.planning.planner import PlannerConfig
from experiments.bench import harness
from experiments.bench import run as bench_run
from experiments.bench.flops import check_flop_counting, count_flops
from experiments.bench.host_loop import HostLoopRollout
from experiments.bench.plots import plot_scaling
from experiments.bench.sections.scaling import add_ratios, part_estimates
from experiments.bench.sections.work import real_work
from experiments.bench.workload import quick_settings
from tests import grid_world

TINY_AGENT = AgentConfig(
    embed_dim=8, hidden_dim=16, visual_dim=16, node_dim=8,
    planner=PlannerConfig(num_proxies=3, pool_dim=8, plan_dim=8, pool_steps=1, plan_steps=1, num_channels=2),
)
BATCH = 12


@pytest.fixture(scope="module")
def jittered_world():
    """The grid scans with jittered positions: on an exact grid, equal-length routes tie, and the
    two implementations may break ties differently (both correctly)."""
    rng = np.random.default_rng(0)

    def jitter(g):
        noise = rng.normal(scale=0.3, size=g.positions.shape) * np.array([1.0, 1.0, 0.1])
        return dataclasses.replace(g, positions=g.positions + noise)

    scans = [grid_world.grid_graph("gridA", 3, 4), grid_world.grid_graph("gridB", 4, 4)]
    world = World.from_graphs([jitter(g) for g in scans])
    vocab = Vocabulary.build(grid_world.WORDS, min_count=1)
    episodes = build_episodes(grid_world.episodes_entries(world, BATCH), world, vocab, max_tokens=12, max_path_len=6)
    return world, world.sim_params(grid_world.random_features(world, 8)), vocab, episodes


CASES = {
    # the default: nDTW supervision, decoder updated on every intermediate hop of a jump
    "ndtw_all_updates": RolloutConfig(max_decisions=6, top_k=16),
    # top-3 expansion, one route update, shortest-path targets, a capacity that overflows; and
    # the settings the host loop accepts because no greedy output depends on them: capacity
    # groups (sampled rollouts only), a jump bound no route reaches (route_hops = 7), the
    # top-K ranker's loss off (its records are what the host loop leaves out)
    "shortest_topk3_overflow": RolloutConfig(max_decisions=6, top_k=3, max_route_updates=1, max_nodes=9, max_edges=12,
                                             supervision=Supervision.SHORTEST, ranker_loss=0.0, max_jump_hops=7,
                                             execution=ExecutionConfig(capacity_chunks=2)),
}


@pytest.fixture(scope="module")
def agent_params(jittered_world):
    """One agent and parameter tree for every case (no parameter depends on the capacities)."""
    _, sim_params, vocab, episodes = jittered_world
    agent = Agent(dataclasses.replace(TINY_AGENT, vocab_size=len(vocab)))
    episode = jax.tree.map(lambda x: x[0], episodes.batch([0]))
    return agent, rollout_lib.init_params(agent, CASES["ndtw_all_updates"], sim_params, episode, jax.random.key(0))


@pytest.mark.parametrize("config", list(CASES.values()), ids=list(CASES))
def test_host_loop_matches_jitted_rollout(jittered_world, agent_params, config):
    _, sim_params, _, episodes = jittered_world
    agent, params = agent_params
    batch = episodes.batch(np.arange(BATCH))
    jitted = jax.jit(lambda p, b: rollout_lib.rollout(agent, p, config, sim_params, b, jax.random.key(1), Mode.ARGMAX))
    ref = jax.device_get(jitted(params, batch))
    host = HostLoopRollout(agent, config, sim_params)(params, batch)

    active = ref.active
    assert active.any() and ref.route_hops.max() >= 2  # jumps with intermediate hops are exercised
    np.testing.assert_array_equal(host.active, active)
    for name in ("action", "target", "route_hops", "num_nodes", "stop"):
        np.testing.assert_array_equal(np.where(active, getattr(host, name), 0), np.where(active, getattr(ref, name), 0),
                                      err_msg=name)
    np.testing.assert_array_equal(host.action_mask[active], ref.action_mask[active])
    valid = ref.action_mask & active[..., None]
    np.testing.assert_allclose(host.logits[valid], ref.logits[valid], rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(host.trajectory.mask, ref.trajectory.mask)
    traj = ref.trajectory.mask
    np.testing.assert_array_equal(host.trajectory.viewpoint[traj], ref.trajectory.viewpoint[traj])
    np.testing.assert_allclose(host.trajectory.heading[traj], ref.trajectory.heading[traj], atol=1e-5)
    for name in ("graph_overflow", "num_dropped", "stopped", "num_invalid_steps"):
        np.testing.assert_array_equal(getattr(host, name), getattr(ref, name), err_msg=name)
    if config.max_nodes is not None:
        assert ref.graph_overflow.any()  # the small capacity case does overflow


UNSUPPORTED = {
    # what the jitted greedy rollout would compute and the host loop does not: setting named, config
    "max_jump_hops": ("rollout.max_jump_hops", PolicyKind.EGP, RolloutConfig(max_decisions=6, top_k=16, max_jump_hops=1)),
    "ranker_loss": ("rollout.ranker_loss", PolicyKind.EGP, RolloutConfig(max_decisions=6, top_k=16, ranker_loss=1.0)),
    # top_k below the grid's degree: the ranker's loss is on by default
    "ranker_loss_automatic": ("rollout.ranker_loss", PolicyKind.EGP, RolloutConfig(max_decisions=6, top_k=3)),
    "local_policy": ("agent.policy", PolicyKind.LOCAL, RolloutConfig(max_decisions=6, top_k=16)),
}


@pytest.mark.parametrize("setting, policy, config", list(UNSUPPORTED.values()), ids=list(UNSUPPORTED))
def test_host_loop_refuses_what_it_does_not_implement(jittered_world, setting, policy, config):
    _, sim_params, vocab, _ = jittered_world
    assert sim_params.max_degree > 3  # the automatic ranker case needs top_k below the degree
    agent = Agent(dataclasses.replace(TINY_AGENT, vocab_size=len(vocab), policy=policy))
    with pytest.raises(ValueError, match=re.escape(setting)):
        HostLoopRollout(agent, config, sim_params)


def test_flop_count_multiplies_scan_bodies():
    """The jaxpr count scales with a scan's length; XLA's count of the loop-free case agrees."""
    check = check_flop_counting()
    assert check["scan10"]["counted"] == pytest.approx(10 * check["scan1"]["counted"])
    assert check["scan1"]["counted"] == pytest.approx(check["scan1"]["xla_flops"], rel=0.05)


def test_flop_count_weights_while_bodies_by_the_given_trip_count():
    """A while loop's trip count is unknown to the jaxpr: its body counts `while_trips` times."""
    x = jnp.ones((8, 8), jnp.float32)

    def loop(x):
        return jax.lax.while_loop(lambda c: c[0] < 3, lambda c: (c[0] + 1, c[1] @ c[1]), (0, x))[1]

    once, thrice = count_flops(loop, x), count_flops(loop, x, while_trips=3.0)
    assert once["while_loops"] == thrice["while_loops"] == 1
    assert once["dot"] == 2 * 8**3 and thrice["dot"] == 3 * once["dot"]


def test_real_work_counts_running_episodes_real_nodes_in_the_scanned_slots():
    """The real-work fractions of a sampled rollout, by hand: 2 episodes, 4 decisions in 2
    capacity groups."""
    from types import SimpleNamespace

    from egp_jax.agent.rollout import RolloutConfig

    config = RolloutConfig(max_decisions=4, top_k=16).executed(capacity_chunks=2)
    chunks = config.decision_chunks(4)
    (_, _, first_slots, _), (_, _, last_slots, _) = chunks
    full = config.capacity(4)[0]
    assert first_slots < last_slots <= full
    rolled = SimpleNamespace(active=np.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool),
                             num_nodes=np.array([[3, 5, 7, 7], [2, 4, 4, 4]]))
    work = real_work(config, 4, rolled)
    real = 3 + 5 + 7 + 2 + 4
    assert work["active_decisions"] == pytest.approx(5 / 8)
    assert work["real_node_slots"] == pytest.approx(real / (8 * full))
    assert work["real_node_slots_scanned"] == pytest.approx(real / (2 * (2 * first_slots + 2 * last_slots)))


def test_scaling_parts_split_the_median_by_op_time_shares():
    """Each part's estimate is its share of the profiled op time (both threads) times the
    measured median; ratios are against the smallest N's row. By hand, two rows."""
    rows = [{"nodes": 16, "edges": 32, "median_s": 0.2, "memory": {"total": 4800}},
            {"nodes": 32, "edges": 64, "median_s": 0.5, "memory": {"total": 19200}}]
    rows[0]["parts"] = part_estimates({"GNN_L": 30.0, "GNN_P": 10.0, "rest": 60.0}, 0.2)  # 100 ms of op time
    rows[1]["parts"] = part_estimates({"GNN_L": 90.0, "GNN_P": 10.0, "rest": 150.0}, 0.5)  # 250 ms
    add_ratios(rows)
    assert rows[0]["parts"]["est_ms"] == pytest.approx({"GNN_L": 60.0, "GNN_P": 20.0, "rest": 120.0})
    assert rows[1]["parts"]["est_ms"] == pytest.approx({"GNN_L": 180.0, "GNN_P": 20.0, "rest": 300.0})
    assert rows[1]["parts"]["op_ratio_to_smallest"] == pytest.approx({"GNN_L": 3.0, "GNN_P": 1.0, "rest": 2.5})
    assert rows[0]["parts"]["op_ratio_to_smallest"] == pytest.approx({"GNN_L": 1.0, "GNN_P": 1.0, "rest": 1.0})
    assert [r["time_ratio_to_smallest"] for r in rows] == pytest.approx([1.0, 2.5])
    assert [r["memory_per_node_edge"] for r in rows] == pytest.approx([100.0, 200.0])


def test_machine_info_is_provenance_plus_what_changes_benchmark_numbers():
    info = harness.machine_info()
    base = provenance.machine()
    assert {k: info[k] for k in base} == base
    assert {"cpu_flags", "jax", "backend", "devices", "date", "load_start", "xla_flags"} <= set(info)
    assert set(info["cpu_flags"]) <= set(harness.CPU_FLAGS) and len(info["load_start"]) == 3
    assert info["jax"] == jax.__version__ and info["backend"] == jax.default_backend()


def test_scaling_plot_is_written_whole(tmp_path):
    """The plot is its own Figure on an Agg canvas, saved through a temporary file: a PNG at
    the path, nothing left beside it."""
    row = {"nodes": 16, "median_s": 0.01, "memory": {"total": 2 ** 20},
           "parts": {"est_ms": {"GNN_L": 4.0, "GNN_P": 3.0, "rest": 3.0}}}
    plot_scaling({"batch": 2, "proxy": [row, dict(row, nodes=32)], "full_graph": []}, tmp_path / "scaling.png")
    assert (tmp_path / "scaling.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["scaling.png"]


def _named_op_time_us(out) -> float:
    """The trace's op time (us, summed over the profiled calls) of the program's instructions that
    carry an `op_name`, read from the files a profile wrote under `out`, apart from `trace`'s
    own parsing: what the profile must attribute, every op of it to one part."""
    named = {line.split(" = ", 1)[0].strip().removeprefix("ROOT ").lstrip("%")
             for line in (out / "program.hlo.txt").read_text().splitlines() if " = " in line and 'op_name="' in line}
    trace_file = sorted(out.glob("trace/**/*.trace.json.gz"), key=lambda p: p.stat().st_mtime)[-1]
    events = json.load(gzip.open(trace_file))["traceEvents"]
    return sum(e["dur"] for e in events if e.get("ph") == "X" and e["name"] in named)


@pytest.mark.slow  # every section's programs compiled at tiny sizes: minutes; `make test-all` runs it
def test_quick_bench_runs_end_to_end(shared_data, tmp_path):
    out = tmp_path / "bench"
    assert bench_run.main(["--out", str(out), "--quick", "--data", str(shared_data)]) == 0
    assert harness.active_watchdog() is None  # its watch ended: it must not kill the caller later
    results = json.loads((out / "results.json").read_text())
    assert set(bench_run.RESULT_KEYS) <= set(results)
    assert results["provenance"]["versions"]["jax"] == jax.__version__ and "dirty" in results["provenance"]
    assert results["provenance"]["commit"] == provenance.git_state()["commit"]
    assert results["machine"]["cpu"] == provenance.cpu_model() and "cpu_flags" in results["machine"]
    assert (out / "scaling.png").read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in out.iterdir()) == ["results.json", "scaling.png", "synth_small"]  # no partial, no temp
    for size, r in results["rollout"].items():
        assert r["jit"]["episodes_per_s"] > 0 and r["host"]["episodes_per_s"] > 0, size
        assert r["agreement"]["same_trajectory"] == 1.0, size  # real graphs: the same trajectories
        assert r["flops_scan"]["total"] > 0 and r["jit_scan"]["episodes_per_s"] > 0
        assert r["agreement_scan"]["same_trajectory"] == 1.0, size  # early exit changes nothing
    assert results["train"]["step"]["flops"]["total"] > 0
    assert results["breakdown"]["pieces"] and results["scaling"]["proxy"] and results["scaling"]["full_graph"]
    parts = results["scaling"]["proxy"][0]["parts"]
    # the profiler found both GNNs and the rest (pooling, unpooling, policy)
    assert parts["op_ms"]["GNN_L"] > 0 and parts["op_ms"]["GNN_P"] > 0 and parts["op_ms"]["rest"] > 0
    assert results["targets"]
    assert set(results["presets"]["rows"]) == {"tiny", "tiny_local"} and results["presets"]["egp_over_local"] > 0
    assert (out / "synth_small" / "manifest.json").is_file()  # the presets' data went with the results
    work = results["train"]["step"]["real_work"]
    assert 0 < work["real_node_slots"] <= work["real_node_slots_scanned"] < work["active_decisions"] <= 1
    assert results["presets"]["rows"]["tiny"]["real_work"]["real_node_slots_scanned"] > 0
    assert len(results["machine"]["load_start"]) == 3 and len(results["machine"]["load_end"]) == 3


@pytest.mark.slow  # a profiled compile and run (~20 s): a check of the bench tools, `make test-all` runs it
def test_profile_attributes_op_time_to_both_gnns(tmp_path, capsys):
    """The profiling tool maps executed XLA ops back to the planner's parts."""
    from experiments.bench import profile

    result = profile.profile(nodes=16, batch=2, reps=2, out=tmp_path, top=3)
    assert {"GNN_L (pooling GNN)", "GNN_P (planning GNN)"} <= set(result["parts_ms"])
    # every named op of the program's trace is attributed once, per call
    assert result["op_ms"] == pytest.approx(_named_op_time_us(tmp_path) / 2 / 1e3)
    assert (tmp_path / "program.hlo.txt").exists() and "GNN_L" in capsys.readouterr().out


@pytest.mark.slow  # a profiled train step on the real graphs (~40 s): `make test-all` runs it
def test_step_profile_splits_a_train_step_into_its_parts(shared_data, tmp_path):
    """Every part of a (tiny) train step gets op time, forward and backward, and every named op
    of the step's trace lands in the parts."""
    from experiments.bench import profile

    result = profile.profile_step(batch=2, reps=1, out=tmp_path, top=3, data_dir=shared_data,
                                  settings=quick_settings())
    parts = result["parts_ms"]
    assert result["op_ms"] == pytest.approx(_named_op_time_us(tmp_path) / 1e3)
    for part in ("planner GNN_L", "planner GNN_P", "decoder, decisions", "instruction encoder"):
        for direction in ("forward", "backward"):
            assert parts.get(f"{direction:8s} {part}", 0.0) > 0, (direction, part)


def test_capacity_probe_counts_the_greedy_explorers_graph():
    """`experiments.bench.capacity`: each decision visits the frontier node revealing the most
    new nodes; a visited-visited pair holds two edges (forward, backward), a frontier one."""
    from experiments.bench.capacity import greedy_explorer

    # A star 0 - {1, 2, 3}, and 3 - {4, 5}.
    neighbors = [{1, 2, 3}, {0}, {0}, {0, 4, 5}, {3}, {3}]
    assert greedy_explorer(neighbors, 1, 0) == (2, 1)
    assert greedy_explorer(neighbors, 1, 1) == (4, 2 + 1 + 1)  # 0 visited: 1-0 twice, 0-2, 0-3
    assert greedy_explorer(neighbors, 1, 2) == (6, 2 + 1 + 2 + 1 + 1)  # 3 (two new) before 2 (none)
    assert greedy_explorer(neighbors, 1, 9) == (6, 10)  # every node visited: five pairs, two edges each
