"""Diagnostics with records of their own: numbers the documents quote that no trained table holds.

    python -m experiments.results.diagnostics reference_agents   # stop / random / blind / shortest
    python -m experiments.results.diagnostics teacher            # each preset's supervision as actions
    python -m experiments.results.diagnostics planning_demand    # what the data asks of a planner
    python -m experiments.results.diagnostics make_train         # `make train` in a fresh clone, timed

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

import numpy as np

from egp_jax import fileio, presets, xla_setup
from egp_jax.env.dataset import load_dataset
from egp_jax.evaluation import evaluate
from egp_jax.training import run_evaluation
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
    render_rows: Callable[[list[dict]], list[str]] | None = None  # default: the metrics table


def _datasets() -> list[dict]:
    """(label, data dir, connectivity dir, dataset prefix, episodes cap) of the three data sets."""
    return [
        {"data": "real R2R", "data_dir": str(SHARED_DATA), "connectivity": None, "dataset": "R2R", "max": None},
        {"data": "embedded benchmark", "data_dir": "data/synth", "connectivity": None, "dataset": "R2R", "max": None},
        {"data": "R4R (from real R2R)", "data_dir": str(R4R_DIR), "connectivity": str(SHARED_DATA / "connectivity"),
         "dataset": "R4R", "max": R4R_MAX_UNSEEN, "vocab": str(SHARED_DATA / "vocab" / "train_vocab.txt")},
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
                        dataset=ds["dataset"], connectivity_dir=ds["connectivity"], max_episodes=cap,
                        vocab=ds.get("vocab"))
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
        cfg = presets.resolve(name, sets)
        dataset = load_dataset(cfg.data, list(SPLITS))
        cfg = state_lib.effective_config(cfg, dataset)
        cap = R4R_MAX_UNSEEN if cfg.data.dataset == "R4R" else None
        for split in SPLITS:
            summary = run_evaluation.evaluate_teacher(cfg, dataset, [split], max_episodes=cap if split == "val_unseen" else None,
                                                progress=False)[split]
            rows.append({"data": data, "agent": name, "policy": cfg.agent.policy.value,
                         "supervision": cfg.rollout.supervision.value, "split": split,
                         "episodes": int(summary["num_episodes"]), "metrics": _metrics(summary),
                         "decisions": {k: None if v is None else float(v) for k, v in summary["decisions"].items()}})
            print(f"teacher {name} {split}: SR {100 * summary['success_rate']:.1f}", file=sys.stderr)
        from egp_jax import compiled

        compiled.release_compiled_programs()  # the next preset is another model
    return rows


def _bfs_hops(num: int, adjacency: list[list[int]], source: int) -> np.ndarray:
    hops = np.full(num, -1, np.int64)
    hops[source], frontier = 0, [source]
    while frontier:
        nxt = []
        for u in frontier:
            for v in adjacency[u]:
                if hops[v] < 0:
                    hops[v] = hops[u] + 1
                    nxt.append(v)
        frontier = nxt
    return hops


def planning_demand() -> list[dict]:
    """What each data set's val_unseen episodes ask of a planner, from the graphs and the
    reference paths alone (no model): how big the buildings and the agent's frontier are, how
    many neighbours continue a shortest path to the goal, how often one wrong step leaves the
    reference's next node out of the agent's neighbours (the local agent must step back; EGP may
    jump to it), and how long paths and instructions are."""
    from egp_jax.env.episodes import load_r2r_entries, split_path
    from egp_jax.env.tokenizer import tokenize
    from egp_jax.env.world import all_pairs_shortest_paths, connectivity_path, read_connectivity

    _prepare_data()
    rows = []
    for label, data_dir in (("embedded benchmark", "data/synth"), ("real R2R", str(SHARED_DATA))):
        entries = load_r2r_entries(split_path(data_dir, "val_unseen"))
        scans = sorted({e["scan"] for e in entries})
        graphs, dist, index, adjacency = {}, {}, {}, {}
        for scan in scans:
            g = read_connectivity(connectivity_path(pathlib.Path(data_dir) / "connectivity", scan))
            graphs[scan] = g
            lengths = np.linalg.norm(g.positions[g.edges[:, 0]] - g.positions[g.edges[:, 1]], axis=1)
            dist[scan] = all_pairs_shortest_paths(g.num_viewpoints, g.edges, lengths)
            index[scan] = {vp: i for i, vp in enumerate(g.viewpoint_ids)}
            adj = [[] for _ in range(g.num_viewpoints)]
            for a, b in g.edges:
                adj[a].append(int(b))
                adj[b].append(int(a))
            adjacency[scan] = adj
        sizes = [graphs[s].num_viewpoints for s in scans]
        degrees = [len(n) for s in scans for n in adjacency[s]]
        hops, metres, on_route, branching, frontier_end, deviations, leaves = [], [], [], [], [], 0, 0
        for e in entries:
            scan, path = e["scan"], [index[e["scan"]][vp] for vp in e["path"]]
            adj, d = adjacency[scan], dist[scan]
            goal = path[-1]
            hops.append(len(path) - 1)
            metres.append(sum(d[a, b] for a, b in zip(path, path[1:])))
            seen, visited = set(), set()
            for t, node in enumerate(path[:-1]):
                visited.add(node)
                seen |= set(adj[node])
                branching.append(len(adj[node]))
                on_route.append(sum(1 for n in adj[node] if abs(d[node, n] + d[n, goal] - d[node, goal]) < 1e-6))
                reference_next = path[t + 1]
                hop_from = {}
                for wrong in adj[node]:
                    if wrong == reference_next:
                        continue
                    deviations += 1
                    if wrong not in hop_from:
                        hop_from[wrong] = _bfs_hops(len(adj), adj, wrong)[reference_next]
                    leaves += int(hop_from[wrong] > 1)
            visited.add(goal)
            seen |= set(adj[goal])
            frontier_end.append(len(seen - visited))
        instructions = [tokenize(text) for e in entries for text in e["instructions"]]
        rows.append({
            "data": label, "scans": len(scans), "episodes": len(entries),
            "viewpoints_per_scan": float(np.mean(sizes)), "max_viewpoints": int(np.max(sizes)),
            "degree_mean": float(np.mean(degrees)), "degree_max": int(np.max(degrees)),
            "path_hops": float(np.mean(hops)), "path_m": float(np.mean(metres)),
            "branching_on_path": float(np.mean(branching)),
            "shortest_continuations": float(np.mean(on_route)),
            "frontier_at_goal": float(np.mean(frontier_end)),
            "deviation_leaves_neighbours": leaves / max(deviations, 1),
            "instruction_tokens": float(np.mean([len(t) for t in instructions])),
            "distinct_words_per_instruction": float(np.mean([len(set(t)) for t in instructions])),
            "vocabulary_val_unseen": len({w for t in instructions for w in t}),
        })
        print(f"planning demand: {label} done", file=sys.stderr)
    return rows


def make_train() -> list[dict]:
    """`make train` in a fresh clone of this checkout's HEAD, timed as a whole (the virtual
    environment, the embedded benchmark's generation, 800 training iterations, the final
    evaluation), with its phases read from the run's log. Run it on an otherwise idle machine."""
    import subprocess
    import time

    repo = pathlib.Path(__file__).resolve().parents[2]
    with tempfile.TemporaryDirectory() as tmp:
        clone = pathlib.Path(tmp) / "clone"
        subprocess.run(["git", "clone", "-q", str(repo), str(clone)], check=True)
        # The clone reads the real data at the same relative path as the checkout it came from.
        shared = repo.parent / "shared"
        if shared.exists():
            (pathlib.Path(tmp) / "shared").symlink_to(shared)
        env = {k: v for k, v in __import__("os").environ.items() if not k.startswith(("EGP_", "XLA_", "JAX_"))}
        env["EGP_COMPILATION_CACHE"] = str(pathlib.Path(tmp) / "xla")  # cold: nothing compiled before
        seconds = {}
        for target in ("setup", "train"):  # `make train` runs `make setup` first: timed apart, then the rest
            start = time.perf_counter()
            done = subprocess.run(["make", target], cwd=clone, env=env, capture_output=True, text=True)
            seconds[target] = time.perf_counter() - start
            if done.returncode != 0:
                raise RuntimeError(f"make {target} failed ({done.returncode}): {done.stderr[-2000:]}")
        events = [json.loads(line) for line in (clone / "runs" / "synth" / "metrics.jsonl").read_text().splitlines()]
        last_eval = [e for e in events if e["event"] == "eval"][-1]
        return [{"wall_s": seconds["setup"] + seconds["train"], "setup_s": seconds["setup"],
                 "train_s": seconds["train"], "iterations": last_eval["step"],
                 "train_loop_s": [e for e in events if e["event"] == "train"][-1]["elapsed_s"],
                 "compile_s": sum(e["compile_s"] for e in events if e["event"] == "compile"),
                 "val_unseen_sr": last_eval["eval"]["val_unseen"]["success_rate"],
                 "val_unseen_spl": last_eval["eval"]["val_unseen"]["spl"]}]


