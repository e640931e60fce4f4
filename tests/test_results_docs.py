"""The results as documents: generated from the committed records, never copied.

The README's at-a-glance block and docs/results/README.md are what `python -m experiments.results
--report` makes from `docs/results/*/results.json`; each table's `table.md` is its report of the
same records; a hand-written findings paragraph quotes only numbers that its table's report holds.
Records of every schema version load, and the report names the code behind each row.
"""
import dataclasses
import json
import pathlib
import re

import pytest

from experiments.results import overview, report, schema
from experiments.results.records import Records, row_fingerprint
from experiments.results.tables import get_table

REPO = pathlib.Path(__file__).resolve().parents[1]
RECORDS = REPO / "docs" / "results"


def test_the_readme_block_is_what_the_records_give():
    text = (REPO / "README.md").read_text()
    found = re.search(re.escape(overview.BEGIN) + ".*?" + re.escape(overview.END), text, re.S)
    assert found, "README.md has no generated results block"
    assert found.group(0) == overview.readme_block(RECORDS), \
        "README.md's results block is stale: run `python -m experiments.results --report`"


def test_the_results_overview_and_table_reports_are_what_the_records_give(tmp_path):
    out = tmp_path / "results"
    for name in overview.REPORTED_TABLES:
        (out / name).mkdir(parents=True)
        for f in (RECORDS / name).iterdir():
            if f.suffix in (".json", ".md"):
                (out / name / f.name).write_bytes(f.read_bytes())
        table = get_table(name)
        records = Records(table, [out / name / "results.json"])
        expected = report.format_report(table, records, report.summarize(table, records))
        assert (RECORDS / name / "table.md").read_text() == expected, \
            f"docs/results/{name}/table.md is stale: run `python -m experiments.results --report`"
    (out / "diagnostics").mkdir()
    for f in (RECORDS / "diagnostics").glob("*.md"):  # the overview lists the diagnostics' pages
        (out / "diagnostics" / f.name).write_bytes(f.read_bytes())
    overview.write_overview(out, readme=None)
    assert (out / "README.md").read_text() == (RECORDS / "README.md").read_text(), \
        "docs/results/README.md is stale: run `python -m experiments.results --report`"


def test_the_overview_links_a_tables_pictures_only_once_a_seed_is_recorded(tmp_path):
    """The pictures are drawn with the first record (`report.write_report`): a table without
    one has its rows listed as 0 of N and no link to a picture that does not exist."""
    out = tmp_path / "results"
    for name in ("main", "synth_novision"):
        (out / name).mkdir(parents=True)
    (out / "main" / "results.json").write_bytes((RECORDS / "main" / "results.json").read_bytes())
    table = get_table("synth_novision")
    empty = Records(table, [out / table.name / "results.json"])
    report.write_report(table, empty, [out / table.name])
    empty.save()
    assert not list((out / table.name).glob("*.png"))
    text = overview.write_overview(out, tables=("main", "synth_novision"), readme=None).read_text()
    assert "![main](main/main.png)" in text and "![main curves](main/main_curves.png)" in text
    assert "synth_novision.png" not in text and "synth_novision_curves.png" not in text
    assert "| EGP, no vision | 0 of 3 |" in text


@pytest.mark.parametrize("name", overview.REPORTED_TABLES)
def test_a_findings_paragraph_quotes_only_numbers_its_report_holds(name):
    findings = RECORDS / name / report.FINDINGS_FILE
    assert findings.is_file(), f"{findings}: every reported table has a hand-written findings paragraph"
    generated = " ".join(p.read_text() for p in [RECORDS / name / "table.md", RECORDS / "README.md",
                                                  *sorted((RECORDS / "diagnostics").glob("*.md"))])
    numbers = set(re.findall(r"(?<![\d.])\d+\.\d+(?![\d])", generated))
    for number in re.findall(r"(?<![\d.])\d+\.\d+(?![\d])", findings.read_text()):
        assert number in numbers, f"{findings}: {number} is in no generated report (copied by hand?)"


def _v1_seed(row="tiny", seed=0, commit=None) -> dict:
    rec = {"row": row, "seed": seed, "fingerprint": "f", "finished": "2026-12-01T00:00:00+00:00",
           "machine": {"cpu": "a CPU", "cores": 2}, "config": "tiny", "overrides": [], "converged": True,
           "iterations": 8, "best_step": 8, "train_seconds": 1.0, "compile_seconds": [1.0],
           "wall_seconds_this_call": 2.0,
           "curve": [{"step": s, "train_s": s / 8, "eval": {"val_seen": {"spl": vs, "success_rate": vs},
                                                          "val_unseen": {"spl": vu, "success_rate": vu}}}
                     for s, vs, vu in ((4, 0.5, 0.1), (8, 0.4, 0.3))],
           "eval": {split: {"metrics": {"spl": 0.3, "success_rate": 0.3}, "num_episodes": 6,
                            "decisions": {"decisions_per_episode": 4.0}} for split in ("val_seen", "val_unseen")},
           "a key of the future": [1, 2]}
    if commit is not None:
        rec["provenance"] = {"commit": commit, "dirty": False, "versions": {"jax": "0.10.2"},
                             "machine": {"cpu": "a CPU"}, "time": "t", "commits": [commit]}
    return rec


