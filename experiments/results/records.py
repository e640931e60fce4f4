"""What makes a seed's run that run (configs and fingerprints) and the records of finished seeds
(`Records`, over the typed file of `experiments.results.schema`)."""
from __future__ import annotations

import fcntl
import hashlib
import json
import pathlib

from egp_jax import config as config_lib
from egp_jax import fileio, presets
from egp_jax.config import Config
from experiments.results.schema import SCHEMA_VERSION, SeedRecord, StepTimes, TableFile
from experiments.results.tables import Row, Table

__all__ = [
    "FINGERPRINT_LATER_FIELDS", "FINGERPRINT_SKIP", "RECORD_VERSION", "fingerprint", "Records", "row_config",
    "row_fingerprint", "select_metric",
]

RECORD_VERSION = SCHEMA_VERSION  # the version `Records` writes (`schema.TableFile`)


def row_config(table: Table, row: Row, seed: int, data_dir: str | None = None) -> Config:
    """The config a trained row's seed runs: its preset, the table's and the row's overrides,
    the seed and the data folder."""
    return presets.resolve(row.config, [*table.overrides, *row.overrides], data_dir=data_dir or table.data_dir,
                           seed=seed)


# Config fields a record's fingerprint leaves out: the run settings (the schedule, the hardware,
# how the rollout is computed: `config.RUN_SETTINGS`, the same outputs), where the data sits and
# what the data implies. tests/test_results.py pins the fingerprints of the main table's rows, so
# that a change to these rules cannot silently retire the committed records.
FINGERPRINT_SKIP = (*config_lib.RUN_SETTINGS, "data.data_dir", "agent.vocab_size")
# Config fields added after rows were recorded, with the value every earlier run had: at that
# value a field is left out of the fingerprint, so that adding a field keeps the records valid.
FINGERPRINT_LATER_FIELDS = {"rollout.max_jump_hops": None, "rollout.ranker_loss": None, "select_metric": "spl"}


def fingerprint(cfg: Config) -> str:
    """A short hash of what makes a run this run: every config field but `FINGERPRINT_SKIP` (and
    `FINGERPRINT_LATER_FIELDS` at their old values)."""
    flat = config_lib.flatten(cfg)
    kept = {k: v for k, v in flat.items() if not config_lib.covers(FINGERPRINT_SKIP, k)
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


class Records:
    """A table's records (`schema.TableFile`: the seeds' `SeedRecord`s, the superseded ones,
    the step times), kept identical in every file of `paths` (each written atomically).

    Several runner processes may work on one table (`--only` one row each): every write takes
    a lock, re-reads the first file and merges, so that no process drops another's records.
    """

    def __init__(self, table: Table, paths: list[pathlib.Path]):
        self.table, self.paths = table, paths
        self.file = TableFile(table=table.name)
        self._merge(self._read())

    def _read(self) -> TableFile | None:
        for path in self.paths:  # the first file that exists wins; the committed record comes first
            if path.is_file():
                loaded = TableFile.load(path)
                if loaded.table != self.table.name:
                    raise ValueError(f"{path}: holds table {loaded.table!r}, not {self.table.name!r}")
                return loaded
        return None

    def _merge(self, loaded: TableFile | None) -> None:
        """Takes every seed record of `loaded` that is not here or changed later than ours."""
        if loaded is None:
            return
        for key, rec in loaded.seeds.items():
            mine = self.file.seeds.get(key)
            if mine is None or rec.stamp > mine.stamp:
                self.file.seeds[key] = rec
        for key, rec in loaded.superseded.items():
            self.file.superseded.setdefault(key, rec)
        if self.file.step_times is None:
            self.file.step_times = loaded.step_times
        for key, value in loaded.extra.items():
            self.file.extra.setdefault(key, value)

    @property
    def seeds(self) -> dict[str, SeedRecord]:
        return self.file.seeds

    @property
    def step_times(self) -> StepTimes | None:
        return self.file.step_times

    def get(self, row: Row, seed: int, fp: str | None) -> SeedRecord | None:
        rec = self.file.seeds.get(f"{row.name}/seed{seed}")
        if rec is None or (fp is not None and rec.fingerprint != fp):
            return None
        return rec

    def current(self, row: Row) -> list[SeedRecord]:
        """The row's seed records made by its current config, in seed order. A record whose
        fingerprint differs was made before the row's config changed: it is superseded, never
        reported or counted, and the runner trains that seed again; the new record moves it to
        `superseded` ("<row>/seed<s>@<stamp>"), so that the file keeps it."""
        recs = (self.get(row, seed, row_fingerprint(self.table, row, seed, None)) for seed in range(row.seeds))
        return [rec for rec in recs if rec is not None]

    def superseded(self) -> list[str]:
        """Keys of the seed records that `current` leaves out, and of those moved aside."""
        kept = {r.key for row in self.table.rows for r in self.current(row)}
        aside = self.file.superseded
        stale = [k for k, rec in self.file.seeds.items() if k not in kept and f"{k}@{rec.stamp}" not in aside]
        return sorted(stale + list(aside))

    def put(self, row: Row, seed: int, record: SeedRecord) -> None:
        key = f"{row.name}/seed{seed}"
        old = self.file.seeds.get(key)
        if old is not None and old.fingerprint != record.fingerprint:
            self.file.superseded[f"{key}@{old.stamp}"] = old
        self.file.seeds[key] = record
        self.save()

    def set_step_times(self, step_times: StepTimes) -> None:
        self.file.step_times = step_times
        self.save()

    def set_summary(self, summary: dict) -> None:
        self.file.summary = summary
        self.save()

    def save(self) -> None:
        self.paths[-1].parent.mkdir(parents=True, exist_ok=True)
        with open(self.paths[-1].with_suffix(".lock"), "w") as lock:  # beside the run folders, not committed
            fcntl.flock(lock, fcntl.LOCK_EX)
            self._merge(self._read())
            text = self.file.to_json()
            for path in self.paths:
                path.parent.mkdir(parents=True, exist_ok=True)
                fileio.atomic_write_text(path, text)
