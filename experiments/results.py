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
  measured side by side in one process on this machine (`measure_step_times`), so the
  comparison does not depend on what else the machine ran during the long runs.

A difference between two rows is called a difference only when it exceeds twice the larger of
their seeds' standard deviations; otherwise the report says "no measurable difference".
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import fcntl
import hashlib
import json
import math
import os
import pathlib
import platform
import sys
import time
from typing import Any, Callable

import numpy as np

from egp_jax import config as config_lib
from egp_jax import presets as configs
from egp_jax import xla_setup
from egp_jax.agent.networks import PolicyKind
from egp_jax.config import Config
from egp_jax.evaluation import evaluate
from egp_jax.training import parallel, runs, train
from egp_jax.training import state as state_lib
from egp_jax.xla_setup import single_threaded_eigen

SCORE_SPLIT = "val_unseen"
CONVERGED_FRACTION = 0.75  # the best evaluation must lie in this first fraction of the run
METRICS = [("TL", "trajectory_length", 1.0), ("NE", "nav_error", 1.0), ("SR", "success_rate", 100.0),
           ("OSR", "oracle_success_rate", 100.0), ("SPL", "spl", 100.0), ("nDTW", "ndtw", 100.0),
           ("SDTW", "sdtw", 100.0), ("CLS", "cls", 100.0)]
RECORD_VERSION = 1


@dataclasses.dataclass(frozen=True)
class Budget:
    """Training iterations of a row: a first budget, grown until convergence, up to a cap."""

    iterations: int
    max_iterations: int
    growth: float = 1.5


@dataclasses.dataclass(frozen=True)
class Row:
    """One row of a table: a trained preset (`config`) or a reference agent (`reference`)."""

    name: str  # run folder name and key in the records
    label: str  # shown in the tables
    config: str | None = None
    overrides: tuple[str, ...] = ()
    reference: str | None = None  # "random", ...
    seeds: int = 3
    budget: Budget | None = None
    table: str | None = None  # a row of that table, trained and recorded there, shown here too
    paper: str = ""  # the paper's number for this row, shown beside it

    @property
    def trained(self) -> bool:
        return self.config is not None


@dataclasses.dataclass(frozen=True)
class Table:
    name: str
    title: str
    rows: tuple[Row, ...]
    baseline: str  # the row the others are compared with
    splits: tuple[str, ...] = ("val_seen", "val_unseen")
    data_dir: str | None = None  # overrides every row's data.data_dir
    overrides: tuple[str, ...] = ()  # applied to every trained row
    metrics: tuple[str, ...] = ("TL", "NE", "SR", "OSR", "SPL", "nDTW")
    data_note: str = ""
    prepare: Callable[[str | None], None] | None = None  # builds the data folder if missing

    @property
    def score_split(self) -> str:
        """The split whose `select_metric` picks the best checkpoint (as `train` does)."""
        return SCORE_SPLIT if SCORE_SPLIT in self.splits else self.splits[-1]

    def row(self, name: str) -> Row:
        for r in self.rows:
            if r.name == name:
                return r
        raise ValueError(f"table {self.name!r} has no row {name!r}; rows: {', '.join(r.name for r in self.rows)}")


