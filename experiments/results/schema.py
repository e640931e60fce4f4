"""The records of a result table, typed: what a finished seed, a step-time measurement and a
table's file hold, with their JSON form in one place.

`TableFile.load` reads every version ever written (version 1 had no provenance: it reads as
"unknown"); `TableFile.to_json` writes the current `SCHEMA_VERSION`. The JSON keeps the names
and nesting of version 1, so older readers still read the seeds; keys a record holds that this
schema does not know are kept as they were (`extra`), never dropped.

Shapes (JSON):

* seed record: `row`, `seed`, `fingerprint`, `eval` (`{split: {"metrics", "num_episodes",
  "decisions"?}}`), `finished`, `machine`, `provenance`; a trained seed also `config`,
  `overrides`, `converged`, `iterations`, `best_step`, `train_seconds`, `compile_seconds`,
  `wall_seconds_this_call`, `curve` (`[{"step", "train_s", "eval": {split: {metric: value}}}]`),
  and after the jumps-off diagnostic `jumps_off` (as `eval`), `jumps_off_provenance`, `updated`
  (for a seed trained afresh for the diagnostic, its run folder being gone, also `jumps_off_with`,
  as `eval`: the fresh best checkpoint with its jumps, and `jumps_off_retrained`: `{"run",
  "best_step", "iterations", "converged"}`); a reference agent's `reference`.
* step times: `rows` (`{row: {"median_s", "min_s", "max_s", "ratio"}}`), `reference`,
  `steps_per_round`, `rounds`, `measured`, `machine`, `load_average`, `provenance`.
* the file: `table`, `version`, `seeds` (`{"<row>/seed<s>": record}`), `superseded`
  (`{"<row>/seed<s>@<stamp>": record}`), `step_seconds`, `summary` (derived by the report).
"""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Any

from egp_jax import provenance as provenance_lib

__all__ = [
    "SCHEMA_VERSION", "UNKNOWN", "Provenance", "RowStepTime", "SeedRecord", "SplitResult", "StepTimes", "TableFile",
]

SCHEMA_VERSION = 2
UNKNOWN = provenance_lib.UNKNOWN


def _finite(tree: Any) -> Any:
    """`tree` with every NaN replaced by None (JSON has no NaN)."""
    if isinstance(tree, dict):
        return {k: _finite(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_finite(v) for v in tree]
    if isinstance(tree, float) and math.isnan(tree):
        return None
    return tree


@dataclasses.dataclass(frozen=True)
class Provenance:
    """Which code and machine made a record (`egp_jax.provenance`); "unknown" where a record
    predates provenance. `commits` are the commits of every training start of a trained seed
    (a seed resumed across sessions may span several), `training_starts` those starts."""

    commit: str = UNKNOWN
    dirty: bool | None = None
    versions: dict[str, str] = dataclasses.field(default_factory=dict)
    cpu: str = UNKNOWN
    time: str | None = None
    commits: tuple[str, ...] = ()
    training_starts: tuple[dict, ...] = ()

    @property
    def known(self) -> bool:
        return self.commit != UNKNOWN

    @property
    def code(self) -> tuple[str, ...]:
        """The commits whose code computed the record: the training starts' (a trained seed),
        else the recording process's."""
        return self.commits or (self.commit,)

    @classmethod
    def from_dict(cls, data: dict | None, machine: dict | None = None) -> "Provenance":
        if not data:
            return cls(cpu=(machine or {}).get("cpu", UNKNOWN))
        return cls(
            commit=data.get("commit", UNKNOWN), dirty=data.get("dirty"), versions=dict(data.get("versions", {})),
            cpu=data.get("machine", {}).get("cpu", (machine or {}).get("cpu", UNKNOWN)), time=data.get("time"),
            commits=tuple(data.get("commits", ())), training_starts=tuple(data.get("training_starts", ())))

    @classmethod
    def now(cls, events: list[dict] | None = None) -> "Provenance":
        """This process's provenance; with a run's `metrics.jsonl` events, also every training
        start's (`start` events)."""
        here = provenance_lib.provenance()
        starts: tuple[dict, ...] = ()
        commits: tuple[str, ...] = ()
        if events is not None:
            starts = tuple({"step": e["step"], "commit": e.get("commit", UNKNOWN), "dirty": e.get("dirty"),
                            "cpu": e.get("machine", {}).get("cpu", UNKNOWN), "time": e.get("time")}
                           for e in events if e.get("event") == "start")
            commits = tuple(sorted({s["commit"] for s in starts})) or (UNKNOWN,)
        return cls(commit=here["commit"], dirty=here["dirty"], versions=dict(here["versions"]),
                   cpu=here["machine"]["cpu"], time=here["time"], commits=commits, training_starts=starts)

    def to_dict(self) -> dict:
        out = {"commit": self.commit, "dirty": self.dirty, "versions": dict(self.versions),
               "machine": {"cpu": self.cpu}, "time": self.time}
        if self.commits:
            out["commits"] = list(self.commits)
        if self.training_starts:
            out["training_starts"] = [dict(s) for s in self.training_starts]
        return out


@dataclasses.dataclass(frozen=True)
class SplitResult:
    """One split's evaluation of a checkpoint (or a reference agent): the metrics (summary keys,
    fractions and metres), the episodes scored and, for a trained agent, how it moved."""

    metrics: dict[str, float]
    num_episodes: int | None = None
    decisions: dict[str, float] | None = None

    @classmethod
    def from_dict(cls, data: dict) -> "SplitResult":
        return cls(metrics=dict(data["metrics"]), num_episodes=data.get("num_episodes"),
                   decisions=None if data.get("decisions") is None else dict(data["decisions"]))

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"metrics": dict(self.metrics), "num_episodes": self.num_episodes}
        if self.decisions is not None:
            out["decisions"] = dict(self.decisions)
        return out


