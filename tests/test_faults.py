"""Fault injection for real: trainings and a result table killed with SIGKILL at each write
point, then resumed, end exactly where an uninterrupted run ends, with no event lost.

The kill comes from `egp_jax.fileio.fault_point` (`EGP_FAULT_AT=<point>[:<n>]`): the process
sends itself SIGKILL the n-th time it reaches the point, so no clean-up of any kind runs. The
points: inside a latest save (`save:checkpoints`: orbax has committed the step, its integrity
record is not written), inside a best save (`save:checkpoints_best`), while metrics.jsonl is
cut back on a resume (`write:metrics.jsonl`: the new log is complete in its temporary file, not
yet renamed), while config.json is written, and while a table's results.json is written.
"""
import json
import os
import pathlib
import signal
import subprocess
import sys

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from egp_jax.env import synth
from egp_jax.training import checkpoint, runs

REPO = pathlib.Path(__file__).resolve().parents[1]
STEPS = 8
# The tiny preset, 8 steps: a log window every 2 steps, an evaluation (and possibly a new best)
# every 4, a latest checkpoint every 2 (kept: 2).
SETTINGS = ["--set", "eval_every=4", "--set", "log_every=2", "--set", "checkpoint_every=2",
            "--set", "max_checkpoints=2", "--set", "eval_batch_size=8", "--set", "data.max_eval_episodes=6"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("data") / "synth_small"
    synth.generate(out, seed=0, size="small", progress=False)
    return out


def _env(fault: str | None = None) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    env.pop("EGP_FAULT_AT", None)
    if fault:
        env["EGP_FAULT_AT"] = fault
    return env


def _train(data_dir: pathlib.Path, run_dir: pathlib.Path, *flags: str, fault: str | None = None,
           expect_kill: bool = False) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "egp_jax", "train", "--config", "tiny", "--data", str(data_dir), "--run",
            str(run_dir), "--iterations", str(STEPS), *SETTINGS, *flags]
    proc = subprocess.run(argv, env=_env(fault), capture_output=True, text=True, timeout=600, cwd=REPO)
    if expect_kill:
        assert proc.returncode == -signal.SIGKILL, f"not killed at {fault}: rc {proc.returncode}\n{proc.stderr[-3000:]}"
    else:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _comparable(run_dir: pathlib.Path) -> list:
    """Every logged number that must not depend on interruptions (not times or throughput)."""
    keep = ("loss", "grad_norm", "target_accuracy", "eval")
    return [(e["event"], e["step"], {k: e[k] for k in keep if k in e}) for e in runs.read_events(run_dir)
            if e["event"] not in ("compile", "start")]


def _final_checkpoints(run_dir: pathlib.Path) -> dict:
    """The newest latest and best checkpoints: each intact, their step and their arrays."""
    out = {}
    for store in (checkpoint.LATEST_DIR, checkpoint.BEST_DIR):
        step = checkpoint.checkpoint_steps(run_dir)[store][-1]
        step_dir = run_dir / store / str(step)
        problem, _ = checkpoint.verify(step_dir)
        assert problem is None, (step_dir, problem)
        with ocp.StandardCheckpointer() as reader:  # no target: plain arrays, enough to compare
            tree = reader.restore(step_dir / "default")
        out[store] = (step, tree)
    return out


def _assert_same_checkpoints(a: dict, b: dict) -> None:
    for store in a:
        assert a[store][0] == b[store][0], store
        leaves_a, leaves_b = jax.tree.leaves_with_path(a[store][1]), jax.tree.leaves_with_path(b[store][1])
        assert [p for p, _ in leaves_a] == [p for p, _ in leaves_b], store
        for (path, x), (_, y) in zip(leaves_a, leaves_b):
            if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
                x, y = jax.random.key_data(x), jax.random.key_data(y)
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f"{store} {jax.tree_util.keystr(path)}")


@pytest.fixture(scope="module")
def reference(data_dir, tmp_path_factory) -> pathlib.Path:
    run_dir = tmp_path_factory.mktemp("runs") / "reference"
    _train(data_dir, run_dir)
    png = (run_dir / runs.CURVES_FILE).read_bytes()  # `egp train` draws the curves after training
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    return run_dir