def _render_make_train(rows: list[dict]) -> list[str]:
    r = rows[0]
    return ["| measure | value |", "|---|---|",
            f"| `make train` in a fresh clone, wall time (venv, data, training, evaluation) | {r['wall_s'] / 60:.1f} min |",
            f"| of it, `make setup` (the virtual environment) | {r['setup_s'] / 60:.1f} min |",
            f"| of it, the training loop (from the first step to the last log window) | {r['train_loop_s'] / 60:.1f} min |",
            f"| of it, compiling the train step | {r['compile_s']:.0f} s |",
            f"| iterations | {r['iterations']} |",
            f"| val_unseen SR / SPL at the last evaluation | {100 * r['val_unseen_sr']:.1f} / {100 * r['val_unseen_spl']:.1f} |"]


PLANNING_ROWS = (
    ("scans (val_unseen)", "scans", "{:d}"), ("episodes (paths)", "episodes", "{:d}"),
    ("viewpoints per scan, mean / max", ("viewpoints_per_scan", "max_viewpoints"), "{:.1f} / {:d}"),
    ("degree, mean / max", ("degree_mean", "degree_max"), "{:.2f} / {:d}"),
    ("reference path, hops", "path_hops", "{:.2f}"), ("reference path, metres", "path_m", "{:.2f}"),
    ("neighbours at a reference node", "branching_on_path", "{:.2f}"),
    ("of them on a shortest path to the goal", "shortest_continuations", "{:.2f}"),
    ("frontier nodes when the reference ends", "frontier_at_goal", "{:.2f}"),
    ("one wrong step leaves the reference's next node out of the agent's neighbours",
     "deviation_leaves_neighbours", "{:.1%}"),
    ("instruction tokens", "instruction_tokens", "{:.1f}"),
    ("distinct words per instruction", "distinct_words_per_instruction", "{:.1f}"),
    ("vocabulary of the split's instructions", "vocabulary_val_unseen", "{:d}"),
)


