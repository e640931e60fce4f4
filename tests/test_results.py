"""The result-table runner: convergence rule, records, resume after a kill, report files."""
import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import textwrap
import time

import pytest

from egp_jax import config as config_lib
from egp_jax import parallel
from egp_jax.training import runs, train
from egp_jax.training import state as state_lib
from experiments import results
from experiments.results import records, report, runner

REPO = pathlib.Path(__file__).resolve().parents[1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _curve(spls, every=100):
    return [{"step": every * (i + 1), "train_s": float(i), "eval": {"val_unseen": {"spl": s}}} for i, s in enumerate(spls)]


@pytest.mark.parametrize("spls, expected", [
    ([0.1, 0.3, 0.5, 0.4, 0.45, 0.42, 0.44, 0.41], True),  # best at 300 of 800
    ([0.1, 0.3, 0.5, 0.4, 0.45, 0.51, 0.44, 0.41], True),  # best at 600 = 3/4 of 800
    ([0.1, 0.3, 0.5, 0.4, 0.45, 0.42, 0.52, 0.41], False),  # best at 700: still improving
    ([0.1, 0.2, 0.3, 0.4], False),
])
def test_converged_means_no_improvement_over_the_last_quarter(spls, expected):
    assert runner.converged(_curve(spls)) is expected


def test_best_evaluation_takes_the_earliest_of_ties_and_respects_the_step_limit():
    curve = _curve([0.2, 0.5, 0.5, 0.7])
    assert runner.best_evaluation(curve)["step"] == 400
    assert runner.best_evaluation(curve, max_step=350)["step"] == 200
    assert runner.best_evaluation(curve, max_step=50) is None


def test_the_selection_metric_picks_the_best_evaluation_and_r4r_selects_by_ndtw():
    curve = [{"step": 100, "eval": {"val_unseen": {"spl": 0.3, "ndtw": 0.5}}},
             {"step": 200, "eval": {"val_unseen": {"spl": 0.2, "ndtw": 0.6}}}]
    assert runner.best_evaluation(curve)["step"] == 100
    assert runner.best_evaluation(curve, metric="ndtw")["step"] == 200
    assert runner.converged(curve) and not runner.converged(curve, metric="ndtw")  # best at 200 of 200
    later = curve + [{"step": 400, "eval": {"val_unseen": {"spl": 0.1, "ndtw": 0.1}}}]
    assert runner.converged(later, metric="ndtw")
    assert records.select_metric(results.get_table("r4r_novision")) == "ndtw"
    assert records.select_metric(results.get_table("main")) == "spl"


@pytest.mark.parametrize("trained, expected", [(3000, 4600), (4000, 6000), (8800, 9000), (9000, None)])
def test_budget_grows_in_evaluation_multiples_up_to_the_cap(trained, expected):
    assert runner.next_budget(results.Budget(3000, 9000), trained, eval_every=200) == expected


def test_the_plateau_mean_averages_the_last_quarter_and_picks_nothing():
    curve = _curve([0.1, 0.3, 0.5, 0.4, 0.45, 0.42, 0.44, 0.40])  # steps 100..800: the last quarter is 700, 800
    assert runner.last_quarter_mean(curve, "val_unseen", "spl") == pytest.approx(0.42)
    assert runner.last_quarter_mean(curve, "val_unseen", "ndtw") is None  # not evaluated: no number
    assert runner.last_quarter_mean([], "val_unseen", "spl") is None


def test_training_seconds_add_the_windows_of_a_log():
    events = [{"event": "compile", "step": 1}, {"event": "train", "step": 20, "s_per_step": 0.5},
              {"event": "eval", "step": 20}, {"event": "train", "step": 40, "s_per_step": 0.25}]
    assert runs.training_seconds(events) == {20: 10.0, 40: 15.0}


def test_a_difference_needs_twice_the_larger_spread():
    assert report.difference((0.60, 0.01), (0.50, 0.02), 100, 3).endswith(": difference")
    assert "no measurable" in report.difference((0.60, 0.06), (0.50, 0.02), 100, 3)
    assert "one seed" in report.difference((0.60, 0.0), (0.50, 0.0), 100, 1)
    # One decimal would print -2.0 against a bound of 2.0; two show why it is called a difference.
    assert report.difference((0.180, 0.0098), (0.2001, 0.0), 100, 3) == "-2.01 (2 sd: 1.96): difference"
    assert report.difference((0.180, 0.0101), (0.1999, 0.0), 100, 3) == "-1.99 (2 sd: 2.02): no measurable difference"
    assert report.signed(-0.004, 2) == "±0.00" and report.signed(0.04) == "±0.0" and report.signed(-0.06) == "-0.1"


def test_unknown_tables_and_rows_are_refused_with_the_valid_names(capsys):
    with pytest.raises(ValueError, match="valid: .*main.*tiny"):
        results.get_table("mian")
    with pytest.raises(SystemExit):
        results.main(["mian"])
    assert "valid: " in capsys.readouterr().err
    with pytest.raises(SystemExit):
        results.main(["tiny", "--retrain"])
    assert "pass it with --jumps-off" in capsys.readouterr().err
    with pytest.raises(ValueError, match="rows: random, tiny"):
        results.get_table("tiny").row("egp")


def test_fingerprint_ignores_the_schedule_but_not_the_model():
    table = results.get_table("main")
    row = table.row("synth")
    a = records.row_config(table, row, 0)
    assert records.fingerprint(a) == records.fingerprint(config_lib.override(a, ["num_iterations=5"]))
    assert records.fingerprint(a) != records.fingerprint(records.row_config(table, row, 1))
    assert records.fingerprint(a) != records.fingerprint(config_lib.override(a, ["optim.learning_rate=0.5"]))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> pathlib.Path:
    path = tmp_path_factory.mktemp("data") / "synth_small"
    train.prepare_dataset(records.row_config(results.get_table("tiny"), results.get_table("tiny").row("tiny"), 0,
                                             str(path)), progress=False)
    return path


@pytest.fixture(scope="module")
def finished(data_dir, tmp_path_factory):
    base = tmp_path_factory.mktemp("table")
    summary = results.run_table(results.get_table("tiny"), out=base / "runs", record=base / "docs",
                                data_dir=str(data_dir), progress=False)
    return base, summary


def test_a_table_finishes_and_writes_records_report_and_pictures(finished):
    base, summary = finished
    record = json.loads((base / "docs" / "tiny" / "results.json").read_text())
    assert set(record["seeds"]) == {"random/seed0", "tiny/seed0"}
    assert record == json.loads((base / "runs" / "tiny" / "results.json").read_text())
    tiny = record["seeds"]["tiny/seed0"]
    assert tiny["iterations"] == 8 and tiny["best_step"] == 8 and tiny["converged"] is False  # the cap, said so
    for split in ("val_seen", "val_unseen"):
        assert 0.0 <= tiny["eval"][split]["metrics"]["success_rate"] <= 1.0
        assert tiny["eval"][split]["num_episodes"] == 16
        assert 0.0 <= tiny["eval"][split]["decisions"]["jump_share_of_moves"] <= 1.0
    # The best checkpoint's evaluation repeats the training-time evaluation of that step.
    at_best = [p for p in tiny["curve"] if p["step"] == tiny["best_step"]][0]["eval"]["val_unseen"]
    assert at_best["spl"] == pytest.approx(tiny["eval"]["val_unseen"]["metrics"]["spl"], abs=1e-6)
    # The step times: the one trained row is its own reference; the equal-time budget is the
    # fastest-converging row's mean steps to its best (8: the cap) times its step seconds, which
    # gives each row that many steps, so its pick is its best (step 8) and its metrics are those.
    timed = record["step_seconds"]
    assert timed["reference"] == "tiny" and set(timed["rows"]) == {"tiny"} and timed["rows"]["tiny"]["ratio"] == 1.0
    equal = summary["equal_time"]
    assert equal["budget_seconds"] == pytest.approx(8 * timed["rows"]["tiny"]["median_s"], rel=1e-12)
    assert set(equal["rows"]) == {"tiny"}  # `random` trains no steps
    assert equal["rows"]["tiny"]["max_step"] == pytest.approx(8.0) and equal["rows"]["tiny"]["steps"] == [8]
    assert equal["rows"]["tiny"]["metrics"]["val_unseen"]["spl"][0] == pytest.approx(at_best["spl"])
    table = (base / "docs" / "tiny" / "table.md").read_text()
    assert "At convergence" in table and "At equal training time" in table and "EGP (tiny)" in table
    # The plateau section: the mean SPL of the evaluations after step 6 of 8, and how many there were.
    after = [p["eval"]["val_unseen"]["spl"] for p in tiny["curve"] if p["step"] > 6]
    plateau = [line for line in table.splitlines() if line.startswith("| EGP (tiny) | ")
               and line.rstrip().endswith(f"| [{len(tiny['curve'])}] |")]
    assert after and plateau and f"| {100 * sum(after) / len(after):.1f} |" in plateau[0], table
    for name in ("tiny.png", "tiny_curves.png"):
        assert (base / "docs" / "tiny" / name).read_bytes()[:8] == PNG_SIGNATURE


def test_the_timed_step_is_the_training_step(finished, data_dir):
    """The side-by-side step timing loads the run's world as training did (the same splits, so
    the same shapes): it times training's program, and compiles nothing new."""
    table = results.get_table("tiny")
    cfg = records.row_config(table, table.row("tiny"), 0, str(data_dir))
    cfg = state_lib.effective_config(cfg, train.prepare_dataset(cfg, progress=False))
    step_fn = state_lib.make_train_step(state_lib.make_agent(cfg), cfg.rollout, cfg.optim, parallel.make_mesh(cfg.devices))
    assert step_fn._cache_size() == 1


def test_recorded_rows_are_not_run_again(finished, data_dir, capsys):
    base, _ = finished
    before = sorted(p.stat().st_mtime_ns for p in (base / "runs" / "tiny" / "tiny" / "seed0").rglob("*") if p.is_file())
    # A fresh clone has the committed records but no run folders: nothing is trained.
    results.run_table(results.get_table("tiny"), out=base / "fresh_runs", record=base / "docs",
                      data_dir=str(data_dir), progress=False)
    assert "recorded, skipped" in capsys.readouterr().err
    assert not (base / "fresh_runs" / "tiny" / "tiny").exists()
    after = sorted(p.stat().st_mtime_ns for p in (base / "runs" / "tiny" / "tiny" / "seed0").rglob("*") if p.is_file())
    assert before == after


def test_report_only_rebuilds_the_report_without_measuring_or_training(finished, data_dir, tmp_path, capsys):
    base, _ = finished
    record = json.loads((base / "docs" / "tiny" / "results.json").read_text())
    del record["step_seconds"]  # a complete table whose step times were never measured
    (tmp_path / "docs" / "tiny").mkdir(parents=True)
    (tmp_path / "docs" / "tiny" / "results.json").write_text(json.dumps(record))
    # Without `report_only` this call would measure the step times (the table is complete).
    results.run_table(results.get_table("tiny"), out=tmp_path / "runs", record=tmp_path / "docs",
                      data_dir=str(data_dir), progress=False, report_only=True)
    err = capsys.readouterr().err
    assert "measuring step times" not in err and "recorded, skipped" not in err  # one line per table, not per seed
    assert "[tiny] report rebuilt from 2 recorded seeds" in err, err
    assert "step_seconds" not in json.loads((tmp_path / "docs" / "tiny" / "results.json").read_text())
    assert "At convergence" in (tmp_path / "docs" / "tiny" / "table.md").read_text()
    assert not (tmp_path / "runs" / "tiny" / "tiny").exists()


def test_a_record_made_by_an_older_config_is_superseded_not_reported(finished, data_dir, tmp_path):
    """A seed record whose fingerprint is not its row's current one (the row's config changed
    after it was made) is neither counted nor drawn; the report names it, and the seed's new
    record moves it aside in `results.json` rather than dropping it."""
    base, _ = finished
    record = json.loads((base / "docs" / "tiny" / "results.json").read_text())
    record["seeds"]["tiny/seed0"]["fingerprint"] = "made-by-an-old-config"
    (tmp_path / "docs" / "tiny").mkdir(parents=True)
    (tmp_path / "docs" / "tiny" / "results.json").write_text(json.dumps(record))
    summary = results.run_table(results.get_table("tiny"), out=tmp_path / "runs", record=tmp_path / "docs",
                                data_dir=str(data_dir), progress=False, report_only=True)
    assert summary["rows"]["tiny"]["seeds"] == [] and summary["rows"]["random"]["seeds"] == [0]
    assert "Superseded" in (tmp_path / "docs" / "tiny" / "table.md").read_text()

    table = results.get_table("tiny")
    store = results.Records(table, [tmp_path / "docs" / "tiny" / "results.json"])
    old = store.seeds["tiny/seed0"]
    fresh = old.replace(fingerprint=records.row_fingerprint(table, table.row("tiny"), 0, None), finished="2100-01-01")
    store.put(table.row("tiny"), 0, fresh)
    saved = json.loads((tmp_path / "docs" / "tiny" / "results.json").read_text())
    assert saved["seeds"]["tiny/seed0"]["finished"] == "2100-01-01"
    assert [r["fingerprint"] for r in saved["superseded"].values()] == ["made-by-an-old-config"]
    assert [r.seed for r in results.Records(table, [tmp_path / "docs" / "tiny" / "results.json"]).current(
        table.row("tiny"))] == [0]


def test_the_report_shows_how_often_top_k_dropped_the_next_reference_neighbour(finished, data_dir, tmp_path):
    base, _ = finished
    record = json.loads((base / "docs" / "tiny" / "results.json").read_text())
    for split, share in (("val_seen", 0.25), ("val_unseen", 0.125)):
        record["seeds"]["tiny/seed0"]["eval"][split]["decisions"]["ranker_dropped_share"] = share
    (tmp_path / "docs" / "tiny").mkdir(parents=True)
    (tmp_path / "docs" / "tiny" / "results.json").write_text(json.dumps(record))
    results.run_table(results.get_table("tiny"), out=tmp_path / "runs", record=tmp_path / "docs",
                      data_dir=str(data_dir), progress=False, report_only=True)
    text = (tmp_path / "docs" / "tiny" / "table.md").read_text()
    assert "top-K left out the reference's next neighbour" in text
    row = [line for line in text.splitlines() if line.startswith("| EGP (tiny) | val_unseen |") and "12.5" in line]
    assert row and row[0].rstrip().endswith("| 12.5 |"), text


def test_the_differences_judge_the_metrics_a_table_compares(finished, data_dir, tmp_path):
    import dataclasses

    base, _ = finished
    (tmp_path / "docs" / "tiny").mkdir(parents=True)
    (tmp_path / "docs" / "tiny" / "results.json").write_text((base / "docs" / "tiny" / "results.json").read_text())
    table = dataclasses.replace(results.get_table("tiny"), compared=("nDTW",))
    results.run_table(table, out=tmp_path / "runs", record=tmp_path / "docs", data_dir=str(data_dir),
                      progress=False, report_only=True)
    lines = [line for line in (tmp_path / "docs" / "tiny" / "table.md").read_text().splitlines()
             if ", at convergence: " in line]
    assert lines and all(" nDTW, at convergence" in line for line in lines), lines
    assert {"SR", "SPL"} <= set(results.get_table("main").compared)
    assert {"nDTW", "CLS"} <= set(results.get_table("r4r_novision").compared)


def test_a_table_killed_mid_row_resumes_to_the_same_result(finished, data_dir, tmp_path, monkeypatch):
    """The trained row dies while it saves its last checkpoint; the next call resumes the run
    from the checkpoint before and records what the uninterrupted table recorded.

    The death is an exception raised in-process where the save would commit, so that this test
    reuses the fixture's compiles (a subprocess traces everything again: ~60 s of the suite). That
    a real SIGKILL at the same point leaves the same damaged step, and that training resumes past
    it, is `test_train.test_killed_run_resumes_past_a_partial_checkpoint`'s subject.
    """
    from egp_jax.training import checkpoint

    base, _ = finished

    class Killed(BaseException):
        """Not an Exception: nothing in the runner may catch it, as nothing can catch a SIGKILL."""

    write = checkpoint.write_integrity

    def write_or_die(step_dir, info):
        if step_dir.parent.name == checkpoint.LATEST_DIR and step_dir.name == "8":
            raise Killed
        write(step_dir, info)

    monkeypatch.setattr(checkpoint, "write_integrity", write_or_die)
    with pytest.raises(Killed):
        results.run_table(results.get_table("tiny"), out=tmp_path / "runs", record=tmp_path / "docs",
                          data_dir=str(data_dir), progress=False)
    monkeypatch.setattr(checkpoint, "write_integrity", write)
    problem, _ = checkpoint.verify(tmp_path / "runs" / "tiny" / "tiny" / "seed0" / checkpoint.LATEST_DIR / "8")
    assert problem == f"no {checkpoint.INTEGRITY_FILE} (the save did not finish)"  # died before its record
    partial = json.loads((tmp_path / "docs" / "tiny" / "results.json").read_text())
    assert set(partial["seeds"]) == {"random/seed0"}  # the finished row was recorded before the kill
    results.run_table(results.get_table("tiny"), out=tmp_path / "runs", record=tmp_path / "docs",
                      data_dir=str(data_dir), progress=False)
    resumed = json.loads((tmp_path / "docs" / "tiny" / "results.json").read_text())["seeds"]
    reference = json.loads((base / "docs" / "tiny" / "results.json").read_text())["seeds"]
    for key in ("random/seed0", "tiny/seed0"):
        assert resumed[key]["eval"] == reference[key]["eval"]
    assert [p["eval"] for p in resumed["tiny/seed0"]["curve"]] == [p["eval"] for p in reference["tiny/seed0"]["curve"]]


def test_the_main_tables_fingerprints_are_stable():
    """Recorded rows are found by these hashes: a change here makes every committed row of the
    main table look unfinished (migrate docs/results/main/results.json along with it)."""
    table = results.get_table("main")
    assert [records.fingerprint(records.row_config(table, table.row(name), 0)) for name in ("synth_local", "synth")] == [
        "e2e1e6c42ff59c31", "95a2c9154a910fe2"]


def _record(row: str, seed: int, finished: str) -> "results.SeedRecord":
    return results.SeedRecord(row=row, seed=seed, fingerprint="f", eval={}, finished=finished)


def test_records_of_two_runners_merge_in_turn(tmp_path):
    """Two `Records` of one table, each writing in turn (in one process: the merge itself), keep
    each other's records: every write re-reads the file."""
    table = results.get_table("tiny")
    paths = [tmp_path / "docs" / "results.json", tmp_path / "runs" / "results.json"]
    first, second = results.Records(table, paths), results.Records(table, paths)
    first.put(table.row("random"), 0, _record("random", 0, "2026-01-01T00:00:00"))
    second.put(table.row("tiny"), 0, _record("tiny", 0, "2026-01-01T00:00:01"))
    first.put(table.row("random"), 1, _record("random", 1, "2026-01-01T00:00:02"))
    for path in paths:
        assert set(json.loads(path.read_text())["seeds"]) == {"random/seed0", "random/seed1", "tiny/seed0"}


# One runner process of `test_records_of_two_processes_merge`: it opens the records before the
# other has written anything, then, at the parent's signal, writes one record per seed; after
# each write it reads both files back and counts its own records missing from them (the other
# process's write, made from a read older than this write, would drop them), printing the count.
RECORDS_WRITER = textwrap.dedent("""
    import json, pathlib, sys, time
    from experiments import results
    table = results.get_table("tiny")
    row, base, count = table.row(sys.argv[1]), pathlib.Path(sys.argv[2]), int(sys.argv[3])
    paths = [base / "docs" / "results.json", base / "runs" / "results.json"]
    records = results.Records(table, paths)
    (base / f"ready_{row.name}").touch()
    deadline = time.monotonic() + 300
    while not (base / "go").exists():
        assert time.monotonic() < deadline, "the parent never said go"
        time.sleep(0.001)
    missing = 0
    for seed in range(count):
        records.put(row, seed, results.SeedRecord(row=row.name, seed=seed, fingerprint="f", eval={},
                                                  finished=f"2026-01-01T00:{seed // 60:02d}:{seed % 60:02d}"))
        for path in paths:
            seen = json.loads(path.read_text())["seeds"]
            missing += sum(f"{row.name}/seed{s}" not in seen for s in range(seed + 1))
    print(missing)
""")


def test_records_of_two_processes_merge(tmp_path):
    """Two runner processes on one table (`--only` a row each) write their records at the same
    time (each opened the records before either wrote): none is lost, in either file."""
    count = 30
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    procs = [subprocess.Popen([sys.executable, "-c", RECORDS_WRITER, row, str(tmp_path), str(count)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for row in ("random", "tiny")]
    try:
        deadline = time.monotonic() + 300
        while not all((tmp_path / f"ready_{row}").exists() for row in ("random", "tiny")):
            assert all(p.poll() is None for p in procs), [p.communicate()[1][-2000:] for p in procs]
            assert time.monotonic() < deadline, "the writers never got ready"
            time.sleep(0.01)
        (tmp_path / "go").touch()
        outcomes = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [0, 0], [err[-2000:] for _, err in outcomes]
    assert [int(out.split()[-1]) for out, _ in outcomes] == [0, 0]  # at no moment was a record dropped
    expected = {f"{row}/seed{seed}": f"2026-01-01T00:{seed // 60:02d}:{seed % 60:02d}"
                for row in ("random", "tiny") for seed in range(count)}
    for path in (tmp_path / "docs" / "results.json", tmp_path / "runs" / "results.json"):
        seeds = json.loads(path.read_text())["seeds"]
        assert {k: r["finished"] for k, r in seeds.items()} == expected, path


def test_the_jumps_off_diagnostic_adds_to_the_records_and_the_report(finished, data_dir, tmp_path):
    import shutil

    base, _ = finished
    shutil.copytree(base / "runs", tmp_path / "runs")
    shutil.copytree(base / "docs", tmp_path / "docs")
    table = results.get_table("tiny")
    results.run_table(table, out=tmp_path / "runs", record=tmp_path / "docs", data_dir=str(data_dir), progress=False,
                      jumps_off=True, measure="never")
    record = json.loads((tmp_path / "docs" / "tiny" / "results.json").read_text())["seeds"]["tiny/seed0"]
    reference = json.loads((base / "docs" / "tiny" / "results.json").read_text())["seeds"]["tiny/seed0"]
    assert record["eval"] == reference["eval"] and record["updated"] >= record["finished"]
    for split in ("val_seen", "val_unseen"):
        off = record["jumps_off"][split]
        assert off["num_episodes"] == 16 and off["decisions"]["jump_share_of_moves"] == 0.0
    assert "jumps disabled at test time" in (tmp_path / "docs" / "tiny" / "table.md").read_text()
    assert "random" not in {k.split("/")[0] for k, r in json.loads(
        (tmp_path / "docs" / "tiny" / "results.json").read_text())["seeds"].items() if "jumps_off" in r}


def test_a_seed_whose_run_folder_is_gone_is_skipped_or_trained_afresh_for_the_jumps_off_diagnostic(
        finished, data_dir, tmp_path, capsys):
    """Without its run folder a seed's diagnostic is skipped, said so; with `retrain` the seed is
    trained again with its record's config into `retrained/`, and its record keeps its own numbers
    and gains the fresh checkpoint's, with jumps and without."""
    import shutil

    base, _ = finished
    shutil.copytree(base / "docs", tmp_path / "docs")  # the records only: no run folders
    table = results.get_table("tiny")
    kwargs = dict(out=tmp_path / "runs", record=tmp_path / "docs", data_dir=str(data_dir), progress=False,
                  jumps_off=True, measure="never")
    results.run_table(table, **kwargs)
    assert "jumps-off diagnostic skipped (--retrain trains it afresh)" in capsys.readouterr().err
    path = tmp_path / "docs" / "tiny" / "results.json"
    assert "jumps_off" not in json.loads(path.read_text())["seeds"]["tiny/seed0"]
    results.run_table(table, retrain=True, **kwargs)
    record = json.loads(path.read_text())["seeds"]["tiny/seed0"]
    reference = json.loads((base / "docs" / "tiny" / "results.json").read_text())["seeds"]["tiny/seed0"]
    assert record["eval"] == reference["eval"] and record["curve"] == reference["curve"]
    assert record["jumps_off_retrained"] == {"run": "retrained/tiny/seed0", "best_step": 8, "iterations": 8,
                                             "converged": False}
    assert (tmp_path / "runs" / "tiny" / "retrained" / "tiny" / "seed0" / "checkpoints_best").is_dir()
    # Same code, data and seed on one machine: the fresh run repeats the recorded one.
    assert record["jumps_off_with"] == reference["eval"]
    for split in ("val_seen", "val_unseen"):
        assert record["jumps_off"][split]["decisions"]["jump_share_of_moves"] == 0.0
    table_md = (tmp_path / "docs" / "tiny" / "table.md").read_text()
    assert "seed 0 was trained afresh for this diagnostic" in table_md
    assert "best at step 8 (the record's 8)" in table_md


def test_step_times_pair_every_row_with_the_reference(finished, data_dir):
    """Each row is timed alternating with the reference (here the table's first trained row,
    the baseline `random` being no model), and its ratio is to the reference in those rounds."""
    base, _ = finished
    table = results.get_table("tiny")
    tiny = table.row("tiny")
    twin = dataclasses.replace(tiny, name="tiny_twin")
    run_dir = base / "runs" / "tiny" / "tiny" / "seed0"
    out = runner.measure_step_times([(table, tiny, run_dir), (table, twin, run_dir)], str(data_dir),
                                     reference=table.baseline, steps=2, rounds=2)
    assert out.reference == "tiny" and set(out.rows) == {"tiny", "tiny_twin"}
    assert out.rows["tiny"].ratio == 1.0
    # One other row: the reference's rounds are exactly those it alternated with the twin, so the
    # twin's ratio is the quotient of the two medians (a ratio to anything else would not be).
    twin, ref = out.rows["tiny_twin"], out.rows["tiny"]
    assert twin.ratio == pytest.approx(twin.median_s / ref.median_s, rel=1e-12)
    assert (out.steps_per_round, out.rounds) == (2, 2)
