"""The result tables: their rows (trained presets and reference agents), budgets and data."""
from __future__ import annotations

import dataclasses
import pathlib
import sys
from typing import Callable

from egp_jax import fileio

__all__ = [
    "METRICS", "SCORE_SPLIT", "SHARED_DATA", "TABLES", "Budget", "get_table", "prepare_r4r", "prepare_real_features",
    "Row", "Table",
]

SCORE_SPLIT = "val_unseen"
# The metrics a report can show: (column, summary key, scale to the printed unit).
METRICS = [("TL", "trajectory_length", 1.0), ("NE", "nav_error", 1.0), ("SR", "success_rate", 100.0),
           ("OSR", "oracle_success_rate", 100.0), ("SPL", "spl", 100.0), ("nDTW", "ndtw", 100.0),
           ("SDTW", "sdtw", 100.0), ("CLS", "cls", 100.0)]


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
    versus: str | None = None  # the row this one ablates (one thing changed): judged against it too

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
    compared: tuple[str, ...] = ("SR", "SPL")  # the metrics the "Differences" section judges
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
            Row("r2r_cpu_local", "local baseline (r2r_cpu_local)", config="r2r_cpu_local", budget=Budget(4000, 16000),
                paper="SR 43 (Table 1)"),
            Row("r2r_cpu", "EGP (r2r_cpu)", config="r2r_cpu", budget=Budget(4000, 12000), paper="SR 52 (Table 1)"),
            # The paper's Table 3 planning and supervision rows (its R2R val_unseen SR beside each).
            Row("r2r_cpu_mp0_channels1", "EGP, no message passing, 1 channel", config="r2r_cpu_mp0_channels1",
                budget=Budget(4000, 12000), paper="SR 42", versus="r2r_cpu"),
            Row("r2r_cpu_sup_shortest", "EGP, shortest-path supervision", config="r2r_cpu_sup_shortest",
                budget=Budget(4000, 12000), paper="SR 46", versus="r2r_cpu"),
            Row("r2r_cpu_channels1", "EGP, 2 message-passing steps, 1 channel", config="r2r_cpu_channels1", seeds=2,
                budget=Budget(4000, 12000), paper="SR 50 (3 steps)", versus="r2r_cpu"),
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
        # R4R's references are long detours: fidelity to the path (nDTW, SDTW, CLS) is what it
        # measures, beside success.
        compared=("SR", "SPL", "nDTW", "SDTW", "CLS"),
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
            Row("synth_topk5", "EGP, top-K 5", config="synth_topk5", seeds=3, budget=Budget(3000, 9000), paper="SR 49"),
            Row("synth_topk10", "EGP, top-K 10", config="synth_topk10", seeds=2, budget=Budget(3000, 9000),
                paper="SR 50"),
            Row("synth_ranker_loss", "EGP, top-K 16 with the top-K rows' ranker loss", config="synth_ranker_loss",
                seeds=3, budget=Budget(3000, 9000)),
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
    # Issue 38's reading against real R2R: the r2r_novision runs see no images, the embedded
    # benchmark's do. The same three agents on the embedded benchmark without image features
    # (angle features only, as on real R2R) tell whether message passing matters there once the
    # view no longer says where to go.
    "synth_novision": Table(
        name="synth_novision",
        title="The planning ablation on the embedded benchmark without image features",
        rows=(
            Row("random", "random agent", reference="random"),
            Row("synth_local", "local baseline, no vision", config="synth_local", budget=Budget(4000, 16000),
                paper="SR 43 (Table 1)"),
            Row("synth", "EGP, no vision", config="synth", budget=Budget(3000, 9000), paper="SR 52 (Table 1)"),
            Row("synth_mp0_channels1", "EGP, no vision, no message passing, 1 channel", config="synth_mp0_channels1",
                budget=Budget(3000, 9000), paper="SR 42", versus="synth"),
        ),
        baseline="synth_local",
        overrides=("data.features=none",),
        data_note=("the embedded benchmark, `data/synth` (seed 0, size default), angle features only "
                   "(`features=none`), as the r2r_novision runs; the paper's numbers are its R2R val_unseen SR, "
                   "with vision"),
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
            fileio.atomic_write_text(out, source.read_text())


def get_table(name: str) -> Table:
    """The table called `name`. Raises ValueError listing the valid names."""
    try:
        return TABLES[name]
    except KeyError:
        raise ValueError(f"unknown table {name!r}; valid: {', '.join(sorted(TABLES))}") from None