def _render_planning(rows: list[dict]) -> list[str]:
    lines = ["| measure | " + " | ".join(r["data"] for r in rows) + " |", "|---|" + "---|" * len(rows)]
    for label, keys, fmt in PLANNING_ROWS:
        keys = keys if isinstance(keys, tuple) else (keys,)
        cells = [fmt.format(*[r[k] for k in keys]) for r in rows]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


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
    "planning_demand": Diagnostic(
        "planning_demand", "What the data asks of a planner: the embedded benchmark against real R2R",
        "From the graphs and the val_unseen reference paths alone, no model. Along each reference path: the "
        "neighbours of each node, how many of them continue a shortest path to the goal, and, for every wrong "
        "neighbour, whether the reference's next node is still a neighbour of it (if not, a local agent must step "
        "back; EGP can jump there, since it was seen). The frontier: nodes seen and not visited once the reference "
        "has been walked.", planning_demand, _render_planning),
    "make_train": Diagnostic(
        "make_train", "`make train` in a fresh clone",
        "A fresh `git clone` of the commit below, then `make train` timed as one process tree: the virtual "
        "environment from requirements.txt, the embedded benchmark's generation, the `synth` preset's training "
        "and its final evaluation, with a cold compilation cache, on an otherwise idle machine.", make_train,
        _render_make_train),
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
             f"{prov.get('machine', {}).get('cpu')}; generated from `{record['name']}.json`.", ""]
    if diag.render_rows is not None:
        return "\n".join(lines + diag.render_rows(record["rows"])) + "\n"
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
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