TABLES: dict[str, Table] = {
    "main": Table(
        name="main",
        title="EGP against the local baseline on the embedded benchmark",
        rows=(
            Row("random", "random agent", reference="random"),
            Row("synth_local", "local baseline (synth_local)", config="synth_local", budget=Budget(4000, 16000)),
            Row("synth", "EGP (synth)", config="synth", budget=Budget(3000, 9000)),
        ),
        baseline="synth_local",
        data_note="the embedded benchmark, `data/synth` (generated with seed 0, size default)",
    ),
    "r2r_novision": Table(
        name="r2r_novision",
        title="EGP against the local baseline on real R2R without image features",
        rows=(
            Row("random", "random agent", reference="random"),
            Row("r2r_cpu_local", "local baseline (r2r_cpu_local)", config="r2r_cpu_local", budget=Budget(4000, 16000)),
            Row("r2r_cpu", "EGP (r2r_cpu)", config="r2r_cpu", budget=Budget(4000, 12000)),
        ),
        baseline="r2r_cpu_local",
        data_note=("real R2R (`../shared/data`: the 90 Matterport3D graphs, the R2R train / val_seen / val_unseen "
                   "instructions, the 991-word train vocabulary), angle features only (`features=none`); val_seen is "
                   "scored as the official evaluation does (path_id_0..2)"),
    ),
    "r4r_novision": Table(
        name="r4r_novision",
        title="EGP against the local baseline on R4R (built from real R2R) without image features",
        rows=(
            Row("random", "random agent", reference="random", seeds=2),
            Row("r4r_cpu_local", "local baseline (r4r_cpu_local)", config="r4r_cpu_local", seeds=2,
                budget=Budget(4000, 12000)),
            Row("r4r_cpu", "EGP (r4r_cpu)", config="r4r_cpu", seeds=2, budget=Budget(4000, 12000)),
        ),
        baseline="r4r_cpu_local",
        overrides=("data.max_eval_episodes=2000",),
        metrics=("TL", "NE", "SR", "SPL", "nDTW", "SDTW", "CLS"),
        data_note=("R4R built by `egp r4r` from real R2R into `data/r4r/R4R/` (train 233,532 / val_seen 1,035 / "
                   "val_unseen 45,234 instructions), the real graphs and vocabulary, angle features only; val_seen "
                   "whole, val_unseen its first 2,000 instructions in file order (path ids ascending)"),
        prepare=lambda data_dir: prepare_r4r(pathlib.Path(data_dir or "data/r4r")),
    ),
    "real_features": Table(
        name="real_features",
        title="The feature path end to end: real EfficientNet-B4 features against none, on the three scans that have them",
        rows=(
            Row("random", "random agent", reference="random"),
            Row("features_none", "EGP, no features", config="r2r_cpu", seeds=3, budget=Budget(300, 900),
                overrides=("data.features=none",)),
            Row("features_b4", "EGP, EfficientNet-B4 features (1,792-d)", config="r2r_cpu", seeds=3,
                budget=Budget(300, 900), overrides=("data.features=../shared/data/features_3scans/efficientnet_b4_3scans.npz",)),
        ),
        baseline="features_none",
        splits=("val_seen",),
        data_dir="data/real_features",
        overrides=('data.eval_splits=["val_seen"]', "data.vocab=../shared/data/vocab/train_vocab.txt",
                   "data.connectivity_dir=../shared/data/connectivity", "eval_every=50", "checkpoint_every=50",
                   "log_every=10", "eval_batch_size=64"),
        data_note=("the 12 R2R train paths (36 instructions) on the three scans with real features "
                   "(`../shared/data/features_3scans`), trained on and evaluated on the same episodes (`val_seen` "
                   "here is a copy of the train file): a check that the feature path carries information, not a "
                   "generalisation result"),
        prepare=lambda data_dir: prepare_real_features(pathlib.Path(data_dir or "data/real_features")),
    ),
    "ablations": Table(
        name="ablations",
        title="The paper's Table 3 on the embedded benchmark, and what it does not test",
        rows=(
            Row("synth_local", "local baseline", config="synth_local", table="main", paper="SR 43 (Table 1)"),
            Row("synth_topk3", "EGP, top-K 3", config="synth_topk3", seeds=2, budget=Budget(3000, 9000), paper="SR 47"),
            Row("synth_topk5", "EGP, top-K 5", config="synth_topk5", seeds=2, budget=Budget(3000, 9000), paper="SR 49"),
            Row("synth_topk10", "EGP, top-K 10", config="synth_topk10", seeds=2, budget=Budget(3000, 9000),
                paper="SR 50"),
            Row("synth_ranker_loss", "EGP, top-K 16 with the top-K rows' ranker loss", config="synth_ranker_loss",
                seeds=2, budget=Budget(3000, 9000)),
            Row("synth", "EGP (default: top-K 16, 2 steps, 2 channels, nDTW supervision)", config="synth",
                table="main", paper="SR 52"),
            Row("synth_mp0_channels1", "EGP, no message passing, 1 channel", config="synth_mp0_channels1", seeds=2,
                budget=Budget(3000, 9000), paper="SR 42"),
            Row("synth_channels1", "EGP, 2 message-passing steps, 1 channel", config="synth_channels1", seeds=2,
                budget=Budget(3000, 9000), paper="SR 50 (3 steps)"),
            Row("synth_graphdim_x3", "EGP, 1 channel, planner dimension x3", config="synth_graphdim_x3", seeds=2,
                budget=Budget(3000, 9000), paper="SR 49"),
            Row("synth_sup_shortest", "EGP, shortest-path supervision", config="synth_sup_shortest", seeds=2,
                budget=Budget(3000, 9000), paper="SR 46"),
            Row("synth_sup_furthest", "EGP, graph-augmented supervision (furthest along the reference)",
                config="synth_sup_furthest", seeds=2, budget=Budget(3000, 9000)),
            Row("synth_no_route_updates", "EGP, no decoder updates along a jump's route",
                config="synth_no_route_updates", seeds=2, budget=Budget(3000, 9000)),
            Row("synth_pool_proxies", "EGP, pooling softmax over proxies (DiffPool)", config="synth_pool_proxies",
                seeds=2, budget=Budget(3000, 9000)),
            Row("synth_full_graph", "EGP, planning on the full graph (no proxies)", config="synth_full_graph",
                seeds=2, budget=Budget(3000, 9000)),
        ),
        baseline="synth",
        data_note=("the embedded benchmark, `data/synth` (seed 0, size default); the local baseline and the default "
                   "EGP rows are the main table's runs; the paper's numbers are its R2R val_unseen SR"),
    ),
    # The runner's own test table (tests/test_results.py): two rows, one seed, a few steps.
    "tiny": Table(
        name="tiny",
        title="runner check on the tiny preset",
        rows=(
            Row("random", "random agent", reference="random", seeds=1),
            Row("tiny", "EGP (tiny)", config="tiny", seeds=1, budget=Budget(8, 8)),
        ),
        baseline="random",
        data_note="`data/synth_small`",
    ),
}


SHARED_DATA = pathlib.Path("../shared/data")


def prepare_r4r(target: pathlib.Path, shared: pathlib.Path = SHARED_DATA) -> None:
    """Builds R4R's train, val_seen and val_unseen from real R2R into `target/R4R/` (skipping
    files already there): the `egp r4r` command, split by split."""
    from egp_jax.env import r4r

    for split in ("train", "val_seen", "val_unseen"):
        out = target / "R4R" / f"R4R_{split}.json"
        if out.is_file():
            continue
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".json.tmp")
        counts = r4r.r4r_cli(shared / "connectivity", shared / "R2R" / f"R2R_{split}.json", tmp)
        tmp.replace(out)
        print(f"built {out}: {counts}", file=sys.stderr)


def prepare_real_features(target: pathlib.Path, shared: pathlib.Path = SHARED_DATA) -> None:
    """Lays out the three-scan episodes as a data folder: `R2R_train.json` and `R2R_val_seen.json`
    both hold the 12 train entries on the scans with real features."""
    source = shared / "features_3scans" / "R2R_3scans.json"
    for split in ("train", "val_seen"):
        out = target / "R2R" / f"R2R_{split}.json"
        if not out.is_file():
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(source.read_text())


def get_table(name: str) -> Table:
    """The table called `name`. Raises ValueError listing the valid names."""
    try:
        return TABLES[name]
    except KeyError:
        raise ValueError(f"unknown table {name!r}; valid: {', '.join(sorted(TABLES))}") from None


# ---------------------------------------------------------------------------------------------
# Configs, fingerprints and records


def row_config(table: Table, row: Row, seed: int, data_dir: str | None = None) -> Config:
    """The config a trained row's seed runs: its preset, the table's and the row's overrides,
    the seed and the data folder."""
    cfg = configs.get(row.config)
    sets = [*table.overrides, *row.overrides, f"seed={seed}"]
    data = data_dir or table.data_dir
    if data is not None:
        sets.append(f"data.data_dir={data}")
    return config_lib.override(cfg, sets)


