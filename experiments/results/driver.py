"""The driver: train and evaluate every unfinished (row, seed) of a table, then report."""
from __future__ import annotations

import dataclasses
import pathlib
import sys

from egp_jax import compiled
from experiments.results.records import Records, row_fingerprint
from experiments.results.report import write_report
from experiments.results.runner import diagnose_jumps_off, measure_step_times, run_reference_seed, run_trained_seed
from experiments.results.tables import Row, Table, get_table

__all__ = ["run_table"]


def run_table(table: Table, *, out: pathlib.Path, record: pathlib.Path | None, only: list[str] | None = None,
              seeds: int | None = None, data_dir: str | None = None, report_only: bool = False,
              measure: str = "auto", progress: bool = True, only_seeds: list[int] | None = None,
              jumps_off: bool = False, retrain: bool = False) -> dict:
    """Trains and evaluates every unfinished (row, seed) of `table`, then writes the report.

    Args:
      out: where run folders go (`<out>/<table>/<row>/seed<s>`) with a copy of the records.
      record: the committed records folder (`<record>/<table>/`), or None.
      only: row names to run (the report covers all recorded rows).
      seeds: seeds per row instead of the table's.
      only_seeds: seed indices to run (others are reported if recorded, never trained), so
        that two processes can train different seeds of a row side by side.
      data_dir: the data folder instead of the table's (tests).
      report_only: train nothing, rebuild the report from the records.
      measure: "auto" measures step times once every trained row is complete and none are
        recorded; "always" re-measures; "never" skips.
      jumps_off: also run the jumps-off diagnostic on every recorded EGP seed (`diagnose_jumps_off`);
        with `retrain`, a seed whose run folder is gone is trained afresh for it.
    """
    if seeds is not None:
        table = dataclasses.replace(table, rows=tuple(dataclasses.replace(r, seeds=seeds) for r in table.rows))
    if only:
        for name in only:
            table.row(name)  # raises for an unknown row
    out_dir = out / table.name
    if table.prepare is not None and not report_only:
        table.prepare(data_dir or table.data_dir)
    dirs = [out_dir] + ([record / table.name] if record is not None else [])
    records = Records(table, [d / "results.json" for d in reversed(dirs)])
    owners: dict[str, Records] = {table.name: records}

    def owner_of(row: Row) -> tuple[Table, Row, Records]:
        """The table a row is trained and recorded in (its own, or `row.table`)."""
        if row.table is None:
            return table, row, records
        owner = get_table(row.table)
        if owner.name not in owners:
            owners[owner.name] = Records(owner, [d.parent / owner.name / "results.json" for d in reversed(dirs)])
        return owner, owner.row(row.name), owners[owner.name]

    compiled_for = None  # the row whose compiled programs this process holds
    for row in table.rows:
        owner, owned, owner_records = owner_of(row)
        for seed in range(row.seeds):
            fp = row_fingerprint(owner, owned, seed, data_dir)
            rec = owner_records.get(owned, seed, fp)
            wanted = not (only and row.name not in only) and not (only_seeds is not None and seed not in only_seeds)
            if rec is None and not report_only and wanted:
                if compiled_for not in (None, row.name):
                    # Another model's programs must not pile up on this one's: a whole table in
                    # one process would run out of memory maps (`compiled.release_compiled_programs`).
                    # The last row's stay, for the step-time measurement below.
                    compiled.release_compiled_programs()
                compiled_for = row.name
                where = owner.name if owner is not table else table.name
                print(f"[{where}] {row.name} seed {seed}: running", file=sys.stderr)
                rec = (run_trained_seed(owner, owned, seed, out / owner.name, data_dir, progress) if row.trained
                       else run_reference_seed(owner, owned, seed, data_dir))
                owner_records.put(owned, seed, rec)
            elif rec is not None and owner is table and not report_only:
                print(f"[{table.name}] {row.name} seed {seed}: recorded, skipped", file=sys.stderr)
            if rec is not None and owner is not table and records.get(row, seed, fp) != rec:
                records.put(row, seed, rec)  # a copy, so that this table's records stand alone
    if jumps_off:
        diagnose_jumps_off(table, records, out, data_dir, progress, retrain=retrain)
    trained = [r for r in table.rows if r.trained]
    complete = all(owner_of(r)[2].get(owner_of(r)[1], s, row_fingerprint(*owner_of(r)[:2], s, data_dir)) is not None
                   for r in trained for s in range(r.seeds))
    # Measuring trains nothing but needs the data and the run folders, so `--report` never measures.
    if trained and not report_only and (
            measure == "always" or (measure == "auto" and complete and records.step_times is None)):
        print(f"[{table.name}] measuring step times side by side", file=sys.stderr)
        runs_of = [(owner_of(r)[0], owner_of(r)[1], out / owner_of(r)[0].name / r.name / "seed0") for r in trained]
        records.set_step_times(measure_step_times(runs_of, data_dir, reference=table.baseline))
    summary = write_report(table, records, dirs)
    if report_only:
        counted = sum(len(r["seeds"]) for r in summary["rows"].values())
        print(f"[{table.name}] report rebuilt from {counted} recorded seeds", file=sys.stderr)
    if progress:
        print((dirs[-1] / "table.md").read_text())
    return summary
