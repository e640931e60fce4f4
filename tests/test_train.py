"""Training: the batch order, the optimiser, the jitted step learns, run folders, resume and kill."""
import dataclasses
import gc
import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap
import weakref

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from egp_jax import compiled, errors
from egp_jax import config as config_lib
from egp_jax import presets
from egp_jax.config import OptimConfig
from egp_jax.env.dataset import load_vocab
from egp_jax.env.episodes import load_r2r_entries, split_path
from egp_jax.env.world import load_world
from egp_jax.errors import DataError
from egp_jax.evaluation import scoring
from egp_jax import parallel
from egp_jax.training import checkpoint, runs, train
from egp_jax.training import state as state_lib

REPO = pathlib.Path(__file__).resolve().parents[1]
STEPS = 8
EVAL_EPISODES = 6  # the first two paths' instructions (three each), so the scorer can check them


def tiny_config(data_dir: pathlib.Path, **changes) -> config_lib.Config:
    cfg = presets.get("tiny")
    cfg = dataclasses.replace(
        cfg, data=dataclasses.replace(cfg.data, data_dir=str(data_dir), max_eval_episodes=EVAL_EPISODES),
        num_iterations=STEPS, eval_every=4, log_every=2, checkpoint_every=2, max_checkpoints=2, eval_batch_size=8,
    )
    return dataclasses.replace(cfg, **changes)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> pathlib.Path:
    """A synth_small folder that does not exist yet: the first test to load it generates it."""
    return tmp_path_factory.mktemp("data") / "synth_small"


@pytest.fixture(scope="module")
def full_run(data_dir, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "full"
    out = train.train(tiny_config(data_dir), run_dir=run_dir, progress=False)
    return run_dir, out


# ---------------------------------------------------------------------------------------------
# Pure parts


@pytest.mark.parametrize("seed, num_episodes, batch_size", [(0, 10, 5), (3, 10, 4), (1, 7, 7), (2, 5, 8)])
def test_batch_order_is_a_permutation_per_epoch(seed, num_episodes, batch_size):
    steps = 3 * num_episodes  # a whole number of epochs
    stream = np.concatenate([state_lib.batch_indices(seed, s, num_episodes, batch_size) for s in range(steps)])
    for epoch in stream.reshape(-1, num_episodes):
        assert sorted(epoch) == list(range(num_episodes))
    # A pure function of (seed, step): recomputed out of order, it is the same.
    again = [state_lib.batch_indices(seed, s, num_episodes, batch_size) for s in reversed(range(steps))][::-1]
    np.testing.assert_array_equal(np.concatenate(again), stream)
    other = np.concatenate([state_lib.batch_indices(seed + 1, s, num_episodes, batch_size) for s in range(steps)])
    assert not np.array_equal(other, stream)


@pytest.mark.parametrize("clip", [0.0, 0.1, 1.0])
def test_optimizer_is_clipped_adam(clip):
    params = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.ones(3)}
    cfg = OptimConfig(learning_rate=3e-2, grad_clip_norm=clip)
    adam = optax.adam(cfg.learning_rate)
    reference = optax.chain(optax.clip_by_global_norm(clip), adam) if clip > 0 else adam
    ours = state_lib.make_optimizer(cfg)
    s_ref, s_ours, p_ref, p_ours = reference.init(params), ours.init(params), params, params
    for k in range(3):
        grads = jax.tree.map(lambda p: (k + 1.0) * jnp.sin(p + k), params)
        u_ref, s_ref = reference.update(grads, s_ref, p_ref)
        u_ours, s_ours = ours.update(grads, s_ours, p_ours)
        p_ref, p_ours = optax.apply_updates(p_ref, u_ref), optax.apply_updates(p_ours, u_ours)
    chex.assert_trees_all_close(p_ours, p_ref, rtol=0, atol=0)