# Config fields a record's fingerprint leaves out: the schedule, the hardware, how the rollout
# is computed (same outputs), where the data sits and what the data implies. Fixed here rather
# than derived from `train.RESUMABLE_CHANGES`, so that recorded rows stay valid when that list
# grows; tests/test_results.py pins the fingerprints of the main table's rows.
FINGERPRINT_SKIP = (
    "num_iterations", "eval_every", "log_every", "checkpoint_every", "max_checkpoints", "devices",
    "eval_batch_size", "data.max_eval_episodes", "data.eval_splits", "data.data_dir", "agent.vocab_size",
    "rollout.early_exit", "rollout.remat_decisions", "rollout.capacity_chunks",
)
# Config fields added after rows were recorded, with the value every earlier run had: at that
# value a field is left out of the fingerprint, so that adding a field keeps the records valid.
FINGERPRINT_LATER_FIELDS = {"rollout.max_jump_hops": None, "rollout.ranker_loss": None, "select_metric": "spl"}


def fingerprint(cfg: Config) -> str:
    """A short hash of what makes a run this run: every config field but `FINGERPRINT_SKIP` (and
    `FINGERPRINT_LATER_FIELDS` at their old values)."""
    flat = config_lib.flatten(cfg)
    kept = {k: v for k, v in flat.items() if not any(k == f or k.startswith(f + ".") for f in FINGERPRINT_SKIP)
            and not (k in FINGERPRINT_LATER_FIELDS and v == FINGERPRINT_LATER_FIELDS[k])}
    return hashlib.sha256(json.dumps(kept, sort_keys=True).encode()).hexdigest()[:16]


def row_fingerprint(table: Table, row: Row, seed: int, data_dir: str | None) -> str:
    return fingerprint(row_config(table, row, seed, data_dir)) if row.trained else f"reference-{row.reference}"


def select_metric(table: Table) -> str:
    """The metric that picks its trained rows' best checkpoints (their configs' `select_metric`,
    one for the whole table, so that its rows are compared alike)."""
    found = {row_config(table, r, 0).select_metric for r in table.rows if r.trained and r.table is None}
    if len(found) > 1:
        raise ValueError(f"table {table.name!r}: its rows select checkpoints by different metrics {sorted(found)}")
    return found.pop() if found else "spl"


def machine() -> dict[str, Any]:
    cpu = "unknown"
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}


def _now() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


def _finite(tree: Any) -> Any:
    """`tree` with every NaN replaced by None (JSON has no NaN)."""
    if isinstance(tree, dict):
        return {k: _finite(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_finite(v) for v in tree]
    if isinstance(tree, float) and math.isnan(tree):
        return None
    return tree


def _stamp(record: dict) -> str:
    """When a seed record last changed: a diagnostic added later sets `updated`."""
    return record.get("updated", record.get("finished", ""))


class Records:
    """A table's records: `{"table", "version", "seeds": {"<row>/seed<s>": record}, "step_seconds", ...}`,
    kept identical in every file of `paths` (each written atomically).

    Several runner processes may work on one table (`--only` one row each): every write takes
    a lock, re-reads the first file and merges, so that no process drops another's records.
    """

    def __init__(self, table: Table, paths: list[pathlib.Path]):
        self.table, self.paths = table, paths
        self.data: dict[str, Any] = {"table": table.name, "version": RECORD_VERSION, "seeds": {}}
        self._merge(self._read())

    def _read(self) -> dict | None:
        for path in self.paths:  # the first file that exists wins; the committed record comes first
            if path.is_file():
                loaded = json.loads(path.read_text())
                if loaded.get("table") != self.table.name:
                    raise ValueError(f"{path}: holds table {loaded.get('table')!r}, not {self.table.name!r}")
                return loaded
        return None

    def _merge(self, loaded: dict | None) -> None:
        """Takes every seed record of `loaded` that is not here or finished later than ours."""
        if loaded is None:
            return
        for key, rec in loaded.get("seeds", {}).items():
            mine = self.data["seeds"].get(key)
            if mine is None or _stamp(rec) > _stamp(mine):
                self.data["seeds"][key] = rec
        for key, rec in loaded.get("superseded", {}).items():
            self.data.setdefault("superseded", {}).setdefault(key, rec)
        for key, value in loaded.items():
            if key not in ("seeds", "summary", "superseded") and key not in self.data:
                self.data[key] = value

    def get(self, row: Row, seed: int, fp: str | None) -> dict | None:
        rec = self.data["seeds"].get(f"{row.name}/seed{seed}")
        if rec is None or (fp is not None and rec.get("fingerprint") != fp):
            return None
        return rec

    def current(self, row: Row) -> list[dict]:
        """The row's seed records made by its current config, in seed order. A record whose
        fingerprint differs was made before the row's config changed: it is superseded, never
        reported or counted, and the runner trains that seed again; the new record moves it to
        `superseded` ("<row>/seed<s>@<finished>"), so that the file keeps it."""
        recs = (self.get(row, seed, row_fingerprint(self.table, row, seed, None)) for seed in range(row.seeds))
        return [rec for rec in recs if rec is not None]

    def superseded(self) -> list[str]:
        """Keys of the seed records that `current` leaves out, and of those moved aside."""
        kept = {f"{r['row']}/seed{r['seed']}" for row in self.table.rows for r in self.current(row)}
        aside = self.data.get("superseded", {})
        stale = [k for k, rec in self.data["seeds"].items() if k not in kept and f"{k}@{_stamp(rec)}" not in aside]
        return sorted(stale + list(aside))

    def put(self, row: Row, seed: int, record: dict) -> None:
        key = f"{row.name}/seed{seed}"
        old = self.data["seeds"].get(key)
        if old is not None and old.get("fingerprint") != record.get("fingerprint"):
            self.data.setdefault("superseded", {})[f"{key}@{_stamp(old)}"] = old
        self.data["seeds"][key] = record
        self.save()

    def save(self) -> None:
        self.paths[-1].parent.mkdir(parents=True, exist_ok=True)
        with open(self.paths[-1].with_suffix(".lock"), "w") as lock:  # beside the run folders, not committed
            fcntl.flock(lock, fcntl.LOCK_EX)
            self._merge(self._read())
            text = json.dumps(_finite(self.data), indent=1, sort_keys=True, allow_nan=False) + "\n"
            for path in self.paths:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".json.tmp")
                tmp.write_text(text)
                tmp.replace(path)


# ---------------------------------------------------------------------------------------------
# One seed of one row


