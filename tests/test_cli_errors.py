"""Every expected failure of every `egp` subcommand: one line on stderr, exit code 2, nothing written.

Each case runs `egp_jax.cli.main` in this process, in a scratch working folder that holds a few
prepared inputs (a malformed JSON file, a folder that holds a run, a damaged checkpoint, ...);
the test asserts the exit code, that stderr is exactly one line `egp <command>: error: ...`
matching the case's pattern, and that no file in the scratch folder appeared, changed or
vanished. The full disk is simulated by making every write fail with ENOSPC.
"""
import errno
import json
import os
import pathlib
import re
import shutil

import pytest

from egp_jax import cli, fileio
from egp_jax.env import synth

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="module")
def synth_small(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("data") / "synth_small"
    synth.generate(out, seed=0, size="small", progress=False)
    return out


@pytest.fixture
def scratch(tmp_path, synth_small, monkeypatch) -> pathlib.Path:
    """The working folder of one case, with the inputs the cases name."""
    (tmp_path / "bad.json").write_text("not json")
    (tmp_path / "obj.json").write_text("{}")
    (tmp_path / "traj_missing.json").write_text(json.dumps([{"instr_id": "1_0"}]))
    (tmp_path / "empty").mkdir()
    (tmp_path / "a_file").write_text("x")
    run = tmp_path / "held"  # a folder that holds a run: config and log, no checkpoint
    run.mkdir()
    (run / "config.json").write_text('{"nosuch": 1}')  # a config this version cannot read
    (run / "metrics.jsonl").write_text('{"event": "train", "step": 2}\n')
    damaged = tmp_path / "damaged"  # checkpoints that do not restore: a step without its record
    (damaged / "checkpoints" / "4").mkdir(parents=True)
    (damaged / "checkpoints" / "4" / "junk").write_text("partial")
    best_only = tmp_path / "best_only"
    (best_only / "checkpoints_best" / "6").mkdir(parents=True)
    shutil.copytree(synth_small, tmp_path / "synth_small")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _messages(err: str) -> list[str]:
    """stderr's lines without progress bars (tqdm's, on long loads: expected output)."""
    return [line for line in err.strip().splitlines() if "%|" not in line]


def _tree(root: pathlib.Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _dirs(root: pathlib.Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_dir()}


TINY = ["train", "--config", "tiny", "--data", "synth_small"]
REAL = str(SHARED)

CASES = {
    "data synth": [
        (["data", "synth", "--out", "synth_small/R2R"], "did not write"),
        (["data", "synth", "--out", "held"], "did not write"),
        (["data", "synth", "--out", "a_file"], "not a folder"),
        (["data", "synth", "--out", "new", "--size", "huge"], "unknown dataset size 'huge'"),
        (["data", "synth", "--out", "new", "--feature-size", "0"], "--feature-size: expected a positive integer"),
        (["data", "synth", "--out", "new", "--seed", "-1"], "--seed: expected an integer >= 0"),
    ],
    "data stats": [
        (["data", "stats", "nope"], "nope/connectivity: connectivity directory not found"),
        (["data", "stats", "empty"], "connectivity directory not found"),
    ],
    "score": [
        (["score", "--connectivity", "synth_small/connectivity", "--episodes", "bad.json", "--trajectories", "obj.json"],
         "bad.json: malformed JSON"),
        (["score", "--connectivity", "synth_small/connectivity", "--episodes", "synth_small/R2R/R2R_val_seen.json",
          "--trajectories", "obj.json"], "expected a JSON list of trajectories"),
        (["score", "--connectivity", "synth_small/connectivity", "--episodes", "synth_small/R2R/R2R_val_seen.json",
          "--trajectories", "traj_missing.json"], "missing field 'trajectory'"),
        (["score", "--connectivity", "synth_small/connectivity", "--episodes", "synth_small/R2R/R2R_val_seen.json",
          "--trajectories", "nope.json"], "nope.json"),
    ],
    "r4r": [
        (["r4r", "--connectivity", "synth_small/connectivity", "--r2r", "bad.json", "--out", "out/r4r.json"],
         "malformed JSON"),
        (["r4r", "--connectivity", "synth_small/connectivity", "--r2r", "obj.json", "--out", "out/r4r.json"],
         "expected a JSON list of episode entries"),
        (["r4r", "--connectivity", "nope", "--r2r", "synth_small/R2R/R2R_val_seen.json", "--out", "out/r4r.json"],
         "nope"),
    ],
    "agent": [
        (["agent", "--kind", "random", "--data", "nope", "--out", "t.json"], "episode file not found"),
        (["agent", "--kind", "random", "--data", "synth_small", "--split", "nosuch", "--out", "t.json"],
         "R2R_nosuch.json: episode file not found"),
        (["agent", "--kind", "random", "--data", "synth_small", "--out", "t.json", "--max-episodes", "0"],
         "--max-episodes: expected a positive integer, got 0"),
        (["agent", "--kind", "random", "--data", "synth_small", "--out", "t.json", "--batch-size", "0"],
         "--batch-size: expected a positive integer, got 0"),
        (["agent", "--kind", "random", "--data", "synth_small", "--out", "t.json", "--num-hops", "x"],
         "--num-hops: expected a positive integer, got 'x'"),
    ],
    "train": [
        (["train", "--config", "nope"], "unknown config 'nope'; valid:"),
        (["train", "--config", "tiny", "--data", "nope", "--run", "r"], "nope: data folder not found"),
        (["train", "--config", "tiny", "--data", "empty", "--run", "r"], "R2R_train.json: episode file not found"),
        ([*TINY, "--run", "r", "--set", "eval_every=0"], "eval_every must be >= 1, got 0"),
        ([*TINY, "--run", "r", "--set", "batch_size=0"], "batch_size must be >= 1, got 0"),
        ([*TINY, "--run", "r", "--set", "batch_size=abc"], "batch_size: expected an integer, got 'abc'"),
        ([*TINY, "--run", "r", "--set", "seed=null"], "seed: null is not allowed"),
        ([*TINY, "--run", "r", "--set", "data.features=null"], "data.features: null is not allowed"),
        ([*TINY, "--run", "r", "--set", "optim.learning_rate=1e400"], "optim.learning_rate: expected a finite number"),
        ([*TINY, "--run", "r", "--set", "optim.learning_rate=0"], "optim.learning_rate must be > 0"),
        ([*TINY, "--run", "r", "--set", "nosuch=1"], "unknown field 'nosuch'"),
        ([*TINY, "--run", "r", "--set", "agent=1"], "unknown field 'agent'"),
        ([*TINY, "--run", "r", "--set", "rollout.supervision=nope"], "rollout.supervision: 'nope' is not one of"),
        ([*TINY, "--run", "r", "--set", "select_metric=nope"], "select_metric must be one of"),
        ([*TINY, "--set", "name=../../x"], "name must be a plain folder name"),
        ([*TINY, "--run", "r", "--set", "data.eval_splits=[]"], "data.eval_splits must name at least one split"),
        ([*TINY, "--run", "r", "--set", "data.eval_splits=../x"], "'../x' is not a plain split name"),
        ([*TINY, "--run", "r", "--set", "noequals"], "must look like field.path=value"),
        ([*TINY, "--run", "r", "--iterations", "0"], "--iterations: expected a positive integer, got 0"),
        ([*TINY, "--run", "r", "--devices", "-1"], "--devices: expected an integer >= 0"),
        ([*TINY, "--run", "r", "--devices", "64"], "visible"),
        ([*TINY, "--run", "r", "--set", "data.features=nope.npz"], "nope.npz: feature file not found"),
        ([*TINY, "--run", "held"], "holds a run .*--resume to continue it, --restart"),
        ([*TINY, "--run", "best_only"], "holds a run .*checkpoints_best/ \\(steps 6\\)"),
        ([*TINY, "--run", "damaged", "--resume"], "cannot resume: no checkpoint restores \\(step 4: .*Nothing was changed"),
        ([*TINY, "--run", "best_only", "--resume"], "no checkpoint restores .*checkpoints/ holds no step"),
        ([*TINY, "--run", "held", "--resume"], "held/config.json: .*unknown fields \\['nosuch'\\]"),
    ],
    "eval": [
        (["eval", "--run", "nope"], "nope/config.json: not a run folder"),
        (["eval", "--run", "empty"], "not a run folder"),
        (["eval", "--run", "held"], "held/config.json: .*unknown fields \\['nosuch'\\]"),
        (["eval", "--run", "damaged", "--devices", "-2"], "--devices: expected an integer >= 0"),
    ],
    "teacher": [
        (["teacher", "--config", "nope"], "unknown config 'nope'"),
        (["teacher", "--config", "tiny", "--data", "nope"], "episode file not found"),
        (["teacher", "--config", "tiny", "--data", "synth_small", "--split", "nosuch"], "R2R_nosuch.json"),
        (["teacher", "--config", "tiny", "--max-episodes", "0"], "--max-episodes: expected a positive integer"),
        (["teacher", "--config", "tiny", "--data", "synth_small", "--set", "rollout.top_k=0"],
         "rollout.top_k must be >= 1"),
    ],
    "viz": [
        (["viz", "--run", "nope"], "not a run folder"),
        (["viz", "--run", "empty", "--episodes", "0"], "--episodes: expected a positive integer"),
    ],
}


def _cases():
    for command, cases in CASES.items():
        for argv, pattern in cases:
            yield pytest.param(command, argv, pattern, id=f"{command}:{' '.join(argv[1:])[:60]}")


@pytest.mark.parametrize("command, argv, pattern", list(_cases()))
def test_an_expected_failure_is_one_line_exit_2_and_writes_nothing(command, argv, pattern, scratch, capsys):
    before, dirs_before = _tree(scratch), _dirs(scratch)
    try:
        code = cli.main(argv)
    except SystemExit as exit_:  # argparse's own errors: usage line + error line, exit 2
        code = exit_.code
        err = _messages(capsys.readouterr().err)
        assert code == 2 and err[-1].startswith("egp ") and "error: " in err[-1], err
        assert err[-1].startswith(f"egp {command}: error: ") and re.search(pattern, err[-1]), err[-1]
    else:
        err = _messages(capsys.readouterr().err)
        assert code == 2, err
        assert len(err) == 1, err  # one line, no traceback, no warnings
        assert err[0].startswith(f"egp {command}: error: "), err[0]
        assert re.search(pattern, err[0]), err[0]
    assert _tree(scratch) == before  # no file appeared, changed or vanished
    assert _dirs(scratch) - dirs_before <= {"r"}  # at most an empty run folder (see the full-disk case)


def _full_disk(monkeypatch):
    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "the disk")

    monkeypatch.setattr(fileio, "atomic_write_bytes", no_space)
    monkeypatch.setattr(fileio, "append_line", no_space)


@pytest.mark.parametrize("argv", [
    ["r4r", "--connectivity", "synth_small/connectivity", "--r2r", "synth_small/R2R/R2R_val_seen.json",
     "--out", "r4r.json"],
    ["agent", "--kind", "random", "--data", "synth_small", "--out", "t.json", "--max-episodes", "4"],
    [*TINY, "--run", "r"],
    ["data", "synth", "--out", "fresh", "--size", "small", "--quiet"],
], ids=["r4r", "agent", "train", "data synth"])
def test_a_full_disk_is_one_line_and_leaves_no_partial_file(argv, scratch, capsys, monkeypatch):
    _full_disk(monkeypatch)
    before = _tree(scratch)
    code = cli.main(argv)
    err = _messages(capsys.readouterr().err)
    assert code == 2 and err[-1].endswith("No space left on device: the disk"), err
    assert len([line for line in err if line.startswith("egp ")]) == 1, err
    after = _tree(scratch)
    assert {k: v for k, v in after.items() if k in before} == before
    assert set(after) - set(before) == set(), sorted(set(after) - set(before))


@pytest.mark.skipif(not (SHARED / "connectivity").is_dir(), reason=f"real R2R data not found at {SHARED}")
def test_a_preset_for_image_features_refuses_to_run_without_naming_them(scratch, capsys):
    code = cli.main(["train", "--config", "r2r", "--data", REAL, "--run", "r"])
    err = _messages(capsys.readouterr().err)
    assert code == 2 and len(err) == 1 and "data.features=PATH" in err[0] and "synthetic" in err[0], err
    assert not (scratch / "r").exists()
