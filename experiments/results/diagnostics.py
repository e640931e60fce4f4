"""Diagnostics with records of their own: numbers the documents quote that no trained table holds.

    python -m experiments.results.diagnostics reference_agents   # stop / random / blind / shortest
    python -m experiments.results.diagnostics teacher            # each preset's supervision as actions

Each writes `docs/results/diagnostics/<name>.json` (the rows, the command, `egp_jax.provenance`)
and `<name>.md` (its table, generated from the JSON; `--report` rebuilds every `.md` from the
committed JSON without computing anything). Data: the real R2R folder (`../shared/data`), the
embedded benchmark (`data/synth`, generated if missing) and R4R built from real R2R (`data/r4r`,
its val splits built if missing; val_unseen's first 2,000 instructions, as the R4R table).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import tempfile
from typing import Callable

from egp_jax import config as config_lib
from egp_jax import fileio, presets, xla_setup
from egp_jax.env.dataset import load_dataset
from egp_jax.evaluation import evaluate
from egp_jax.training import state as state_lib
from experiments.results.schema import Provenance
from experiments.results.tables import METRICS, SHARED_DATA

__all__ = ["DIAGNOSTICS", "Diagnostic", "main", "render"]

RECORD_DIR = pathlib.Path("docs/results/diagnostics")
R4R_DIR = pathlib.Path("data/r4r")
R4R_MAX_UNSEEN = 2000
SPLITS = ("val_seen", "val_unseen")
COLUMNS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS")


@dataclasses.dataclass(frozen=True)
class Diagnostic:
    name: str
    title: str
    note: str
    compute: Callable[[], list[dict]]


def _datasets() -> list[dict]:
    """(label, data dir, connectivity dir, dataset prefix, episodes cap) of the three data sets."""
    return [
        {"data": "real R2R", "data_dir": str(SHARED_DATA), "connectivity": None, "dataset": "R2R", "max": None},
        {"data": "embedded benchmark", "data_dir": "data/synth", "connectivity": None, "dataset": "R2R", "max": None},
        {"data": "R4R (from real R2R)", "data_dir": str(R4R_DIR), "connectivity": str(SHARED_DATA / "connectivity"),
         "dataset": "R4R", "max": R4R_MAX_UNSEEN},
    ]


def _prepare_data() -> None:
    if not pathlib.Path("data/synth").exists():
        from egp_jax.env import synth

        synth.generate("data/synth", seed=0, size="default", progress=False)
    from egp_jax.env import r4r

    for split in SPLITS:
        out = R4R_DIR / "R4R" / f"R4R_{split}.json"
        if not out.is_file():
            r4r.r4r_cli(SHARED_DATA / "connectivity", SHARED_DATA / "R2R" / f"R2R_{split}.json", out)


def _metrics(summary: dict) -> dict[str, float]:
    return {key: float(summary[key]) for _, key, _ in METRICS if key in summary}


def reference_agents() -> list[dict]:
    """The reference agents on each data set's validation splits (`egp agent`): STOP at once, the
    R2R paper's random walk (a random heading, 5 hops as straight as possible), a blind walk
    straight ahead, and the shortest path to the goal."""
    _prepare_data()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for ds in _datasets():
            for kind in ("stop", "random", "blind", "shortest"):
                for split in SPLITS:
                    cap = ds["max"] if split == "val_unseen" else None
                    summary = evaluate.run_reference_agent(
                        kind, data_dir=ds["data_dir"], split=split, out=str(pathlib.Path(tmp) / "t.json"), seed=0,
                        dataset=ds["dataset"], connectivity_dir=ds["connectivity"], max_episodes=cap)
                    rows.append({"data": ds["data"], "agent": kind, "split": split,
                                 "episodes": int(summary["num_episodes"]), "metrics": _metrics(summary)})
                    print(f"{ds['data']} {kind} {split}: SR {100 * summary['success_rate']:.1f}", file=sys.stderr)
    return rows


TEACHER_PRESETS = (
    ("embedded benchmark", "synth", ()), ("embedded benchmark", "synth_local", ()),
    ("embedded benchmark", "synth_sup_shortest", ()),
    ("real R2R", "r2r_cpu", ()), ("real R2R", "r2r_cpu_local", ()),
    ("R4R (from real R2R)", "r4r_cpu", ()), ("R4R (from real R2R)", "r4r_cpu_local", ()),
)


def teacher() -> list[dict]:
    """Each preset's agent taking its supervision's target as every action (`egp teacher`): the
    ceiling of what imitating that supervision can teach, and how often the targets jump."""
    _prepare_data()
    rows = []
    for data, name, sets in TEACHER_PRESETS:
        cfg = config_lib.override(presets.get(name), list(sets))
        dataset = load_dataset(cfg.data, list(SPLITS))
        cfg = state_lib.effective_config(cfg, dataset)
        cap = R4R_MAX_UNSEEN if cfg.data.dataset == "R4R" else None
        for split in SPLITS:
            summary = evaluate.evaluate_teacher(cfg, dataset, [split], max_episodes=cap if split == "val_unseen" else None,
                                                progress=False)[split]
            rows.append({"data": data, "agent": name, "policy": cfg.agent.policy.value,
                         "supervision": cfg.rollout.supervision.value, "split": split,
                         "episodes": int(summary["num_episodes"]), "metrics": _metrics(summary),
                         "decisions": {k: float(v) for k, v in summary["decisions"].items()}})
            print(f"teacher {name} {split}: SR {100 * summary['success_rate']:.1f}", file=sys.stderr)
        from egp_jax import compiled

        compiled.release_compiled_programs()  # the next preset is another model
    return rows


DIAGNOSTICS = {
    "reference_agents": Diagnostic(
        "reference_agents", "Reference agents",
        "`egp agent --kind K --split S --data DIR` on each data set (R4R: `--dataset R4R`, val_unseen's first "
        f"{R4R_MAX_UNSEEN:,} instructions), scored by the jitted metrics (the offline scorer gives the same numbers "
        "from the written files). `random` is the R2R paper's random baseline: a random heading, then 5 hops as "
        "straight as possible; `blind` walks 5 hops straight ahead; `shortest` walks the shortest path to the goal "
        "(its nDTW is below 100 where the reference is one of several shortest paths).", reference_agents),
    "teacher": Diagnostic(
        "teacher", "The teacher: what each preset's supervision scores",
        "`egp teacher --config C`: the preset's agent with every action replaced by its supervision's target "
        "(`Mode.TEACHER`), with the preset's own action space, graph and route walking: what a perfect imitator of "
        "that supervision would score, the ceiling of what the supervision teaches. Fresh parameters (they matter "
        f"only where top-K drops neighbours). R4R: val_unseen's first {R4R_MAX_UNSEEN:,} instructions.", teacher),
}


def _fmt(key: str, value: float) -> str:
    scale = {k: s for _, k, s in METRICS}[key]
    return f"{value * scale:.2f}" if scale == 1.0 else f"{value * scale:.1f}"


def render(record: dict) -> str:
    """The markdown table of a diagnostic's record."""
    diag = DIAGNOSTICS[record["name"]]
    prov = record["provenance"]
    keys = {c: k for c, k, _ in METRICS}
    teacher_cols = record["name"] == "teacher"
    head = "| data | agent | split | episodes | " + " | ".join(COLUMNS) + " |"
    if teacher_cols:
        head = ("| data | preset | policy, supervision | split | episodes | " + " | ".join(COLUMNS)
                + " | decisions | jumps / moves | backtracks / moves |")
    lines = [f"# {diag.title}", "", diag.note, "",
             f"Command: `{record['command']}`. Made {prov.get('time')} at commit {prov.get('commit')} on "
             f"{prov.get('machine', {}).get('cpu')}; generated from `{record['name']}.json`.", "",
             head, "|" + "---|" * (head.count("|") - 1)]
    for row in record["rows"]:
        cells = [_fmt(keys[c], row["metrics"][keys[c]]) if keys[c] in row["metrics"] else "-" for c in COLUMNS]
        if teacher_cols:
            d = row["decisions"]
            lines.append(f"| {row['data']} | `{row['agent']}` | {row['policy']}, {row['supervision']} | {row['split']} | "
                         f"{row['episodes']} | " + " | ".join(cells)
                         + f" | {d['decisions_per_episode']:.2f} | {100 * d['jump_share_of_moves']:.1f} | "
                         f"{100 * d['backtrack_share_of_moves']:.1f} |")
        else:
            lines.append(f"| {row['data']} | {row['agent']} | {row['split']} | {row['episodes']} | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.results.diagnostics", description=__doc__.split("\n")[0])
    parser.add_argument("name", nargs="?", choices=sorted(DIAGNOSTICS))
    parser.add_argument("--report", action="store_true", help="compute nothing; rebuild every .md from its .json")
    parser.add_argument("--out", type=pathlib.Path, default=RECORD_DIR)
    args = parser.parse_args(argv)
    if args.name is None and not args.report:
        parser.error("name a diagnostic, or pass --report")
    if args.name is not None and not args.report:
        xla_setup.single_threaded_eigen()
        xla_setup.enable_default_compilation_cache()
        rows = DIAGNOSTICS[args.name].compute()
        record = {"name": args.name, "command": f"python -m experiments.results.diagnostics {args.name}",
                  "provenance": Provenance.now().to_dict(), "rows": rows}
        args.out.mkdir(parents=True, exist_ok=True)
        fileio.atomic_write_text(args.out / f"{args.name}.json", json.dumps(record, indent=1, sort_keys=True) + "\n")
    for path in sorted(args.out.glob("*.json")) if args.out.is_dir() else []:
        fileio.atomic_write_text(path.with_suffix(".md"), render(json.loads(path.read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
