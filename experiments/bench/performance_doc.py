"""docs/performance.md, generated from the latest committed benchmark results (not jittable).

The benchmark's files live in `docs/bench/` (`make bench` writes `runs/bench/results.json`; a run
worth keeping is copied there with its date in the name). This module picks the latest *full*
run among them (every section `report.targets` needs: matmul, rollout, train, scaling; the
latest by `machine.date`), and writes a page with the file it read, the code that made it
(`provenance`, where the file has one; older files say "unknown"), the machine, the targets
(`experiments.bench.report.targets`, today's definitions applied to the file's numbers), the key
numbers, the scaling plot of the same run, the summary `make bench` prints
(`report.format_table`), and a list of the other committed files (partial runs). Nothing is
measured here and no number is typed in: every figure is read from the file.

Run: python -m experiments.bench.performance_doc [--bench docs/bench] [--out docs/performance.md] [--check]
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
from typing import Any

from experiments.bench import report

__all__ = ["is_full_run", "latest_full_run", "main", "render"]

REPO = pathlib.Path(__file__).resolve().parents[2]
BENCH_DIR = REPO / "docs" / "bench"
OUT = REPO / "docs" / "performance.md"
UNKNOWN = "unknown"
FULL_SECTIONS = ("matmul", "rollout", "train", "scaling")


def _load(path: pathlib.Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def is_full_run(results: dict[str, Any]) -> bool:
    """Whether `results` holds every section the targets are computed from."""
    return all(results.get(k) for k in FULL_SECTIONS) and "iteration" in results["train"]


def _date(results: dict[str, Any]) -> str:
    return str(results.get("machine", {}).get("date", "") or (results.get("provenance") or {}).get("time") or "")


def latest_full_run(bench_dir: pathlib.Path) -> tuple[pathlib.Path, dict[str, Any]]:
    """The full run with the latest `machine.date` in `bench_dir` (ties: the later file name).

    Raises:
      FileNotFoundError: no full run there.
    """
    runs = [(p, r) for p in sorted(bench_dir.glob("*.json")) if (r := _load(p)) is not None and is_full_run(r)]
    if not runs:
        raise FileNotFoundError(f"no full benchmark run (sections {', '.join(FULL_SECTIONS)}) in {bench_dir}")
    return max(runs, key=lambda pr: (_date(pr[1]), pr[0].name))


def _rel(path: pathlib.Path) -> str:
    try:
        return path.resolve().relative_to(REPO).as_posix()
    except ValueError:
        return path.as_posix()


def _fmt(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, float):
        return f"{value:.3g}"
    if isinstance(value, list):
        return ", ".join(_fmt(v) for v in value)
    if isinstance(value, dict):
        return ", ".join(f"{k} {_fmt(v)}" for k, v in value.items())
    return str(value)


def _provenance_lines(results: dict[str, Any]) -> list[str]:
    prov = results.get("provenance")
    if not prov:
        return [f"- code: commit {UNKNOWN} (the file was written before benchmark files recorded their commit)"]
    dirty = prov.get("dirty")
    state = {True: "with uncommitted changes to tracked files", False: "a clean tree"}.get(dirty, "tree state unknown")
    lines = [f"- code: commit `{prov.get('commit', UNKNOWN)}`, {state}"]
    versions = prov.get("versions") or {}
    if versions:
        lines.append("- libraries: " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items())))
    return lines


def _machine_lines(results: dict[str, Any]) -> list[str]:
    m = results.get("machine", {})
    flags = ", ".join(m.get("cpu_flags", [])) or "not recorded"
    return [
        f"- CPU: {m.get('cpu', UNKNOWN)}, {m.get('cores', UNKNOWN)} cores (matmul-relevant flags: {flags})",
        f"- jax {m.get('jax', UNKNOWN)} on {m.get('backend', UNKNOWN)}, Python {m.get('python', UNKNOWN)}, "
        f"`XLA_FLAGS={m.get('xla_flags', '')}`",
        f"- started {m.get('date', UNKNOWN)}; load average (1, 5, 15 min) at start "
        f"{_fmt(m.get('load_start'))}, at end {_fmt(m.get('load_end'))}"
        + (f"; the run took {m['bench_wall_s'] / 60:.1f} min" if isinstance(m.get("bench_wall_s"), (int, float))
           else ""),
    ]


def _targets(results: dict[str, Any]) -> tuple[dict[str, Any], str]:
    try:
        return report.targets(results), "today's definitions in `experiments/bench/report.py`"
    except (KeyError, TypeError, ZeroDivisionError, IndexError):
        return results.get("targets", {}), "the definitions stored in the file"


def _key_numbers(results: dict[str, Any]) -> list[str]:
    mm, tr = results["matmul"], results["train"]
    st, it = tr["step"], tr["iteration"]
    rows = [
        ("f32 matmul 2048³ (the roofline reference)", f"{mm['flops_per_s'] / 1e9:.1f} GFLOP/s"),
        (f"`r2r` train step, batch {st['batch']}",
         f"{st['median_s']:.2f} s, {st['flops']['total'] / 1e9:.0f} GFLOP, {st['flops_per_s'] / 1e9:.1f} GFLOP/s "
         f"({100 * st['flops_per_s'] / mm['flops_per_s']:.1f}% of matmul), compile {st['compile']['total_s']:.1f} s"),
        (f"full training iteration, batch {it['batch']}",
         f"{it['median_s']:.2f} s, compile {it['compile']['total_s']:.1f} s"),
    ]
    for k in sorted(results["rollout"], key=int):
        r = results["rollout"][k]
        rows.append((f"greedy rollout, batch {k} ({r['episodes']} episodes), episodes/s",
                     f"streamed {r['jit_stream']['episodes_per_s']:.2f}, batch after batch "
                     f"{r['jit']['episodes_per_s']:.2f}, every slot scanned {r['jit_scan']['episodes_per_s']:.2f}, "
                     f"host loop {r['host']['episodes_per_s']:.2f}"))
    pr = results.get("presets")
    if pr:
        names = list(pr["rows"])
        rows.append(("train steps of " + " and ".join(f"`{n}`" for n in names) + " (alternated in one process)",
                     ", ".join(f"{pr['rows'][n]['median_s']:.3f} s" for n in names)
                     + f": {pr['egp_over_local']:.2f}x"))
    sc = results["scaling"]
    for mode in ("proxy", "full_graph"):
        pts = sc.get(mode) or []
        if len(pts) > 1:
            rows.append((f"{'proxy' if mode == 'proxy' else 'full-graph'} planner fwd+bwd, batch {sc['batch']}, "
                         f"N = {pts[0]['nodes']} → {pts[-1]['nodes']}",
                         f"{pts[0]['median_s'] * 1e3:.0f} → {pts[-1]['median_s'] * 1e3:.0f} ms "
                         f"({pts[-1]['median_s'] / pts[0]['median_s']:.2f}x)"))
    out = ["| measure | value |", "|---|---|"]
    out += [f"| {name} | {value} |" for name, value in rows]
    return out


def _plot_for(path: pathlib.Path) -> pathlib.Path | None:
    """The scaling plot written by the same run: `scaling_<stamp>.png` beside `<kind>_<stamp>.json`."""
    stamp = path.stem.rsplit("_", 1)[-1]
    plot = path.with_name(f"scaling_{stamp}.png")
    return plot if plot.exists() else None


def _others(bench_dir: pathlib.Path, chosen: pathlib.Path) -> list[str]:
    lines = []
    for path in sorted(bench_dir.glob("*.json")):
        if path == chosen:
            continue
        r = _load(path)
        if r is None:
            lines.append(f"| `{_rel(path)}` | unreadable | |")
            continue
        sections = [k for k in ("matmul", "rollout", "train", "breakdown", "scaling", "presets", "summary")
                    if r.get(k)]
        what = []
        if r.get("presets"):
            p = r["presets"]
            what.append(" / ".join(f"`{n}` {v['median_s']:.3f} s" for n, v in p["rows"].items())
                        + f" a train step: {p['egp_over_local']:.2f}x")
        if r.get("summary") and isinstance(r["summary"], dict):  # the remat A/B
            for batch, s in sorted(r["summary"].items()):
                ratio = s.get("ratio", {})
                what.append(f"remat at batch {batch}: step {_fmt(ratio.get('step_median_s'))}x, compiled temporaries "
                            f"{_fmt(ratio.get('temp_bytes'))}x, compile {_fmt(ratio.get('compile_s'))}x")
        if is_full_run(r):
            what.append(f"full run; iteration at batch {r['train']['iteration']['batch']} "
                        f"{r['train']['iteration']['median_s']:.2f} s")
        elif r.get("train") and r["train"].get("iteration"):
            it = r["train"]["iteration"]
            original = report.original_iteration_s(r.get("machine", {}).get("cpu"))
            against = (f", {original[1] / it['median_s']:.2f}x the original's {original[1]} s on this host class"
                       if original else ", the original not measured on this host class")
            what.append(f"iteration at batch {it['batch']} {it['median_s']:.2f} s{against}")
            if r.get("matmul") and r["train"].get("step", {}).get("flops_per_s"):
                st = r["train"]["step"]
                what.append(f"train step at batch {st['batch']} {st['median_s']:.2f} s, "
                            f"{100 * st['flops_per_s'] / r['matmul']['flops_per_s']:.0f}% of the matmul's FLOP/s "
                            f"({r['matmul']['flops_per_s'] / 1e9:.0f} GFLOP/s); compiled temporaries "
                            f"{st['memory']['temp'] / 2 ** 30:.2f} GiB")
        if r.get("verdict"):  # an A/B file (experiments/bench/iteration_ab.py)
            what.append(r["verdict"])
        elif r.get("scaling") and r["scaling"].get("proxy"):
            pts = r["scaling"]["proxy"]
            what.append(f"proxy planner N = {pts[0]['nodes']} → {pts[-1]['nodes']}: "
                        f"{pts[0]['median_s'] * 1e3:.0f} → {pts[-1]['median_s'] * 1e3:.0f} ms")
        prov = "commit `" + r["provenance"]["commit"][:12] + "`" if r.get("provenance") else f"commit {UNKNOWN}"
        lines.append(f"| `{_rel(path)}` | {_date(r) or UNKNOWN}, {prov} | {', '.join(sections)}: {'; '.join(what)} |")
    if not lines:
        return []
    return ["## The other committed files", "",
            "Partial runs and earlier full runs, each on its own machine and day; compare ratios within one "
            "file, not seconds across files.", "",
            "| file | date, code | what it holds |", "|---|---|---|", *lines, ""]


def render(path: pathlib.Path, results: dict[str, Any], bench_dir: pathlib.Path, out: pathlib.Path = OUT) -> str:
    """The page's text for the run `results` read from `path`, to be written at `out` (links are
    relative to it)."""
    targets, definitions = _targets(results)
    settings = results.get("settings", {})
    lines = [
        "# Performance",
        "",
        "<!-- Generated by `python -m experiments.bench.performance_doc`; edit that module, not this file. -->",
        "",
        f"Generated from `{_rel(path)}`, the latest full run of `make bench` among the committed files in "
        f"`{_rel(bench_dir)}/`. What each number means, how it is measured and the benchmark's history are in "
        "`experiments/bench/README.md`.",
        "",
        "## Where the numbers come from",
        "",
        *_provenance_lines(results),
        *_machine_lines(results),
        f"- settings: the `{settings.get('config', UNKNOWN)}` preset on the real R2R {settings.get('split', '')} "
        f"graphs with {settings.get('feature_size', '?')}-d synthetic features, untrained parameters",
        "",
        "Seconds depend on the machine and its load; ratios measured within one run much less.",
        "",
        "## Targets",
        "",
        f"Each target with the measured value (targets as {definitions}).",
        "",
        "| target | measured | holds |",
        "|---|---|---|",
    ]
    for name, t in targets.items():
        mark = "reported" if t.get("holds") is None else ("yes" if t["holds"] else "**no**")
        extra = (f" ({t['speedup_over_original']:.2f}x faster than the original's {t['original_s']} s)"
                 if "speedup_over_original" in t else "")
        lines.append(f"| {name} | {_fmt(t.get('value'))}{extra} | {mark} |")
    lines += [
        "",
        "The original PyTorch code's iteration was measured on two host classes (`experiments/bench/report.py`, "
        "`ORIGINAL_ITERATION_BY_HOST`: " + ", ".join(f"{s} s on {h}" for h, s in report.ORIGINAL_ITERATION_BY_HOST.items())
        + "); a ratio to it is given only on the host class it was measured on.",
        "",
        "## Key numbers",
        "",
        *_key_numbers(results),
        "",
    ]
    plot = _plot_for(path)
    if plot is not None:
        link = pathlib.Path(os.path.relpath(plot.resolve(), out.resolve().parent)).as_posix()
        lines += [f"![planner scaling, {_date(results)}]({link})", ""]
    try:
        summary = report.format_table(results)
    except (KeyError, TypeError, ValueError):
        summary = None
    if summary:
        lines += ["## The summary `make bench` prints", "", "```", summary, "```", ""]
    lines += _others(bench_dir, path)
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=pathlib.Path, default=BENCH_DIR, help="folder of committed results (*.json)")
    parser.add_argument("--out", type=pathlib.Path, default=OUT)
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if --out differs")
    args = parser.parse_args(argv)
    try:
        path, results = latest_full_run(args.bench)
    except FileNotFoundError as err:
        print(f"performance_doc: error: {err}", file=sys.stderr)
        return 2
    text = render(path, results, args.bench, args.out)
    if args.check:
        current = args.out.read_text() if args.out.exists() else None
        if current != text:
            print(f"{args.out} is not what `python -m experiments.bench.performance_doc` generates from "
                  f"{_rel(path)}", file=sys.stderr)
            return 1
        return 0
    from egp_jax import fileio  # the package import is heavy; only writing needs it

    fileio.atomic_write_text(args.out, text)
    print(f"wrote {_rel(args.out)} from {_rel(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