def eval_curve(events: list[dict]) -> list[dict]:
    """Every evaluation of a run: step, cumulative training seconds and each split's summary."""
    seconds = runs.training_seconds(events)
    logged = sorted(seconds)
    out = []
    for e in events:
        if e.get("event") != "eval":
            continue
        before = [s for s in logged if s <= e["step"]]
        out.append({"step": e["step"], "train_s": seconds[before[-1]] if before else 0.0,
                    "eval": {split: _metrics_of(summary) for split, summary in e["eval"].items()}})
    return out


def _metrics_of(summary: dict) -> dict[str, float]:
    return {key: float(summary[key]) for _, key, _ in METRICS if key in summary}


def best_evaluation(curve: list[dict], max_step: float = math.inf, split: str = SCORE_SPLIT,
                    metric: str = "spl") -> dict | None:
    """The evaluation with the highest `split` `metric` (a run's `select_metric`) among those at
    `step <= max_step` (ties: the earliest)."""
    best = None
    for point in curve:
        if point["step"] <= max_step and split in point["eval"]:
            if best is None or point["eval"][split][metric] > best["eval"][split][metric]:
                best = point
    return best


def converged(curve: list[dict], split: str = SCORE_SPLIT, metric: str = "spl") -> bool:
    """Whether the `split` `metric` stopped improving over the last quarter of the run: its best
    evaluation lies within the first `CONVERGED_FRACTION` of the steps trained."""
    best = best_evaluation(curve, split=split, metric=metric)
    return best is not None and best["step"] <= CONVERGED_FRACTION * curve[-1]["step"]


def next_budget(budget: Budget, trained: int, eval_every: int) -> int | None:
    """The grown iteration budget (a multiple of `eval_every`), or None at the cap."""
    if trained >= budget.max_iterations:
        return None
    grown = math.ceil(trained * budget.growth / eval_every) * eval_every
    return min(max(grown, trained + eval_every), budget.max_iterations)


def train_to_convergence(cfg: Config, run_dir: pathlib.Path, budget: Budget, progress: bool = True,
                         split: str = SCORE_SPLIT) -> dict:
    """Trains (or resumes) `cfg` in `run_dir`, growing the budget until `converged` on `split`."""
    iterations = budget.iterations
    if (run_dir / runs.CONFIG_FILE).is_file():  # an earlier, interrupted call may have grown the budget
        iterations = max(iterations, runs.read_run_config(run_dir).num_iterations)
    start = time.time()
    while True:
        cfg = dataclasses.replace(cfg, num_iterations=iterations)
        # A finished run (its latest checkpoint at `iterations`) returns at once: train() then
        # only re-evaluates, so skip it when the log already ends there.
        events = runs.read_events(run_dir)
        last_eval = max([e["step"] for e in events if e.get("event") == "eval"], default=0)
        if last_eval < iterations or not (run_dir / "eval").is_dir():
            train.train(cfg, run_dir=run_dir, resume=True, progress=progress)
        curve = eval_curve(runs.read_events(run_dir))
        if converged(curve, split, cfg.select_metric):
            return {"converged": True, "iterations": iterations, "seconds": time.time() - start}
        grown = next_budget(budget, iterations, cfg.eval_every)
        if grown is None:
            print(f"{run_dir}: not converged at the cap of {iterations} iterations", file=sys.stderr)
            return {"converged": False, "iterations": iterations, "seconds": time.time() - start}
        print(f"{run_dir}: best {split} {cfg.select_metric} in the last quarter; extending to {grown} iterations",
              file=sys.stderr)
        iterations = grown


def evaluate_best(run_dir: pathlib.Path, splits: tuple[str, ...], progress: bool = True,
                  rollout_overrides: dict | None = None, tag: str = "") -> dict:
    """Restores the run's best checkpoint and evaluates whole splits: summaries, decision
    statistics and success of episodes with and without a graph jump. `rollout_overrides`
    changes the rollout at test time (a diagnostic: e.g. `{"max_jump_hops": 1}`); `tag` names
    its result files."""
    run = runs.load_run(run_dir, list(splits), checkpoint="best")
    cfg = run.config
    rollout_cfg = dataclasses.replace(cfg.rollout, **(rollout_overrides or {}))
    fn = evaluate.model_rollout_fn(run.agent, rollout_cfg, run.train_state.params,
                                   evaluate.stream_slots(cfg.eval_batch_size, run.mesh))
    key = runs.eval_key(cfg)
    out = {}
    for split in splits:
        result = evaluate.evaluate_split(fn, run.dataset, split, batch_size=cfg.eval_batch_size, key=key,
                                         max_episodes=cfg.data.max_eval_episodes, progress=progress, mesh=run.mesh)
        evaluate.write_result(result, run_dir / "eval", f"best_step{run.step}{tag}")
        out[split] = {"metrics": _metrics_of(result.summary), "decisions": decision_summary(result),
                      "num_episodes": int(result.summary["num_episodes"])}
    return {"step": run.step, "splits": out}


def decision_summary(result: evaluate.SplitResult) -> dict[str, float]:
    """How the agent moved over a split (see `evaluate.decision_statistics`)."""
    per = result.per_episode
    moves, jumps, backtracks = (np.asarray(per[k], np.float64) for k in ("moves", "jumps", "backtracks"))
    jumped = np.asarray(per["jumped"], bool)
    success = np.asarray(per["success"], np.float64)
    total_moves = max(moves.sum(), 1.0)
    return {
        "decisions_per_episode": float(np.mean(per["decisions"])),
        "jump_share_of_moves": float(jumps.sum() / total_moves),
        "backtrack_share_of_moves": float(backtracks.sum() / total_moves),
        "episodes_with_jump": float(jumped.mean()),
        "sr_with_jump": float(success[jumped].mean()) if jumped.any() else None,
        "sr_without_jump": float(success[~jumped].mean()) if (~jumped).any() else None,
        "graph_overflows": int(np.sum(per["graph_overflow"])),
    } | ({} if "ranker_targets" not in per else {
        # Decisions whose reference neighbour (the local baseline's target) top-K left out.
        "ranker_dropped_share": float(np.sum(per["ranker_dropped"]) / max(np.sum(per["ranker_targets"]), 1)),
    })


