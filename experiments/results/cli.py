"""`python -m experiments.results TABLE ...`: the command line of the result tables."""
from __future__ import annotations

import argparse
import pathlib
import sys

from egp_jax import xla_setup
from experiments.results.driver import run_table
from experiments.results.overview import REPORTED_TABLES, write_overview
from experiments.results.tables import TABLES, get_table

__all__ = ["DEFAULT_RECORD", "main"]

DEFAULT_RECORD = pathlib.Path("docs/results")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.results",
        description="Result tables: train every row of a table over seeds, to convergence, and compare them.")
    parser.add_argument("table", nargs="?", default=None,
                        help=f"one of: {', '.join(sorted(TABLES))} (with --report alone: every table)")
    parser.add_argument("--only", default=None, help="comma-separated row names")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per row (default: the table's)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/results"))
    parser.add_argument("--record", type=pathlib.Path, default=DEFAULT_RECORD,
                        help="committed records folder ('none' to keep records under --out only)")
    parser.add_argument("--only-seeds", default=None,
                        help="comma-separated seed indices to run (e.g. '1' beside another process running '0')")
    parser.add_argument("--jumps-off", action="store_true",
                        help="also evaluate every recorded EGP seed with its graph jumps disabled (a diagnostic)")
    parser.add_argument("--retrain", action="store_true",
                        help="with --jumps-off: train a recorded seed whose run folder is gone afresh for it "
                             "(its record keeps its own numbers)")
    parser.add_argument("--data", default=None, help="the data folder instead of the table's")
    parser.add_argument("--report", action="store_true", help="train nothing; rebuild the report")
    parser.add_argument("--measure", choices=["auto", "always", "never"], default="auto")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    if args.table is None and not args.report:
        parser.error("name a table (or pass --report alone to rebuild every table's report)")
    if args.retrain and not args.jumps_off:
        parser.error("--retrain trains seeds for the jumps-off diagnostic: pass it with --jumps-off")
    try:
        tables = [get_table(args.table)] if args.table else [get_table(n) for n in REPORTED_TABLES]
        only_seeds = [int(s) for s in args.only_seeds.split(",")] if args.only_seeds else None
    except ValueError as err:
        parser.error(str(err))
    xla_setup.enable_default_compilation_cache()
    record = None if str(args.record) == "none" else args.record
    for table in tables:
        run_table(table, out=args.out, record=record, only=args.only.split(",") if args.only else None,
                  seeds=args.seeds, data_dir=args.data, report_only=args.report, measure=args.measure,
                  progress=not args.quiet, only_seeds=only_seeds, jumps_off=args.jumps_off,
                  retrain=args.retrain)
    if record is not None and args.data is None and all(t.name in REPORTED_TABLES for t in tables):
        overview = write_overview(record, readme="README.md" if record == DEFAULT_RECORD else None)
        print(f"wrote {overview}", file=sys.stderr)