# Each ablation changes what its name says and nothing else (the paper's Table 3 rows).
ABLATION_FIELDS = {
    "local": {"agent.policy"},
    "mp0": {"agent.planner.pool_steps", "agent.planner.plan_steps"},
    "mp0_channels1": {"agent.planner.pool_steps", "agent.planner.plan_steps", "agent.planner.num_channels"},
    "channels1": {"agent.planner.num_channels"},
    "graphdim_x3": {"agent.planner.plan_dim", "agent.planner.num_channels"},
    "topk3": {"rollout.top_k", "rollout.ranker_loss"},
    "topk4": {"rollout.top_k", "rollout.ranker_loss"},
    "topk5": {"rollout.top_k", "rollout.ranker_loss"},
    "topk10": {"rollout.top_k", "rollout.ranker_loss"},
    "ranker_loss": {"rollout.ranker_loss"},
    "sup_shortest": {"rollout.supervision"},
    "sup_furthest": {"rollout.supervision"},
    "full_graph": {"agent.planner.full_graph"},
    "pool_proxies": {"agent.planner.pool_norm"},
    "no_route_updates": {"rollout.update_along_route"},
    "no_vision": {"data.features"},
}


@pytest.mark.parametrize("base", ["synth", "r2r"])
def test_each_ablation_changes_only_what_it_names(base):
    suffixes = {n[len(base) + 1:] for n in presets.PRESETS if n.startswith(base + "_")}
    assert set(ABLATION_FIELDS) <= suffixes, set(ABLATION_FIELDS) - suffixes
    for name, fields in ABLATION_FIELDS.items():
        changed = set(train.config_differences(presets.get(base), presets.get(f"{base}_{name}"))) - {"name"}
        assert changed == fields, (name, changed)
    x3 = presets.get(f"{base}_graphdim_x3").agent.planner
    assert (x3.num_channels, x3.plan_dim) == (1, 3 * presets.get(base).agent.planner.plan_dim)


@pytest.mark.parametrize("name, size", [("synth", "default"), ("synth_small", "small"), ("synth_large", "large"),
                                        ("R2R", None), ("synthetic", None)])
def test_synth_size_of(name, size):
    assert train.synth_size_of(pathlib.Path("x") / name) == size


def test_missing_synth_data_is_generated(tmp_path):
    cfg = tiny_config(tmp_path / "synth_small")
    with pytest.raises(DataError, match="make data"):
        train.prepare_dataset(cfg, generate_data=False, progress=False)
    dataset = train.prepare_dataset(cfg, progress=False)
    assert (tmp_path / "synth_small" / "manifest.json").is_file()
    assert set(dataset.splits) == {"train", "val_seen", "val_unseen"} and len(dataset.splits["train"]) > 0
    with pytest.raises(DataError, match="not found"):
        train.prepare_dataset(tiny_config(tmp_path / "elsewhere"), progress=False)


# ---------------------------------------------------------------------------------------------
# Learning


def test_loss_falls_on_a_fixed_batch(data_dir):
    cfg = tiny_config(data_dir)
    dataset = train.prepare_dataset(cfg, progress=False)
    cfg = state_lib.effective_config(cfg, dataset)
    mesh = parallel.make_mesh(1)  # as `train` does: the two share one compile
    state = state_lib.fresh_train_state(cfg, dataset, mesh)
    step = state_lib.make_train_step(state_lib.make_agent(cfg), cfg.rollout, cfg.optim, mesh)
    batch = parallel.shard_batch(dataset.splits["train"].batch(np.arange(cfg.batch_size)), mesh)
    sim_params = parallel.replicate(dataset.sim_params, mesh)  # placed as `train` places it: one trace
    losses = []
    for _ in range(14):
        state, metrics = step(state, sim_params, batch)
        losses.append(float(metrics.loss))
    chex.assert_tree_all_finite((state.params, metrics))
    assert int(state.step) == 14
    assert np.mean(losses[-3:]) < 0.75 * np.mean(losses[:3]), losses
    assert float(metrics.target_accuracy) > 0.5