_SEED_FIELDS = ("row", "seed", "fingerprint", "eval", "finished", "machine", "provenance", "reference", "config",
                "overrides", "converged", "iterations", "best_step", "train_seconds", "compile_seconds",
                "wall_seconds_this_call", "curve", "jumps_off", "jumps_off_provenance", "jumps_off_with",
                "jumps_off_retrained", "updated")


@dataclasses.dataclass(frozen=True)
class SeedRecord:
    """One finished (row, seed): a reference agent's evaluation, or a trained seed's run to
    convergence and its best checkpoint's evaluation (see the module docstring)."""

    row: str
    seed: int
    fingerprint: str
    eval: dict[str, SplitResult]
    finished: str
    machine: dict = dataclasses.field(default_factory=dict)
    provenance: Provenance = Provenance()
    reference: str | None = None
    config: str | None = None
    overrides: tuple[str, ...] = ()
    converged: bool | None = None
    iterations: int | None = None
    best_step: int | None = None
    train_seconds: float | None = None
    compile_seconds: tuple[float, ...] = ()
    wall_seconds_this_call: float | None = None
    curve: tuple[dict, ...] = ()
    jumps_off: dict[str, SplitResult] | None = None
    jumps_off_provenance: Provenance | None = None
    jumps_off_with: dict[str, SplitResult] | None = None  # a retrained seed's checkpoint with its jumps
    jumps_off_retrained: dict | None = None  # that retrained run: run, best_step, iterations, converged
    updated: str | None = None
    extra: dict = dataclasses.field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"{self.row}/seed{self.seed}"

    @property
    def trained(self) -> bool:
        return self.reference is None

    @property
    def stamp(self) -> str:
        """When the record last changed (a diagnostic added later sets `updated`)."""
        return self.updated or self.finished

    def replace(self, **changes) -> "SeedRecord":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, data: dict) -> "SeedRecord":
        machine = dict(data.get("machine", {}))

        def splits(value):
            return None if value is None else {s: SplitResult.from_dict(v) for s, v in value.items()}

        return cls(
            row=data["row"], seed=int(data["seed"]), fingerprint=data.get("fingerprint", ""),
            eval=splits(data.get("eval", {})), finished=data.get("finished", ""), machine=machine,
            provenance=Provenance.from_dict(data.get("provenance"), machine), reference=data.get("reference"),
            config=data.get("config"), overrides=tuple(data.get("overrides", ())), converged=data.get("converged"),
            iterations=data.get("iterations"), best_step=data.get("best_step"),
            train_seconds=data.get("train_seconds"), compile_seconds=tuple(data.get("compile_seconds", ())),
            wall_seconds_this_call=data.get("wall_seconds_this_call"), curve=tuple(data.get("curve", ())),
            jumps_off=splits(data.get("jumps_off")),
            jumps_off_provenance=(None if data.get("jumps_off_provenance") is None
                                  else Provenance.from_dict(data["jumps_off_provenance"], machine)),
            jumps_off_with=splits(data.get("jumps_off_with")),
            jumps_off_retrained=(None if data.get("jumps_off_retrained") is None
                                 else dict(data["jumps_off_retrained"])),
            updated=data.get("updated"), extra={k: v for k, v in data.items() if k not in _SEED_FIELDS})

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"row": self.row, "seed": self.seed, "fingerprint": self.fingerprint,
                               "eval": {s: v.to_dict() for s, v in self.eval.items()}, "finished": self.finished,
                               "machine": dict(self.machine), "provenance": self.provenance.to_dict()}
        if self.reference is not None:
            out["reference"] = self.reference
        else:
            out.update(config=self.config, overrides=list(self.overrides), converged=self.converged,
                       iterations=self.iterations, best_step=self.best_step, train_seconds=self.train_seconds,
                       compile_seconds=list(self.compile_seconds), wall_seconds_this_call=self.wall_seconds_this_call,
                       curve=[dict(p) for p in self.curve])
        if self.jumps_off is not None:
            out["jumps_off"] = {s: v.to_dict() for s, v in self.jumps_off.items()}
        if self.jumps_off_provenance is not None:
            out["jumps_off_provenance"] = self.jumps_off_provenance.to_dict()
        if self.jumps_off_with is not None:
            out["jumps_off_with"] = {s: v.to_dict() for s, v in self.jumps_off_with.items()}
        if self.jumps_off_retrained is not None:
            out["jumps_off_retrained"] = dict(self.jumps_off_retrained)
        if self.updated is not None:
            out["updated"] = self.updated
        out.update(self.extra)
        return out


