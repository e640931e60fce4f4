"""Evaluation: the one batched loop (reference agents and models), submissions, run folders."""
import dataclasses
import json
import pathlib
import types

import jax
import numpy as np
import pytest

from egp_jax import cli
from egp_jax.agent import rollout as rollout_lib
from egp_jax import config as config_lib
from egp_jax import presets
from egp_jax.env import synth
from egp_jax.env.dataset import DataConfig, load_dataset
from egp_jax.env.episodes import load_r2r_entries, split_path
from egp_jax.env.world import load_world
from egp_jax.evaluation import evaluate, scoring
from egp_jax import parallel
from egp_jax.training import checkpoint, run_evaluation, runs, train
from egp_jax.training import state as state_lib

SPLITS = ("val_seen", "val_unseen")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("data") / "synth_small"
    synth.generate(out, size="small", progress=False)
    return out


@pytest.fixture(scope="module")
def dataset(data_dir):
    return load_dataset(DataConfig(data_dir=str(data_dir), features="none"), list(SPLITS))


def _score_file(data_dir, split, submission):
    entries = load_r2r_entries(split_path(data_dir, split))
    world = load_world(pathlib.Path(data_dir) / "connectivity", {e["scan"] for e in entries})
    return scoring.score_submission(world, entries, submission)[0]


def _max_hops(dataset, split):
    return evaluate.reference_scan_hops(dataset.splits[split])


@pytest.mark.parametrize("split", SPLITS)
def test_shortest_agent_is_perfect_and_scores_the_same_offline(dataset, data_dir, split):
    fn = evaluate.reference_rollout_fn("shortest", _max_hops(dataset, split))
    result = evaluate.evaluate_split(fn, dataset, split, batch_size=16, key=jax.random.key(0), progress=False,
                                     mesh=parallel.make_mesh(1))
    s = result.summary
    assert s["num_episodes"] == len(dataset.splits[split])
    assert s["success_rate"] == 1.0 and s["oracle_success_rate"] == 1.0
    assert s["nav_error"] == pytest.approx(0.0, abs=1e-6) and s["spl"] == pytest.approx(1.0, abs=1e-5)
    assert s["num_trajectory_overflow"] == 0 and s["mean_invalid_steps"] == 0
    offline = _score_file(data_dir, split, result.submission)
    for key in ("success_rate", "spl", "ndtw", "cls", "trajectory_length"):
        assert offline[key] == pytest.approx(s[key], abs=1e-4), key


def test_same_key_same_metrics_and_padding_does_not_matter(dataset):
    fn = evaluate.reference_rollout_fn("random", _max_hops(dataset, "val_unseen"))
    runs = [evaluate.evaluate_split(fn, dataset, "val_unseen", batch_size=b, key=jax.random.key(k), progress=False)
            for b, k in ((16, 3), (16, 3), (16, 4))]
    assert runs[0].summary == runs[1].summary and runs[0].submission == runs[1].submission
    assert runs[0].submission != runs[2].submission  # the key matters: the random agent's headings differ
    # A batch size that leaves a padded last batch gives the same per-episode numbers (one key per batch,
    # so compare a deterministic agent).
    stop = evaluate.reference_rollout_fn("stop", 2)
    a = evaluate.evaluate_split(stop, dataset, "val_unseen", batch_size=7, key=jax.random.key(0), progress=False)
    b = evaluate.evaluate_split(stop, dataset, "val_unseen", batch_size=32, key=jax.random.key(0), progress=False)
    for name in a.per_episode:
        np.testing.assert_array_equal(a.per_episode[name], b.per_episode[name])


def test_max_episodes(dataset):
    fn = evaluate.reference_rollout_fn("stop", 2)
    r = evaluate.evaluate_split(fn, dataset, "val_seen", batch_size=4, key=jax.random.key(0), max_episodes=5,
                                progress=False)
    assert r.summary["num_episodes"] == 5 and len(r.submission) == 5
    assert [s["instr_id"] for s in r.submission] == list(dataset.splits["val_seen"].instr_ids[:5])