def run_trained_seed(table: Table, row: Row, seed: int, out_dir: pathlib.Path, data_dir: str | None,
                     progress: bool = True) -> dict:
    cfg = row_config(table, row, seed, data_dir)
    run_dir = out_dir / row.name / f"seed{seed}"
    wall = time.time()
    status = train_to_convergence(cfg, run_dir, row.budget, progress=progress, split=table.score_split)
    events = runs.read_events(run_dir)
    curve = eval_curve(events)
    best = evaluate_best(run_dir, table.splits, progress=progress)
    compile_s = [e["compile_s"] for e in events if e.get("event") == "compile"]
    return {
        "row": row.name, "seed": seed, "config": row.config, "overrides": list(row.overrides + table.overrides),
        "fingerprint": row_fingerprint(table, row, seed, data_dir), "converged": status["converged"], "iterations": status["iterations"],
        "best_step": best["step"], "train_seconds": curve[-1]["train_s"] if curve else None,
        "compile_seconds": compile_s, "wall_seconds_this_call": time.time() - wall,
        "eval": best["splits"], "curve": curve, "finished": _now(), "machine": machine(),
    }


JUMPS_OFF = {"max_jump_hops": 1}  # the diagnostic: the trained EGP agent, its jumps disabled at test time


def diagnose_jumps_off(table: Table, records: Records, out_dir: pathlib.Path, data_dir: str | None,
                       progress: bool = True) -> int:
    """Evaluates every recorded EGP seed's best checkpoint again with its global actions cut
    to the current node's neighbours (`rollout.max_jump_hops=1`: frontier nodes one hop away and
    STOP), and adds the result to the seed's record as `jumps_off`. What the planner's jumps are
    worth to the trained agent; it needs the seed's run folder. Returns the seeds evaluated."""
    done = 0
    for row in table.rows:
        if not row.trained or row.table is not None or configs.get(row.config).agent.policy is PolicyKind.LOCAL:
            continue
        for seed in range(row.seeds):
            rec = records.get(row, seed, row_fingerprint(table, row, seed, data_dir))
            if rec is None or "jumps_off" in rec:
                continue
            run_dir = out_dir / table.name / row.name / f"seed{seed}"
            if not (run_dir / "checkpoints_best").is_dir():
                print(f"[{table.name}] {row.name} seed {seed}: no run folder at {run_dir}, jumps-off diagnostic "
                      "skipped", file=sys.stderr)
                continue
            print(f"[{table.name}] {row.name} seed {seed}: evaluating with jumps disabled", file=sys.stderr)
            best = evaluate_best(run_dir, table.splits, progress, rollout_overrides=JUMPS_OFF, tag="_jumps_off")
            if best["step"] != rec["best_step"]:
                raise RuntimeError(f"{run_dir}: best checkpoint is step {best['step']}, the record's {rec['best_step']}")
            records.put(row, seed, dict(rec, jumps_off=best["splits"], updated=_now()))
            done += 1
    return done


def run_reference_seed(table: Table, row: Row, seed: int, data_dir: str | None) -> dict:
    import jax

    data = data_dir or table.data_dir
    cfg = configs.get(next(r.config for r in table.rows if r.trained))
    if data is not None:
        cfg = config_lib.override(cfg, [f"data.data_dir={data}"])
    cfg = config_lib.override(cfg, [*table.overrides, f"seed={seed}"])
    dataset = train.prepare_dataset(cfg, progress=False)
    out = {}
    for split in table.splits:
        max_hops = evaluate.reference_scan_hops(dataset.splits[split])
        result = evaluate.evaluate_split(
            evaluate.reference_rollout_fn(row.reference, max_hops), dataset, split, batch_size=cfg.eval_batch_size,
            key=jax.random.fold_in(jax.random.key(seed), 1), max_episodes=cfg.data.max_eval_episodes, progress=False)
        out[split] = {"metrics": _metrics_of(result.summary), "num_episodes": int(result.summary["num_episodes"])}
    return {"row": row.name, "seed": seed, "reference": row.reference, "fingerprint": f"reference-{row.reference}",
            "eval": out, "finished": _now(), "machine": machine()}


# ---------------------------------------------------------------------------------------------
# Step times, side by side


def measure_step_times(rows: list[tuple[Table, Row, pathlib.Path]], data_dir: str | None,
                       steps: int = 8, rounds: int = 3) -> dict:
    """Median seconds per train step of each trained row (its table, the row, its seed-0 run
    folder), measured in one process, the rows alternating (`rounds` x `steps` steps each, after
    a compile and a warm-up step), with the parameters of the row's seed-0 run where it has a
    checkpoint (a trained agent's routes, which set the route-update rounds, differ from an
    untrained one's)."""
    import jax

    setups = {}
    for table, row, run_dir in rows:
        cfg = row_config(table, row, 0, data_dir)
        try:
            # Training's splits, so that the world, and with it the step's program, is training's.
            loaded = runs.load_run(run_dir, train.training_splits(cfg), checkpoint="latest")
            cfg, dataset, state, mesh = loaded.config, loaded.dataset, loaded.train_state, loaded.mesh
        except (FileNotFoundError, ValueError):
            dataset = train.prepare_dataset(cfg, progress=False)
            cfg = state_lib.effective_config(cfg, dataset)
            mesh = parallel.make_mesh(cfg.devices)
            state = state_lib.fresh_train_state(cfg, dataset, mesh)
        # The same jitted step as training (cached on agent, configs and mesh): no new compile
        # when the row was trained in this process.
        step_fn = state_lib.make_train_step(state_lib.make_agent(cfg), cfg.rollout, cfg.optim, mesh)
        split = dataset.splits[cfg.data.train_split]
        batches = [parallel.shard_batch(split.batch(state_lib.batch_indices(cfg.seed, 10_000 + i, len(split), cfg.batch_size)), mesh)
                   for i in range(steps)]
        sim_params = parallel.replicate(dataset.sim_params, mesh)
        state, metrics = step_fn(state, sim_params, batches[0])
        jax.block_until_ready(metrics)
        setups[row.name] = (step_fn, state, sim_params, batches)
    times: dict[str, list[float]] = {name: [] for name in setups}
    for _ in range(rounds):
        for name, (step_fn, state, sim_params, batches) in setups.items():
            for batch in batches:
                t = time.perf_counter()
                state, metrics = step_fn(state, sim_params, batch)
                jax.block_until_ready(metrics)
                times[name].append(time.perf_counter() - t)
            setups[name] = (step_fn, state, sim_params, batches)
    return {
        "rows": {name: {"median_s": float(np.median(t)), "min_s": float(np.min(t)), "max_s": float(np.max(t))}
                 for name, t in times.items()},
        "steps_per_round": steps, "rounds": rounds, "measured": _now(), "machine": machine(),
        "load_average": list(os.getloadavg()),
    }