@dataclasses.dataclass(frozen=True)
class RowStepTime:
    median_s: float
    min_s: float
    max_s: float
    ratio: float  # median over the reference's median in the same rounds


@dataclasses.dataclass(frozen=True)
class StepTimes:
    """Train-step times of a table's rows measured in one process, each row alternating with
    the reference row (`runner.measure_step_times`)."""

    rows: dict[str, RowStepTime]
    reference: str | None
    measured: str
    machine: dict
    steps_per_round: int | None = None
    rounds: int | None = None
    load_average: tuple[float, ...] = ()
    provenance: Provenance = Provenance()

    def seconds(self, row: str) -> float | None:
        """A row's step in the reference's seconds (its ratio times the reference's median: the
        load drifts between pairs, a ratio much less); its own median in records made before
        the pairing."""
        if row not in self.rows:
            return None
        if self.reference and self.reference in self.rows:
            return self.rows[row].ratio * self.rows[self.reference].median_s
        return self.rows[row].median_s

    @classmethod
    def from_dict(cls, data: dict) -> "StepTimes":
        rows = {name: RowStepTime(median_s=v["median_s"], min_s=v.get("min_s", v["median_s"]),
                                  max_s=v.get("max_s", v["median_s"]), ratio=v.get("ratio", float("nan")))
                for name, v in data["rows"].items()}
        machine = dict(data.get("machine", {}))
        return cls(rows=rows, reference=data.get("reference"), measured=data.get("measured", ""), machine=machine,
                   steps_per_round=data.get("steps_per_round"), rounds=data.get("rounds"),
                   load_average=tuple(data.get("load_average", ())),
                   provenance=Provenance.from_dict(data.get("provenance"), machine))

    def to_dict(self) -> dict:
        return {"rows": {n: dataclasses.asdict(v) for n, v in self.rows.items()}, "reference": self.reference,
                "measured": self.measured, "machine": dict(self.machine), "steps_per_round": self.steps_per_round,
                "rounds": self.rounds, "load_average": list(self.load_average),
                "provenance": self.provenance.to_dict()}


@dataclasses.dataclass
class TableFile:
    """The content of a table's `results.json`."""

    table: str
    seeds: dict[str, SeedRecord] = dataclasses.field(default_factory=dict)
    superseded: dict[str, SeedRecord] = dataclasses.field(default_factory=dict)
    step_times: StepTimes | None = None
    summary: dict | None = None
    version: int = SCHEMA_VERSION
    extra: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def from_dict(cls, data: dict, source: str = "records") -> "TableFile":
        version = data.get("version", 1)
        if not isinstance(version, int) or version > SCHEMA_VERSION:
            raise ValueError(f"{source}: schema version {version!r}; this code reads up to {SCHEMA_VERSION}")
        try:
            return cls(
                table=data["table"],
                seeds={k: SeedRecord.from_dict(v) for k, v in data.get("seeds", {}).items()},
                superseded={k: SeedRecord.from_dict(v) for k, v in data.get("superseded", {}).items()},
                step_times=StepTimes.from_dict(data["step_seconds"]) if data.get("step_seconds") else None,
                summary=data.get("summary"), version=version,
                extra={k: v for k, v in data.items()
                       if k not in ("table", "version", "seeds", "superseded", "step_seconds", "summary")})
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{source}: not a table's records ({type(err).__name__}: {err})") from None

    @classmethod
    def load(cls, path: str | pathlib.Path) -> "TableFile":
        path = pathlib.Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: malformed JSON: {err}") from None
        return cls.from_dict(data, str(path))

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"table": self.table, "version": SCHEMA_VERSION,
                               "seeds": {k: v.to_dict() for k, v in sorted(self.seeds.items())}}
        if self.superseded:
            out["superseded"] = {k: v.to_dict() for k, v in sorted(self.superseded.items())}
        if self.step_times is not None:
            out["step_seconds"] = self.step_times.to_dict()
        if self.summary is not None:
            out["summary"] = self.summary
        out.update(self.extra)
        return out

    def to_json(self) -> str:
        return json.dumps(_finite(self.to_dict()), indent=1, sort_keys=True, allow_nan=False) + "\n"