def test_random_walk_length_and_the_agent_command(dataset, data_dir, tmp_path, capsys):
    """`egp agent --num-hops N --max-episodes M`: the random walk takes at most N hops (exactly N
    where the graph allows), over the split's first M episodes."""
    episodes = 6
    code = cli.main(["agent", "--kind", "random", "--split", "val_unseen", "--data", str(data_dir), "--num-hops", "2",
                     "--max-episodes", str(episodes), "--batch-size", "4", "--out", str(tmp_path / "walk.json")])
    assert code in (0, None)
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    submission = json.loads((tmp_path / "walk.json").read_text())
    assert summary["num_episodes"] == episodes and len(submission) == episodes
    hops = [len(s["trajectory"]) - 1 for s in submission]
    assert max(hops) == 2 and min(hops) >= 1, hops
    with pytest.raises(ValueError, match="num_hops"):
        evaluate.reference_rollout_fn("random", max_hops=3, num_hops=4)


def test_format_table_rows_and_scale():
    summary = {"trajectory_length": 9.5, "nav_error": 2.25, "success_rate": 0.5, "oracle_success_rate": 0.75,
               "spl": 0.4, "ndtw": 0.6, "sdtw": 0.35, "cls": 0.55, "num_episodes": 12}
    lines = evaluate.format_table({"val_unseen": summary}).splitlines()
    assert lines[0].split() == ["split", "TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS", "n"]
    assert lines[1].split() == ["val_unseen", "9.50", "2.25", "50.00", "75.00", "40.00", "60.00", "35.00", "55.00", "12"]


# ---------------------------------------------------------------------------------------------
# Run folders


def make_run(data_dir: pathlib.Path, run_dir: pathlib.Path) -> config_lib.Config:
    """A run folder holding an untrained tiny model at step 0 (no training compile needed)."""
    cfg = presets.get("tiny")
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=str(data_dir)), eval_batch_size=8)
    dataset = train.prepare_dataset(cfg, progress=False)
    cfg = state_lib.effective_config(cfg, dataset)
    run_dir.mkdir(parents=True)
    (run_dir / runs.CONFIG_FILE).write_text(config_lib.to_json(cfg))
    state = state_lib.fresh_train_state(cfg, dataset, parallel.make_mesh(1))
    with checkpoint.RunCheckpoints(run_dir, cfg.max_checkpoints) as ckpts:
        ckpts.latest.save(0, state)
    return cfg