# ---------------------------------------------------------------------------------------------
# The report


def _stats(values: list[float]) -> tuple[float, float]:
    arr = np.asarray([v for v in values if v is not None and not np.isnan(v)], np.float64)
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def _seeds(n: int) -> str:
    return "1 seed" if n == 1 else f"{n} seeds"


def _fmt(mean: float, sd: float, digits: int = 1) -> str:
    if np.isnan(mean):
        return "-"
    return f"{mean:.{digits}f} ± {sd:.{digits}f}"


def _metric_stats(items: list, splits: tuple[str, ...], metrics_of: Callable[[Any, str], dict]) -> dict:
    """`{split: {metric: (mean, sd)}}` over `items`, `metrics_of(item, split)` giving one item's metrics."""
    return {split: {key: _stats([metrics_of(item, split).get(key) for item in items]) for _, key, _ in METRICS}
            for split in splits}


def summarize(table: Table, records: Records) -> dict:
    """Means and standard deviations per row, at convergence and at equal training time."""
    step_s = records.data.get("step_seconds", {}).get("rows", {})
    rows_out: dict[str, Any] = {}
    for row in table.rows:
        seeds = records.current(row)
        rows_out[row.name] = {"label": row.label, "seeds": [r["seed"] for r in seeds], "complete": len(seeds) == row.seeds}
        if not seeds:
            continue
        conv = _metric_stats(seeds, table.splits, lambda r, split: r["eval"][split]["metrics"])
        rows_out[row.name]["at_convergence"] = conv
        if row.trained:
            rows_out[row.name]["best_step"] = _stats([r["best_step"] for r in seeds])
            rows_out[row.name]["iterations"] = [r["iterations"] for r in seeds]
            rows_out[row.name]["converged"] = [r["converged"] for r in seeds]
            rows_out[row.name]["train_seconds_measured"] = _stats([r["train_seconds"] for r in seeds])
            decisions = {split: {k: _stats([r["eval"][split]["decisions"][k] for r in seeds])
                                 for k in seeds[0]["eval"][split]["decisions"]} for split in table.splits}
            rows_out[row.name]["decisions"] = decisions
            if row.name in step_s:
                rows_out[row.name]["step_seconds"] = step_s[row.name]["median_s"]
            off = [r for r in seeds if "jumps_off" in r]
            if off:
                rows_out[row.name]["jumps_off"] = {
                    "seeds": [r["seed"] for r in off],
                    "with": _metric_stats(off, table.splits, lambda r, split: r["eval"][split]["metrics"]),
                    "without": _metric_stats(off, table.splits, lambda r, split: r["jumps_off"][split]["metrics"]),
                }
    trained = [r for r in table.rows if r.trained and "step_seconds" in rows_out[r.name]]
    equal = None
    if trained and all(rows_out[r.name]["complete"] for r in trained):
        budget_s = min(rows_out[r.name]["best_step"][0] * rows_out[r.name]["step_seconds"] for r in trained)
        equal = {"budget_seconds": budget_s, "rows": {}}
        metric = select_metric(table)
        for r in trained:
            max_step = budget_s / rows_out[r.name]["step_seconds"]
            picks = [best_evaluation(rec["curve"], max_step, table.score_split, metric) for rec in records.current(r)]
            equal["rows"][r.name] = {
                "max_step": max_step, "steps": [p["step"] for p in picks],
                "metrics": _metric_stats(picks, table.splits, lambda p, split: p["eval"][split]),
            }
    return {"rows": rows_out, "equal_time": equal}


def _difference(a: tuple[float, float], b: tuple[float, float], scale: float, num_seeds: int) -> str:
    (ma, sa), (mb, sb) = a, b
    if np.isnan(ma) or np.isnan(mb):
        return "-"
    if num_seeds < 2:
        return f"{(ma - mb) * scale:+.1f} (one seed: no spread to judge it by)"
    delta = (ma - mb) * scale
    bound = 2 * max(sa, sb) * scale
    verdict = "difference" if abs(delta) > bound else "no measurable difference"
    return f"{delta:+.1f} (2 sd: {bound:.1f}): {verdict}"