# (name, the faults of the killed attempts in order, each followed by a `--resume`)
# `make test` kills inside a best save (and resumes); the other points run in `make test-all`
# (about 50 s each: every attempt is an `egp train` process that compiles).
KILLS = [
    pytest.param("while config.json is written", ["write:config.json"], marks=pytest.mark.slow),
    pytest.param("inside a latest save", ["save:checkpoints:2"], marks=pytest.mark.slow),
    ("inside a best save", ["save:checkpoints_best:1"]),
    pytest.param("while the log is cut back on a resume", ["save:checkpoints:3", "write:metrics.jsonl"],
                 marks=pytest.mark.slow),
]


@pytest.mark.parametrize("name, faults", KILLS, ids=[(k.values if hasattr(k, "values") else k)[0] for k in KILLS])
def test_a_training_killed_at_a_write_point_resumes_to_the_uninterrupted_run(name, faults, data_dir, reference,
                                                                             tmp_path):
    run_dir = tmp_path / "run"
    for i, fault in enumerate(faults):
        _train(data_dir, run_dir, *(["--resume"] if i else []), fault=fault, expect_kill=True)
        # At every instant: the log parses (no torn line), and each store that has a step has an intact one.
        events, bad = runs.scan_events(run_dir)
        assert bad == [], bad
        for store, steps in checkpoint.checkpoint_steps(run_dir).items():
            assert any(checkpoint.verify(run_dir / store / str(s))[0] is None for s in steps) or len(steps) == 1, \
                (store, steps)
    resumed = _train(data_dir, run_dir, "--resume")
    assert _comparable(run_dir) == _comparable(reference), resumed.stderr[-2000:]
    _assert_same_checkpoints(_final_checkpoints(run_dir), _final_checkpoints(reference))
    assert json.loads((run_dir / runs.CONFIG_FILE).read_text()) == json.loads(
        (reference / runs.CONFIG_FILE).read_text())


def test_the_old_best_stays_intact_until_the_new_best_is_whole(data_dir, tmp_path):
    """Killed inside the second best save, the first best is still there and intact, and the
    run folder's best restores (no fall back to the latest)."""
    run_dir = tmp_path / "run"
    _train(data_dir, run_dir, "--set", "eval_every=2", "--set", "select_metric=ndtw", fault="save:checkpoints_best:2",
           expect_kill=True)
    steps = checkpoint.checkpoint_steps(run_dir)[checkpoint.BEST_DIR]
    assert len(steps) == 2  # the new one (no integrity record yet) beside the old one
    assert checkpoint.verify(run_dir / checkpoint.BEST_DIR / str(steps[0]))[0] is None
    assert checkpoint.verify(run_dir / checkpoint.BEST_DIR / str(steps[1]))[0] is not None


@pytest.mark.slow  # a results table trained three times in subprocesses (~75 s): `make test-all`
def test_a_table_killed_while_writing_its_records_finishes_with_the_same_records(data_dir, tmp_path):
    def table(out: pathlib.Path, fault: str | None = None) -> subprocess.CompletedProcess:
        argv = [sys.executable, "-m", "experiments.results", "tiny", "--data", str(data_dir), "--out",
                str(out / "runs"), "--record", str(out / "records"), "--quiet", "--measure", "never"]
        return subprocess.run(argv, env=_env(fault), capture_output=True, text=True, timeout=600, cwd=REPO)

    killed = table(tmp_path / "killed", fault="write:results.json:3")  # the trained seed's record
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    record = tmp_path / "killed" / "records" / "tiny" / "results.json"
    json.loads(record.read_text())  # whole: the previous version, never half a file
    assert table(tmp_path / "killed").returncode == 0
    assert table(tmp_path / "plain").returncode == 0

    def seeds(root: pathlib.Path) -> dict:
        data = json.loads((root / "records" / "tiny" / "results.json").read_text())
        return {k: {"eval": r["eval"], "best_step": r.get("best_step"),
                    "curve": [{"step": c["step"], "eval": c["eval"]} for c in r.get("curve", [])]}  # not the times
                for k, r in data["seeds"].items()}

    assert seeds(tmp_path / "killed") == seeds(tmp_path / "plain")