@pytest.fixture(scope="module")
def run_dir(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    make_run(data_dir, out)
    return out


def test_evaluate_run_writes_scorable_files_and_repeats(run_dir, data_dir, tmp_path, capsys):
    with pytest.warns(checkpoint.CheckpointWarning, match="no intact best checkpoint"):
        first = run_evaluation.evaluate_run(run_dir, out_dir=tmp_path / "a", progress=False)
    table = capsys.readouterr().out
    assert "SPL" in table and "val_unseen" in table and "step 0" in table
    assert set(first) == set(SPLITS)
    for split in SPLITS:
        entries = load_r2r_entries(split_path(data_dir, split))
        assert first[split]["num_episodes"] == sum(len(e["instructions"]) for e in entries)
        assert first[split]["checkpoint_step"] == 0
        sub = tmp_path / "a" / f"tiny_step0_{split}_submission.json"
        met = json.loads((tmp_path / "a" / f"tiny_step0_{split}_metrics.json").read_text())
        assert met == first[split]
        offline = _score_file(data_dir, split, scoring.read_submission(sub))
        for key in ("success_rate", "oracle_success_rate", "spl", "ndtw", "sdtw", "cls", "nav_error"):
            assert offline[key] == pytest.approx(met[key], abs=1e-4), key
    again = run_evaluation.evaluate_run(run_dir, splits="val_unseen", checkpoint="latest", out_dir=tmp_path / "b",
                                  progress=False)
    assert again["val_unseen"] == first["val_unseen"]  # same checkpoint and seed: same metrics


def test_evaluate_run_unknown_step(run_dir):
    with pytest.raises(ValueError, match="no checkpoint at step 7"):
        run_evaluation.evaluate_run(run_dir, splits="val_unseen", checkpoint=7, progress=False)


def test_cli_eval(run_dir, tmp_path, capsys):
    code = cli.main(["eval", "--run", str(run_dir), "--split", "val_unseen", "--checkpoint", "latest",
                     "--out", str(tmp_path)])
    assert code == 0
    assert "val_unseen" in capsys.readouterr().out
    assert (tmp_path / "tiny_step0_val_unseen_submission.json").is_file()
    assert cli.main(["eval", "--run", str(tmp_path / "nowhere")]) == 2


def test_streamed_model_evaluation_equals_the_batched_one(run_dir):
    """`evaluate_run` streams each batch through a quarter as many slots; the metrics and the
    submission are those of the batched rollout."""
    run = runs.load_run(run_dir, ["val_unseen"], checkpoint="latest")
    params = run.train_state.params

    def result(num_slots):
        fn = evaluate.model_rollout_fn(run.agent, run.config.rollout, params, num_slots)
        return evaluate.evaluate_split(fn, run.dataset, "val_unseen", batch_size=8, key=jax.random.key(0),
                                       progress=False)

    batched, streamed = result(None), result(evaluate.stream_slots(8, None))
    # Training and `evaluate_run` always pass a mesh; one device streams, several shard instead.
    assert evaluate.stream_slots(8, None) == evaluate.stream_slots(8, parallel.make_mesh(1)) == 2
    assert evaluate.stream_slots(8, types.SimpleNamespace(size=2)) is None
    assert streamed.submission == batched.submission
    assert batched.per_episode["decisions"].min() < batched.per_episode["decisions"].max()
    for name, value in batched.summary.items():
        assert streamed.summary[name] == pytest.approx(value, abs=1e-6), name


def test_the_teacher_of_shortest_path_supervision_walks_the_shortest_path(dataset, data_dir, tmp_path, capsys):
    """`egp teacher` takes the supervision's target as the action: under shortest-path
    supervision that is the shortest path (every episode within the decision budget succeeds
    with SPL 1, and never jumps), which a policy-driven rollout of an untrained agent is not."""
    decisions = dataset.splits["val_unseen"].max_path_len  # the path's hops and the final STOP
    code = cli.main(["teacher", "--config", "tiny", "--data", str(data_dir), "--split", "val_unseen", "--quiet",
                     "--out", str(tmp_path), "--set", "rollout.supervision=shortest",
                     "--set", f"rollout.max_decisions={decisions}"])
    assert code == 0
    out = capsys.readouterr().out
    assert "teacher of tiny (policy egp, supervision shortest)" in out and "val_unseen" in out
    summary = json.loads((tmp_path / "teacher_tiny_val_unseen_metrics.json").read_text())
    assert summary["num_episodes"] == len(dataset.splits["val_unseen"])
    assert summary["success_rate"] == 1.0 and summary["spl"] == pytest.approx(1.0, abs=1e-6)
    assert summary["decisions"]["jump_share_of_moves"] == 0.0 and summary["num_graph_overflow"] == 0
    assert summary["decisions"]["target_jump_share_of_decisions"] == 0.0  # its targets are its actions
    offline = _score_file(data_dir, "val_unseen", scoring.read_submission(
        tmp_path / "teacher_tiny_val_unseen_submission.json"))
    assert offline["spl"] == pytest.approx(1.0, abs=1e-4)
    with pytest.raises(ValueError, match="greedy only"):
        evaluate.model_rollout_fn(None, None, None, num_slots=2, mode=rollout_lib.Mode.TEACHER)
