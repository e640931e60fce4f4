"""The report of a table: means and spreads over seeds, the differences judged by them,
`table.md` and the pictures."""
from __future__ import annotations

import pathlib
from typing import Any, Callable

import numpy as np

from egp_jax.training import train
from experiments.results.records import Records, select_metric
from experiments.results.runner import CONVERGED_FRACTION, best_evaluation, last_quarter_mean
from experiments.results.tables import METRICS, Table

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
    step_ref = records.data.get("step_seconds", {}).get("reference")  # absent in records before the pairing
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
            rows_out[row.name]["last_quarter"] = {
                key: _stats([last_quarter_mean(r["curve"], table.score_split, key) for r in seeds])
                for _, key, _ in METRICS}
            rows_out[row.name]["evaluations"] = [len(r["curve"]) for r in seeds]
            decisions = {split: {k: _stats([r["eval"][split]["decisions"][k] for r in seeds])
                                 for k in seeds[0]["eval"][split]["decisions"]} for split in table.splits}
            rows_out[row.name]["decisions"] = decisions
            if row.name in step_s:
                # Paired measurements: the row's ratio to the reference, in the reference's
                # median seconds (the load drifts between pairs; a ratio does not).
                v = step_s[row.name]
                rows_out[row.name]["step_seconds"] = (v["ratio"] * step_s[step_ref]["median_s"] if step_ref
                                                      else v["median_s"])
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


def difference(a: tuple[float, float], b: tuple[float, float], scale: float, num_seeds: int) -> str:
    """`a` − `b` (each a (mean, sd) over seeds, in units `scale` converts), called a difference
    only beyond twice the larger sd; with one seed there is no spread to judge by."""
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
    compared = [(c, k, s) for c, k, s in METRICS if c in table.compared]  # what the judged sections show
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
                for c, k, s in compared:
                    n = min(len(rows[row.name]["seeds"]), len(rows[base]["seeds"]))
                    d = difference(rows[row.name]["at_convergence"][split][k], rows[base]["at_convergence"][split][k], s, n)
                    line = f"- {row.label} − `{base}`, {split} {c}, at convergence: {d}"
                    if eq is not None and row.name in eq["rows"] and base in eq["rows"]:
                        d2 = difference(eq["rows"][row.name]["metrics"][split][k], eq["rows"][base]["metrics"][split][k], s, n)
                        line += f"; at equal time: {d2}"
                    lines.append(line)
        lines.append("")
    plateau_rows = [r for r in table.rows if "last_quarter" in rows[r.name]]
    if plateau_rows:
        base_q = rows.get(base, {}).get("last_quarter")
        lines.extend([f"## Without the best-checkpoint pick ({table.score_split}, each seed's mean over the "
                      f"evaluations after the first {CONVERGED_FRACTION:.0%} of its run)", "",
                      "The best of a run's evaluations on the split that picks it overstates the run, and the more "
                      "evaluations a run had, the more; the mean over the converged plateau picks nothing.", "",
                      "| agent | " + " | ".join(c for c, _, _ in compared) + " | evaluations per seed |"
                      + (" " + " | ".join(f"{c} − `{base}`" for c, _, _ in compared) + " |" if base_q else ""),
                      "|---|" + "---|" * len(compared) + "---|" + ("---|" * len(compared) if base_q else "")])
        for r in plateau_rows:
            q = rows[r.name]["last_quarter"]
            cells = [_fmt(q[k][0] * s, q[k][1] * s) for _, k, s in compared]
            line = f"| {r.label} | " + " | ".join(cells) + f" | {rows[r.name]['evaluations']} |"
            if base_q:
                n = min(len(rows[r.name]["seeds"]), len(rows[base]["seeds"]))
                line += " " + " | ".join("" if r.name == base else difference(q[k], base_q[k], s, n)
                                         for _, k, s in compared) + " |"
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
        judged = [(c, k, s) for c, k, s in METRICS if k in ("success_rate", select_metric(table))]
        lines.extend(["## Diagnostic: the trained EGP agent with its jumps disabled at test time", "",
                      "The same best checkpoints, evaluated again with `rollout.max_jump_hops=1` (the actions cut "
                      "to the frontier nodes one hop away and STOP; no jump and no return to an earlier frontier).", "",
                      "| agent | split | " + " | ".join(f"{c} with jumps | {c} jumps off" for c, _, _ in compared) + " | "
                      + " | ".join(f"{c}: off − with" for c, _, _ in judged) + " | seeds |",
                      "|---|---|" + "---|---|" * len(compared) + "---|" * len(judged) + "---|"])
        for r in off_rows:
            d = rows[r.name]["jumps_off"]
            for split in table.splits:
                w, o = d["with"][split], d["without"][split]
                cells = [f"{_fmt(w[k][0] * s, w[k][1] * s)} | {_fmt(o[k][0] * s, o[k][1] * s)}" for _, k, s in compared]
                diffs = [difference(o[k], w[k], s, len(d["seeds"])) for _, k, s in judged]
                lines.append(f"| {r.label} | {split} | " + " | ".join(cells) + " | " + " | ".join(diffs)
                             + f" | {len(d['seeds'])} |")
        lines.append("")
    step_s = records.data.get("step_seconds")
    if step_s:
        ref = step_s.get("reference")
        if ref:  # each row alternated with the reference in one process
            per = ", ".join(f"{n} {v['median_s']:.3f} s ({v['ratio']:.2f}x)" for n, v in step_s["rows"].items())
            how = f"each row alternated with `{ref}` in one process, its ratio to `{ref}` in those rounds in brackets"
        else:  # records measured before the pairing: every row alternated together
            per = ", ".join(f"{n} {v['median_s']:.3f} s" for n, v in step_s["rows"].items())
            how = "side by side"
        lines.append(f"Step times (median, {how}, {step_s['measured']}, {step_s['machine']['cpu']}, "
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
    """Bars of SR and SPL per row and split at convergence, every seed a point (a PNG written
    atomically, drawn without pyplot: `viz.new_figure`, `viz.save_png`)."""
    from egp_jax import viz  # matplotlib is imported only to draw

    fig = viz.new_figure((4.2 * len(table.splits), 3.6))
    axes = fig.subplots(1, len(table.splits), squeeze=False)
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
    return viz.save_png(fig, out_path, dpi=100)


def plot_curves(table: Table, records: Records, summary: dict, out_path: pathlib.Path) -> pathlib.Path:
    """Score-split selection metric (`select_metric`) of every trained seed against iterations
    and against training time (a PNG written atomically, drawn without pyplot)."""
    from egp_jax import viz  # matplotlib is imported only to draw

    metric = select_metric(table)
    fig = viz.new_figure((10, 3.8))
    ax_it, ax_t = fig.subplots(1, 2)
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
    return viz.save_png(fig, out_path, dpi=100)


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