def test_run_folder(full_run, data_dir):
    run_dir, out = full_run
    # config.json by hand: the fields this test set, and what the data implied (the vocabulary size).
    vocab_size = len(load_vocab(tiny_config(data_dir).data))
    written = json.loads((run_dir / runs.CONFIG_FILE).read_text())
    assert {k: written[k] for k in ("name", "batch_size", "eval_batch_size", "num_iterations", "eval_every",
                                    "log_every", "checkpoint_every", "max_checkpoints")} == {
        "name": "tiny", "batch_size": 8, "eval_batch_size": 8, "num_iterations": STEPS, "eval_every": 4,
        "log_every": 2, "checkpoint_every": 2, "max_checkpoints": 2}
    assert written["data"]["data_dir"] == str(data_dir) and written["data"]["max_eval_episodes"] == EVAL_EPISODES
    assert written["data"]["eval_splits"] == ["val_seen", "val_unseen"]
    assert (written["agent"]["vocab_size"], written["agent"]["policy"], written["agent"]["activation"],
            written["agent"]["planner"]["dtype"], written["rollout"]["supervision"]) == (
        vocab_size, "egp", "relu", "float32", "graph_ndtw")
    # Read back, it is the config the run was given, field for field and type for type (tuples,
    # enums, the activation function, dtypes): a field lost or read back otherwise differs.
    cfg = runs.read_run_config(run_dir)
    given = tiny_config(data_dir)
    assert cfg == dataclasses.replace(given, agent=dataclasses.replace(given.agent, vocab_size=vocab_size))
    assert out["step"] == STEPS and int(out["train_state"].step) == STEPS
    events = [json.loads(line) for line in (run_dir / runs.METRICS_FILE).read_text().splitlines()]
    train_steps = [e["step"] for e in events if e["event"] == "train"]
    eval_events = [e for e in events if e["event"] == "eval"]
    assert train_steps == [2, 4, 6, 8]
    assert [e["step"] for e in eval_events] == [4, 8]
    for e in events:
        if e["event"] == "train":
            # The throughput is the batch over the measured seconds per step (a window of log_every
            # steps; the first one's compile is left out), not a count of steps or of windows.
            assert e["loss"] > 0 and e["num_invalid_steps"] == 0
            assert e["episodes_per_s"] * e["s_per_step"] == pytest.approx(cfg.batch_size, rel=1e-9)
    for e in eval_events:
        assert set(e["eval"]) == {"val_seen", "val_unseen"}
        assert e["eval"]["val_unseen"]["num_episodes"] == EVAL_EPISODES
    # Latest: bounded; best: the best val_unseen SPL seen.
    assert sorted(int(p.name) for p in (run_dir / checkpoint.LATEST_DIR).iterdir() if p.name.isdigit()) == [6, 8]
    best_spl = max(e["eval"]["val_unseen"]["spl"] for e in eval_events)
    (best_step,) = [int(p.name) for p in (run_dir / checkpoint.BEST_DIR).iterdir() if p.name.isdigit()]
    problem, info = checkpoint.verify(run_dir / checkpoint.BEST_DIR / str(best_step))
    assert problem is None and info["score"] == pytest.approx(best_spl)
    assert out["best"]["step"] == best_step
    assert not (run_dir / runs.CURVES_FILE).exists()  # train() draws nothing: its callers do (the CLI, tests/test_faults.py)


def test_final_submission_scores_as_reported(full_run):
    run_dir, out = full_run
    cfg = runs.read_run_config(run_dir)
    files = out["files"]["val_unseen"]
    submission = scoring.read_submission(files["submission"])
    entries = load_r2r_entries(split_path(cfg.data.data_dir, "val_unseen"))
    evaluated = [e for e in entries[:2]]
    assert sum(len(e["instructions"]) for e in evaluated) == EVAL_EPISODES
    world = load_world(pathlib.Path(cfg.data.data_dir) / "connectivity", {e["scan"] for e in evaluated})
    summary, _ = scoring.score_submission(world, evaluated, submission)
    reported = json.loads(pathlib.Path(files["metrics"]).read_text())
    assert summary["num_episodes"] == reported["num_episodes"] == EVAL_EPISODES
    for key in ("success_rate", "oracle_success_rate", "spl", "ndtw", "sdtw", "cls", "nav_error", "trajectory_length"):
        assert summary[key] == pytest.approx(reported[key], abs=1e-4), key
    assert out["final"]["val_unseen"] == reported