def format_report(table: Table, records: Records, summary: dict) -> str:
    cols = [(c, k, s) for c, k, s in METRICS if c in table.metrics]
    rows = summary["rows"]
    lines = [f"# {table.name}: {table.title}", "",
             f"Data: {table.data_note}. Command: `python -m experiments.results {table.name}`. "
             f"Mean ± standard deviation over seeds (sample sd); SR, OSR, SPL, nDTW in %, TL and NE in metres.", ""]

    def block(title: str, values: Callable[[str, str], dict | None], extra: Callable[[str], str]) -> None:
        lines.extend([f"## {title}", "", "| agent | split | " + " | ".join(c for c, _, _ in cols) + " | |",
                      "|---|---|" + "---|" * len(cols) + "---|"])
        for row in table.rows:
            for split in table.splits:
                v = values(row.name, split)
                if v is None:
                    continue
                cells = [_fmt(v[k][0] * s, v[k][1] * s, 2 if s == 1.0 else 1) for _, k, s in cols]
                lines.append(f"| {row.label} | {split} | " + " | ".join(cells) + f" | {extra(row.name)} |")
        lines.append("")

    def conv(name, split):
        return rows[name].get("at_convergence", {}).get(split)

    def conv_extra(name):
        r = rows[name]
        if "best_step" not in r:
            return _seeds(len(r["seeds"]))
        t = r.get("step_seconds")
        time_s = f", {r['best_step'][0] * t / 60:.1f} min to the best at {t:.3f} s/step" if t else ""
        conv_flags = "all converged" if all(r["converged"]) else f"converged: {r['converged']}"
        paper = f"; paper: {table.row(name).paper}" if table.row(name).paper else ""
        return (f"{_seeds(len(r['seeds']))}{paper}; best at step {r['best_step'][0]:.0f} ± {r['best_step'][1]:.0f} of "
                f"{r['iterations']}{time_s}; {conv_flags}")

    block(f"At convergence (each seed's best checkpoint by {table.score_split} "
          f"{train.SELECT_METRICS[select_metric(table)]})", conv, conv_extra)
    eq = summary["equal_time"]
    if eq is not None:
        lines.append(f"Equal training time: {eq['budget_seconds'] / 60:.1f} min of training per agent "
                     "(the fastest-converging agent's mean steps to its best, times its step time; "
                     "each agent's steps = that time / its own step time).")
        lines.append("")
        block("At equal training time", lambda n, s: eq["rows"].get(n, {}).get("metrics", {}).get(s),
              lambda n: (f"steps ≤ {eq['rows'][n]['max_step']:.0f} (best at {eq['rows'][n]['steps']})"
                         if n in eq["rows"] else ""))
    base = table.baseline
    if rows.get(base, {}).get("at_convergence"):
        lines.extend([f"## Differences from {table.row(base).label} (mean difference; a difference only beyond "
                      "twice the larger seed sd)", ""])
        for row in table.rows:
            if row.name == base or "at_convergence" not in rows[row.name]:
                continue
            for split in table.splits:
                for c, k, s in cols:
                    if c not in ("SR", "SPL"):
                        continue
                    n = min(len(rows[row.name]["seeds"]), len(rows[base]["seeds"]))
                    d = _difference(rows[row.name]["at_convergence"][split][k], rows[base]["at_convergence"][split][k], s, n)
                    line = f"- {row.label} − `{base}`, {split} {c}, at convergence: {d}"
                    if eq is not None and row.name in eq["rows"] and base in eq["rows"]:
                        d2 = _difference(eq["rows"][row.name]["metrics"][split][k], eq["rows"][base]["metrics"][split][k], s, n)
                        line += f"; at equal time: {d2}"
                    lines.append(line)
        lines.append("")
    dec_rows = [r for r in table.rows if "decisions" in rows[r.name]]
    if dec_rows:
        # Rows whose top-K drops candidates also report how often the neighbour the local
        # baseline would take (the reference's next step) was left out of the graph.
        ranked = any("ranker_dropped_share" in rows[r.name]["decisions"][split] for r in dec_rows for split in table.splits)
        extra = (" top-K left out the reference's next neighbour |", "---|") if ranked else ("", "")
        lines.extend(["## How the trained agents move (best checkpoints, means over seeds)", "",
                      "| agent | split | decisions / episode | jumps (> 1 hop) / moves | backtracks / moves | "
                      "episodes with a jump | SR with a jump | SR without |" + extra[0],
                      "|---|---|---|---|---|---|---|---|" + extra[1]])
        for r in dec_rows:
            for split in table.splits:
                d = rows[r.name]["decisions"][split]
                pct = lambda k: _fmt(d[k][0] * 100, d[k][1] * 100) if k in d else "-"  # noqa: E731
                lines.append(f"| {r.label} | {split} | {_fmt(*d['decisions_per_episode'], digits=2)} | "
                             f"{pct('jump_share_of_moves')} | {pct('backtrack_share_of_moves')} | "
                             f"{pct('episodes_with_jump')} | {pct('sr_with_jump')} | {pct('sr_without_jump')} |"
                             + (f" {pct('ranker_dropped_share')} |" if ranked else ""))
        lines.append("")
    off_rows = [r for r in table.rows if "jumps_off" in rows[r.name]]
    if off_rows:
        lines.extend(["## Diagnostic: the trained EGP agent with its jumps disabled at test time", "",
                      "The same best checkpoints, evaluated again with `rollout.max_jump_hops=1` (the actions cut "
                      "to the frontier nodes one hop away and STOP; no jump and no return to an earlier frontier).", "",
                      "| agent | split | SR with jumps | SR jumps off | SPL with jumps | SPL jumps off | "
                      "SR: off − with | seeds |", "|---|---|---|---|---|---|---|---|"])
        for r in off_rows:
            d = rows[r.name]["jumps_off"]
            for split in table.splits:
                w, o = d["with"][split], d["without"][split]
                lines.append(f"| {r.label} | {split} | {_fmt(w['success_rate'][0] * 100, w['success_rate'][1] * 100)} | "
                             f"{_fmt(o['success_rate'][0] * 100, o['success_rate'][1] * 100)} | "
                             f"{_fmt(w['spl'][0] * 100, w['spl'][1] * 100)} | {_fmt(o['spl'][0] * 100, o['spl'][1] * 100)} | "
                             f"{_difference(o['success_rate'], w['success_rate'], 100.0, len(d['seeds']))} | "
                             f"{len(d['seeds'])} |")
        lines.append("")
    step_s = records.data.get("step_seconds")
    if step_s:
        per = ", ".join(f"{n} {v['median_s']:.3f} s" for n, v in step_s["rows"].items())
        lines.append(f"Step times (median, side by side, {step_s['measured']}, {step_s['machine']['cpu']}, "
                     f"{step_s['machine']['cores']} cores): {per}.")
    reported = [r for row in table.rows for r in records.current(row)]
    machines = sorted({(r["machine"]["cpu"], r["machine"]["cores"]) for r in reported})
    dates = sorted(r["finished"][:10] for r in reported)
    if dates:
        lines.append(f"Runs finished {dates[0]} to {dates[-1]} on " + "; ".join(f"{c} ({n} cores)" for c, n in machines) + ".")
    old = records.superseded()
    if old:
        lines.append("")
        lines.append("Superseded (made before their row's config changed; kept in `results.json`, not reported): "
                     + ", ".join(f"`{k}`" for k in old) + ".")
    return "\n".join(lines) + "\n"