def test_version_1_records_load_with_unknown_provenance_and_keep_what_they_hold():
    data = {"table": "tiny", "version": 1, "seeds": {"tiny/seed0": _v1_seed()},
            "step_seconds": {"rows": {"tiny": {"median_s": 0.5, "min_s": 0.4, "max_s": 0.6}}, "measured": "m",
                             "machine": {"cpu": "a CPU"}}}
    file = schema.TableFile.from_dict(data)
    rec = file.seeds["tiny/seed0"]
    assert rec.provenance.commit == schema.UNKNOWN and rec.provenance.cpu == "a CPU" and not rec.provenance.known
    assert rec.extra == {"a key of the future": [1, 2]}
    assert file.step_times.seconds("tiny") == 0.5  # no pairing recorded: the row's own median
    again = json.loads(file.to_json())
    assert again["version"] == schema.SCHEMA_VERSION and again["seeds"]["tiny/seed0"]["a key of the future"] == [1, 2]
    assert schema.TableFile.from_dict(again).seeds == file.seeds  # the round trip is exact
    with pytest.raises(ValueError, match="schema version 99"):
        schema.TableFile.from_dict(dict(data, version=99))


def test_the_report_marks_a_row_whose_seeds_come_from_different_commits_and_reads_val_seen_picks(tmp_path):
    table = get_table("tiny")
    table = dataclasses.replace(table, rows=tuple(dataclasses.replace(r, seeds=2) for r in table.rows))
    seeds = {}
    for seed, commit in ((0, "a" * 40), (1, "b" * 40)):
        rec = _v1_seed(seed=seed, commit=commit)
        rec["fingerprint"] = row_fingerprint(table, table.row("tiny"), seed, None)
        seeds[f"tiny/seed{seed}"] = rec
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"table": "tiny", "version": 2, "seeds": seeds}))
    records = Records(table, [path])
    summary = report.summarize(table, records)
    assert summary["rows"]["tiny"]["commits"] == ["a" * 40, "b" * 40]
    text = report.format_report(table, records, summary)
    assert "**seeds from different commits**: aaaaaaaaaa, bbbbbbbbbb" in text
    # val_seen's best evaluation is step 4 (0.5 > 0.4): val_unseen is read there (0.1), not at
    # val_unseen's own best (step 8, 0.3).
    pick = summary["rows"]["tiny"]["val_seen_pick"]
    assert pick["steps"] == [4, 4] and pick["metrics"]["spl"][0] == pytest.approx(0.1)
    assert "## Picked on val_seen" in text


def test_a_row_of_one_seed_shows_its_values_without_a_spread_and_names_the_commits_its_run_spans(tmp_path):
    table = get_table("tiny")
    table = dataclasses.replace(table, rows=tuple(dataclasses.replace(r, seeds=1) for r in table.rows))
    rec = _v1_seed(commit="a" * 40)
    rec["provenance"]["commits"] = ["a" * 40, "b" * 40]  # stopped on one commit, resumed on the next
    rec["fingerprint"] = row_fingerprint(table, table.row("tiny"), 0, None)
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"table": "tiny", "version": 2, "seeds": {"tiny/seed0": rec}}))
    records = Records(table, [path])
    text = report.format_report(table, records, report.summarize(table, records))
    rows = [line for line in text.splitlines() if line.startswith(f"| {table.row('tiny').label} | val_unseen |")]
    assert rows and all("±" not in line for line in rows), rows  # one seed: no "± 0.0" that reads as no spread
    assert "| 30.0 |" in rows[0] and "best at step 8 of [8]" in rows[0]
    assert "**one seed's run spans commits**: aaaaaaaaaa, bbbbbbbbbb" in text
    assert report.mean_sd(30.0, 1.5, seeds=2) == "30.0 ± 1.5" and report.mean_sd(30.0, 0.0, seeds=1) == "30.0"


def test_the_readme_block_shows_an_ablation_against_the_row_it_changes_only():
    mp0 = "EGP, no message passing, 1 channel − "
    block = overview.readme_block(RECORDS)
    assert f"{mp0}`r2r_cpu` |" in block and f"{mp0}`r2r_cpu_local`" not in block
    assert "EGP (r2r_cpu) − `r2r_cpu_local`" in block  # a row that ablates nothing: against the baseline
    assert f"{mp0}`r2r_cpu_local`" in overview.at_a_glance(RECORDS)  # docs/results/README.md: both
