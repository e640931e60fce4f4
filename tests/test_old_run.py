"""A run folder written before the package was split into subpackages still restores,
evaluates and resumes, to what the old code logged (result tables are trained across sessions
and code changes)."""
import json
import pathlib
import shutil

import pytest

from egp_jax.evaluation import evaluate
from egp_jax.training import runs, train

FIXTURE = pathlib.Path(__file__).parent / "fixtures" / "run_a93d58b"
METRICS = ("success_rate", "spl", "ndtw", "nav_error", "trajectory_length")


@pytest.fixture(scope="module")
def old_run(tmp_path_factory) -> pathlib.Path:
    base = tmp_path_factory.mktemp("old_run")
    run_dir = base / "run"
    shutil.copytree(FIXTURE, run_dir)
    (run_dir / "README.md").unlink()
    config = json.loads((run_dir / "config.json").read_text())
    config["data"]["data_dir"] = str(base / "data" / "synth_small")
    (run_dir / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))
    train.prepare_dataset(runs.read_run_config(run_dir), progress=False)  # the same generator, seed 0
    return run_dir


def _logged_eval(run_dir: pathlib.Path, step: int) -> dict:
    return next(e["eval"] for e in runs.read_events(run_dir) if e.get("event") == "eval" and e["step"] == step)


def _assert_same(summary: dict, logged: dict) -> None:
    for key in METRICS:
        assert summary[key] == pytest.approx(logged[key], abs=1e-4), key


def test_old_best_checkpoint_evaluates_as_logged(old_run):
    run = runs.load_run(old_run, ["val_seen", "val_unseen"], checkpoint="best")
    assert run.step == 10
    logged = _logged_eval(old_run, 10)
    fn = evaluate.model_rollout_fn(run.agent, run.config.rollout, run.train_state.params,
                                   evaluate.stream_slots(run.config.eval_batch_size, run.mesh))
    for split in ("val_seen", "val_unseen"):
        result = evaluate.evaluate_split(fn, run.dataset, split, batch_size=run.config.eval_batch_size,
                                         key=runs.eval_key(run.config), max_episodes=run.config.data.max_eval_episodes,
                                         progress=False, mesh=run.mesh)
        _assert_same(result.summary, logged[split])


def test_old_run_resumes_to_the_logged_end(old_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(old_run, run_dir)
    shutil.rmtree(run_dir / "checkpoints_best")  # resume from the latest checkpoint, step 5
    cfg = runs.read_run_config(run_dir)
    train.train(cfg, run_dir, resume=True, progress=False)
    events = runs.read_events(run_dir)
    compiles = [e["step"] for e in events if e.get("event") == "compile"]
    assert len(compiles) == 2 and compiles[1] > 5, compiles  # the old run's compile, then the resumed one past step 5
    logged = _logged_eval(old_run, 10)
    resumed = [e for e in events if e.get("event") == "eval" and e["step"] == 10][-1]["eval"]
    for split in ("val_seen", "val_unseen"):
        _assert_same(resumed[split], logged[split])