def plot_table(table: Table, records: Records, summary: dict, out_path: pathlib.Path) -> pathlib.Path:
    """Bars of SR and SPL per row and split at convergence, every seed a point."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(table.splits), figsize=(4.2 * len(table.splits), 3.6), squeeze=False)
    width = 0.8 / max(len(table.rows), 1)
    for ax, split in zip(axes[0], table.splits):
        for i, row in enumerate(table.rows):
            seeds = records.current(row)
            for j, key in enumerate(("success_rate", "spl")):
                vals = [100 * r["eval"][split]["metrics"][key] for r in seeds if split in r["eval"]]
                if not vals:
                    continue
                x = j + (i - (len(table.rows) - 1) / 2) * width
                ax.bar(x, np.mean(vals), width * 0.9, color=f"C{i}", alpha=0.6, label=row.label if j == 0 else None)
                ax.scatter(np.full(len(vals), x) + np.linspace(-0.25, 0.25, len(vals)) * width, vals,
                           color="black", s=10, zorder=3)
        ax.set_xticks([0, 1], ["SR", "SPL"])
        ax.set_ylabel("%")
        ax.set_title(split)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{table.name}: at convergence (bars: mean; points: seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)
    return out_path


def plot_curves(table: Table, records: Records, summary: dict, out_path: pathlib.Path) -> pathlib.Path:
    """Score-split selection metric (`select_metric`) of every trained seed against iterations
    and against training time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric = select_metric(table)
    fig, (ax_it, ax_t) = plt.subplots(1, 2, figsize=(10, 3.8))
    for i, row in enumerate(table.rows):
        if not row.trained:
            continue
        step_s = summary["rows"][row.name].get("step_seconds")
        for rec in records.current(row):
            steps = np.array([p["step"] for p in rec["curve"]])
            spl = np.array([100 * p["eval"][table.score_split][metric] for p in rec["curve"]])
            label = row.label if rec["seed"] == 0 else None
            ax_it.plot(steps, spl, color=f"C{i}", lw=1, marker="o", ms=2, alpha=0.8, label=label)
            seconds = steps * step_s if step_s else np.array([p["train_s"] for p in rec["curve"]])
            ax_t.plot(seconds / 60, spl, color=f"C{i}", lw=1, marker="o", ms=2, alpha=0.8, label=label)
    ax_it.set_xlabel("iterations")
    ax_t.set_xlabel("training time, min (iterations × step time measured side by side)")
    for ax in (ax_it, ax_t):
        ax.set_ylabel(f"{table.score_split} {train.SELECT_METRICS[metric]}, %")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # no trained seed reported yet: no legend
            ax.legend(fontsize=7)
    fig.suptitle(f"{table.name}: learning curves, one line per seed", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)
    return out_path


def write_report(table: Table, records: Records, dirs: list[pathlib.Path]) -> dict:
    summary = summarize(table, records)
    records.data["summary"] = summary
    records.save()
    text = format_report(table, records, summary)
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
        (d / "table.md").write_text(text)
        if records.data["seeds"]:
            plot_table(table, records, summary, d / f"{table.name}.png")
            if any(r.trained for r in table.rows):
                plot_curves(table, records, summary, d / f"{table.name}_curves.png")
    return summary


# ---------------------------------------------------------------------------------------------
# The driver


def run_table(table: Table, *, out: pathlib.Path, record: pathlib.Path | None, only: list[str] | None = None,
              seeds: int | None = None, data_dir: str | None = None, report_only: bool = False,
              measure: str = "auto", progress: bool = True, only_seeds: list[int] | None = None,
              jumps_off: bool = False) -> dict:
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

    for row in table.rows:
        owner, owned, owner_records = owner_of(row)
        for seed in range(row.seeds):
            fp = row_fingerprint(owner, owned, seed, data_dir)
            rec = owner_records.get(owned, seed, fp)
            wanted = not (only and row.name not in only) and not (only_seeds is not None and seed not in only_seeds)
            if rec is None and not report_only and wanted:
                where = owner.name if owner is not table else table.name
                print(f"[{where}] {row.name} seed {seed}: running", file=sys.stderr)
                rec = (run_trained_seed(owner, owned, seed, out / owner.name, data_dir, progress) if row.trained
                       else run_reference_seed(owner, owned, seed, data_dir))
                owner_records.put(owned, seed, rec)
            elif rec is not None and owner is table:
                print(f"[{table.name}] {row.name} seed {seed}: recorded, skipped", file=sys.stderr)
            if rec is not None and owner is not table and records.get(row, seed, fp) != rec:
                records.put(row, seed, rec)  # a copy, so that this table's records stand alone
    if jumps_off:
        diagnose_jumps_off(table, records, out, data_dir, progress)
    trained = [r for r in table.rows if r.trained]
    complete = all(owner_of(r)[2].get(owner_of(r)[1], s, row_fingerprint(*owner_of(r)[:2], s, data_dir)) is not None
                   for r in trained for s in range(r.seeds))
    # Measuring trains nothing but needs the data and the run folders, so `--report` never measures.
    if trained and not report_only and (
            measure == "always" or (measure == "auto" and complete and "step_seconds" not in records.data)):
        print(f"[{table.name}] measuring step times side by side", file=sys.stderr)
        runs_of = [(owner_of(r)[0], owner_of(r)[1], out / owner_of(r)[0].name / r.name / "seed0") for r in trained]
        records.data["step_seconds"] = measure_step_times(runs_of, data_dir)
        records.save()
    summary = write_report(table, records, dirs)
    print((dirs[-1] / "table.md").read_text())
    return summary


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("table", help=f"one of: {', '.join(sorted(TABLES))}")
    parser.add_argument("--only", default=None, help="comma-separated row names")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per row (default: the table's)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/results"))
    parser.add_argument("--record", type=pathlib.Path, default=pathlib.Path("docs/results"),
                        help="committed records folder ('none' to keep records under --out only)")
    parser.add_argument("--only-seeds", default=None,
                        help="comma-separated seed indices to run (e.g. '1' beside another process running '0')")
    parser.add_argument("--jumps-off", action="store_true",
                        help="also evaluate every recorded EGP seed with its graph jumps disabled (a diagnostic)")
    parser.add_argument("--data", default=None, help="the data folder instead of the table's")
    parser.add_argument("--report", action="store_true", help="train nothing; rebuild the report")
    parser.add_argument("--measure", choices=["auto", "always", "never"], default="auto")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    try:
        table = get_table(args.table)
    except ValueError as err:
        parser.error(str(err))
    xla_setup.enable_default_compilation_cache()
    record = None if str(args.record) == "none" else args.record
    run_table(table, out=args.out, record=record, only=args.only.split(",") if args.only else None,
              seeds=args.seeds, data_dir=args.data, report_only=args.report, measure=args.measure,
              progress=not args.quiet,
              only_seeds=[int(s) for s in args.only_seeds.split(",")] if args.only_seeds else None,
              jumps_off=args.jumps_off)


if __name__ == "__main__":
    single_threaded_eigen()
    main()