def leaves_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _events(run_dir):
    return [json.loads(line) for line in (run_dir / runs.METRICS_FILE).read_text().splitlines()]


def _comparable(events):
    """The logged numbers that must not depend on interruptions (not times or throughput)."""
    keep = ("loss", "grad_norm", "target_accuracy", "eval")
    return [(e["event"], e["step"], {k: e[k] for k in keep if k in e}) for e in events
            if e["event"] not in ("compile", "start")]


def test_resume_reaches_the_uninterrupted_parameters(full_run, data_dir, tmp_path):
    run_dir, out = full_run
    half = tmp_path / "half"
    train.train(tiny_config(data_dir, num_iterations=STEPS // 2), run_dir=half, progress=False)
    resumed = train.train(tiny_config(data_dir), run_dir=half, resume=True, progress=False)
    assert resumed["steps_run"] == STEPS // 2
    leaves_equal(resumed["train_state"], out["train_state"])
    assert _comparable(_events(half)) == _comparable(_events(run_dir))  # the same seed, the same metrics


def test_killed_run_resumes_past_a_partial_checkpoint(full_run, data_dir, tmp_path):
    """A process killed (SIGKILL) in the middle of saving step 6 leaves that step without its
    integrity record; --resume warns about it, continues from step 4 and ends where an
    uninterrupted run ends."""
    run_dir, out = full_run
    killed = tmp_path / "killed"
    cfg_path = tmp_path / "config.json"
    cfg_path.write_text(config_lib.to_json(tiny_config(data_dir)))
    driver = textwrap.dedent("""
        import os, signal, sys
        from egp_jax.training import checkpoint, train
        from egp_jax import config
        from egp_jax import xla_setup
        xla_setup.enable_default_compilation_cache()  # the session's folder, inherited (tests/conftest.py)
        write = checkpoint.write_integrity
        def write_or_die(step_dir, info):
            if step_dir.parent.name == checkpoint.LATEST_DIR and step_dir.name == "6":
                os.kill(os.getpid(), signal.SIGKILL)
            write(step_dir, info)
        checkpoint.write_integrity = write_or_die
        cfg = config.from_json(open(sys.argv[1]).read())
        train.train(cfg, run_dir=sys.argv[2], progress=False)
    """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", driver, str(cfg_path), str(killed)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr[-3000:]
    assert (killed / checkpoint.LATEST_DIR / "6").is_dir()
    problem, _ = checkpoint.verify(killed / checkpoint.LATEST_DIR / "6")
    assert problem == f"no {checkpoint.INTEGRITY_FILE} (the save did not finish)"  # killed before its record
    with pytest.warns(checkpoint.CheckpointWarning, match=r"checkpoints/6"):
        resumed = train.train(tiny_config(data_dir), run_dir=killed, resume=True, progress=False)
    assert resumed["steps_run"] == STEPS - 4
    leaves_equal(resumed["train_state"], out["train_state"])
    assert _comparable(_events(killed)) == _comparable(_events(run_dir))


def test_existing_run_needs_resume(full_run, data_dir):
    run_dir, _ = full_run
    with pytest.raises(ValueError, match="--resume"):
        train.train(tiny_config(data_dir), run_dir=run_dir, progress=False)


def _files(root: pathlib.Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_restart_moves_the_previous_run_aside_whole_and_starts_over(full_run, data_dir, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(full_run[0], run_dir)
    before = _files(run_dir)
    out = train.train(tiny_config(data_dir, num_iterations=2), run_dir=run_dir, restart=True, progress=False)
    (aside,) = (run_dir / runs.RESTARTED_DIR).iterdir()
    assert _files(aside) == before  # every file of the previous run, unchanged: nothing deleted
    assert out["steps_run"] == 2 and [e["step"] for e in _events(run_dir) if e["event"] == "start"] == [0]
    assert checkpoint.checkpoint_steps(run_dir)[checkpoint.LATEST_DIR] == [2]


def test_a_torn_log_line_is_kept_aside_by_a_resume_never_silently_dropped(full_run, data_dir, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(full_run[0], run_dir)
    good = _events(run_dir)
    with open(run_dir / runs.METRICS_FILE, "a") as f:
        f.write('{"event": "train", "st')  # a write torn by a kill
    with pytest.warns(runs.MetricsLogWarning, match=f"line {len(good) + 1} is not a metrics event"):
        assert runs.read_events(run_dir) == good
    train.train(tiny_config(data_dir), run_dir=run_dir, resume=True, progress=False)  # at its end: re-evaluates
    (kept,) = [json.loads(line) for line in (run_dir / runs.BAD_LINES_FILE).read_text().splitlines()]
    assert (kept["line"], kept["text"]) == (len(good) + 1, '{"event": "train", "st')
    assert "kept aside" in capsys.readouterr().err
    assert runs.scan_events(run_dir)[1] == []  # the log itself holds events only
    assert _comparable(_events(run_dir)) == _comparable(good)


def test_resume_refuses_checkpoints_orbax_cannot_read_and_changes_nothing(data_dir, tmp_path):
    """The `features="auto"` data folder regenerated with another feature size: the same config,
    parameters of another shape. No checkpoint restores; the refusal names each step and
    orbax's reason, and the folder is byte-identical afterwards."""
    data = tmp_path / "synth_small"
    shutil.copytree(data_dir, data)
    run_dir = tmp_path / "run"
    train.train(tiny_config(data, num_iterations=4), run_dir=run_dir, progress=False)
    from egp_jax.env import synth

    synth.generate(data, seed=0, size="small", feature_size=32, progress=False)
    before = _files(run_dir)
    with pytest.raises(errors.RunFolderError) as refusal:
        train.train(tiny_config(data, num_iterations=4), run_dir=run_dir, resume=True, progress=False)
    message = str(refusal.value)
    assert "step 4: " in message and "step 2: " in message and message.count("orbax cannot restore") == 2, message
    assert "Nothing was changed" in message and "--restart" in message
    assert _files(run_dir) == before


def test_an_unknown_selection_metric_is_refused_before_anything_is_written(data_dir, tmp_path):
    with pytest.raises(ValueError, match="select_metric must be one of spl, ndtw.*got 'nope'"):
        train.train(tiny_config(data_dir, select_metric="nope"), run_dir=tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_resume_refuses_a_different_model(full_run, data_dir):
    run_dir, _ = full_run
    cfg = tiny_config(data_dir, optim=OptimConfig(learning_rate=1e-2))
    with pytest.raises(ValueError, match="optim.learning_rate"):
        train.train(cfg, run_dir=run_dir, resume=True, progress=False)


def test_more_devices_than_visible_is_an_error(data_dir, tmp_path):
    cfg = tiny_config(data_dir, devices=jax.device_count() + 1)
    with pytest.raises(ValueError, match="visible"):
        train.train(cfg, run_dir=tmp_path / "r", progress=False)


def _memory_maps() -> int:
    with open("/proc/self/maps") as f:
        return sum(1 for _ in f)


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="counts memory maps, a Linux /proc file")
def test_released_programs_give_back_their_memory_maps(data_dir):
    """A compiled step holds thousands of memory maps until `release_compiled_programs` drops
    the cached step: a table of many models in one process must not run out of them."""
    cfg = tiny_config(data_dir)
    dataset = train.prepare_dataset(cfg, progress=False)
    cfg = state_lib.effective_config(cfg, dataset)
    mesh = parallel.make_mesh(1)
    step = state_lib.make_train_step(state_lib.make_agent(cfg), cfg.rollout, cfg.optim, mesh)
    state = state_lib.fresh_train_state(cfg, dataset, mesh)
    batch = parallel.shard_batch(dataset.splits["train"].batch(np.arange(cfg.batch_size)), mesh)
    jax.block_until_ready(step(state, parallel.replicate(dataset.sim_params, mesh), batch))
    held = weakref.ref(step)
    del step
    gc.collect()
    assert held() is not None  # the cache keeps it, as training relies on
    holding = _memory_maps()
    compiled.release_compiled_programs()
    assert held() is None
    assert _memory_maps() < holding - 100, (holding, _memory_maps())
