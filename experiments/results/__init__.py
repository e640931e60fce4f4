"""Result tables: train every row of a table over seeds, to convergence, and compare them.

    python -m experiments.results main                 # train what is missing, then report
    python -m experiments.results main --only synth    # one row
    python -m experiments.results main --report        # rebuild the report from the records

A table (`TABLES`) is a list of rows on one dataset: reference agents (evaluated per seed) and
trained presets (`egp_jax.presets`, with overrides). For each trained row and seed the
runner trains into `runs/results/<table>/<row>/seed<s>` and extends the run until it has
converged: the best validation score on the table's score split (val_unseen; the rows'
`select_metric`: SPL, nDTW on R4R) lies in the first three quarters of the evaluations so far
(`converged`), growing the budget by `Budget.growth`
up to `Budget.max_iterations`. It then restores the best checkpoint, evaluates it on the
table's whole splits (greedy; submission files in the run's `eval/`) and records the result.

Records are written as soon as a row's seed finishes, both under `runs/results/<table>/` and
under `docs/results/<table>/results.json` (`--record`), which is committed: a row recorded there
with the same config fingerprint is done and is never retrained, so a table survives being cut
off (unfinished runs resume from their newest checkpoint) and a fresh clone without `runs/`.

The report (`table.md`, `<table>.png`, `<table>_curves.png` beside the records) gives each
table twice, with mean and standard deviation over seeds:

* at convergence: every agent's best checkpoint;
* at equal training time: each agent's best evaluation within the training time the fastest
  converging agent needed, where training time is iterations times the agent's step time
  measured in one process on this machine, each row alternating with the table's baseline
  (`measure_step_times`), so the comparison does not depend on what else the machine ran
  during the long runs.

A difference between two rows is called a difference only when it exceeds twice the larger of
their seeds' standard deviations; otherwise the report says "no measurable difference".

Modules, each importing only those before it:

* `tables`: the tables, their rows (`Row`: a preset or a reference agent), budgets and data;
* `records`: a row's config and fingerprint, and `Records`, the committed results;
* `runner`: one seed of one row (train to convergence, evaluate the best checkpoint), the
  jumps-off diagnostic and the step times side by side;
* `schema`: the typed records (`SeedRecord`, `StepTimes`, `TableFile`) and their JSON form;
* `report`: means, spreads, differences, `table.md` and the pictures, section by section;
* `driver`: `run_table`, the whole table; `overview`: docs/results/README.md and the README's
  generated block; `diagnostics`: numbers with records of their own; `cli`: the command line.

The package exports the interface below; the rule functions (`runner.converged`,
`report.difference`, ...) are imported from their modules.
"""
from experiments.results.tables import TABLES, Budget, Row, Table, get_table
from experiments.results.schema import Provenance, SeedRecord, SplitResult, StepTimes, TableFile
from experiments.results.records import Records
from experiments.results.driver import run_table
from experiments.results.overview import write_overview
from experiments.results.cli import main

__all__ = [
    "TABLES", "Budget", "Provenance", "Records", "Row", "SeedRecord", "SplitResult", "StepTimes", "Table", "TableFile",
    "get_table", "main", "run_table", "write_overview",
]
