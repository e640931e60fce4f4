"""The report of a table: means and spreads over seeds, the differences judged by them,
`table.md` and the pictures, built section by section from the typed records.

`summarize` turns a table's `Records` into means and standard deviations per row (the summary
that `results.json` keeps); `format_report` writes `table.md` from it, one function per section:

* at convergence: each seed's best checkpoint by the score split's `select_metric`;
* at equal training time: each row's best evaluation within the fastest-converging row's time;
* differences from the baseline, by the rule (`difference`);
* without the best-checkpoint pick: the mean over the last quarter's evaluations;
* picked on val_seen: the score split's metrics at the evaluation val_seen picks (no selection
  on the split that is reported);
* how the trained agents move; the jumps-off diagnostic; step times; where and with which code
  the rows were made (a row whose seeds come from different commits is marked).

A difference between two rows is called one only by the rule: beyond twice the larger of their
seeds' standard deviations, "difference"; otherwise "no measurable difference"; with one seed
"one seed: no spread to judge it by".
"""
from __future__ import annotations

import pathlib
from typing import Any, Callable, Iterable

import numpy as np

from egp_jax import fileio
from egp_jax.config import SELECT_METRICS
from experiments.results.records import Records, select_metric
from experiments.results.runner import CONVERGED_FRACTION, best_evaluation, last_quarter_mean
from experiments.results.schema import UNKNOWN, SeedRecord
from experiments.results.tables import METRICS, Table

__all__ = ["FINDINGS_FILE", "PICK_SPLIT", "commit_note", "difference", "format_report", "plot_curves", "plot_table",
           "signed", "summarize", "val_seen_pick", "verdict", "write_report"]

FINDINGS_FILE = "findings.md"  # the hand-written paragraph beside a table's records
PICK_SPLIT = "val_seen"  # the split of the reading without selection on the reported split
Stat = tuple[float, float]  # (mean, sample sd) over seeds


def _stats(values: Iterable[float | None]) -> Stat:
    arr = np.asarray([v for v in values if v is not None and not np.isnan(v)], np.float64)
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def _seeds(n: int) -> str:
    return "1 seed" if n == 1 else f"{n} seeds"


def mean_sd(mean: float, sd: float, digits: int = 1, seeds: int = 2) -> str:
    """`mean ± sd`; one seed has no spread, so its value stands alone."""
    if np.isnan(mean):
        return "-"
    return f"{mean:.{digits}f}" if seeds == 1 else f"{mean:.{digits}f} ± {sd:.{digits}f}"


def _num(value: float | None, scale: float) -> str:
    return "-" if value is None or np.isnan(value) else f"{value * scale:.1f}"


def _metric_stats(items: list, splits: Iterable[str], metrics_of: Callable[[Any, str], dict]) -> dict:
    """`{split: {metric: (mean, sd)}}` over `items`, `metrics_of(item, split)` giving one item's metrics."""
    return {split: {key: _stats([metrics_of(item, split).get(key) for item in items]) for _, key, _ in METRICS}
            for split in splits}


def val_seen_pick(record: SeedRecord, metric: str, split: str = PICK_SPLIT) -> dict | None:
    """The recorded evaluation a seed's `split` (val_seen) `metric` picks (ties: the earliest),
    so that the score split is read at a checkpoint chosen without looking at it; None when the
    curve has no evaluation of `split`."""
    return best_evaluation(list(record.curve), split=split, metric=metric)


def summarize(table: Table, records: Records) -> dict:
    """Means and standard deviations per row: at convergence, without the pick, picked on
    val_seen, how the agents move, jumps off, and at equal training time."""
    step_times = records.step_times
    metric = select_metric(table)
    pick_on_val_seen = PICK_SPLIT in table.splits and table.score_split != PICK_SPLIT
    rows_out: dict[str, Any] = {}
    for row in table.rows:
        seeds = records.current(row)
        out: dict[str, Any] = {"label": row.label, "seeds": [r.seed for r in seeds], "complete": len(seeds) == row.seeds}
        rows_out[row.name] = out
        if not seeds:
            continue
        out["at_convergence"] = _metric_stats(seeds, table.splits, lambda r, split: r.eval[split].metrics)
        out["commits"] = sorted({c for r in seeds for c in r.provenance.code})
        if not row.trained:
            continue
        out["best_step"] = _stats([r.best_step for r in seeds])
        out["iterations"] = [r.iterations for r in seeds]
        out["converged"] = [r.converged for r in seeds]
        out["train_seconds_measured"] = _stats([r.train_seconds for r in seeds])
        out["last_quarter"] = {key: _stats([last_quarter_mean(list(r.curve), table.score_split, key) for r in seeds])
                               for _, key, _ in METRICS}
        out["evaluations"] = [len(r.curve) for r in seeds]
        if pick_on_val_seen:
            picks = [val_seen_pick(r, metric) for r in seeds]
            if all(p is not None and table.score_split in p["eval"] for p in picks):
                out["val_seen_pick"] = {
                    "steps": [p["step"] for p in picks],
                    "metrics": {key: _stats([p["eval"][table.score_split].get(key) for p in picks])
                                for _, key, _ in METRICS}}
        out["decisions"] = {split: {k: _stats([(r.eval[split].decisions or {}).get(k) for r in seeds])
                                    for k in (seeds[0].eval[split].decisions or {})} for split in table.splits}
        if step_times is not None and step_times.seconds(row.name) is not None:
            out["step_seconds"] = step_times.seconds(row.name)
        off = [r for r in seeds if r.jumps_off is not None]
        if off:
            # A seed retrained for the diagnostic is read within its fresh checkpoint, with and without jumps.
            out["jumps_off"] = {
                "seeds": [r.seed for r in off],
                "with": _metric_stats(off, table.splits,
                                      lambda r, split: (r.jumps_off_with or r.eval)[split].metrics),
                "without": _metric_stats(off, table.splits, lambda r, split: r.jumps_off[split].metrics),
            }
            retrained = [r for r in off if r.jumps_off_with is not None]
            if retrained:
                out["jumps_off"]["retrained"] = [
                    {"seed": r.seed, "best_step": r.jumps_off_retrained["best_step"], "record_best_step": r.best_step,
                     "with": {k: r.jumps_off_with[table.score_split].metrics.get(k) for _, k, _ in METRICS},
                     "record": {k: r.eval[table.score_split].metrics.get(k) for _, k, _ in METRICS}}
                    for r in retrained]
    trained = [r for r in table.rows if r.trained and "step_seconds" in rows_out[r.name]]
    equal = None
    if trained and all(rows_out[r.name]["complete"] for r in trained):
        budget_s = min(rows_out[r.name]["best_step"][0] * rows_out[r.name]["step_seconds"] for r in trained)
        equal = {"budget_seconds": budget_s, "rows": {}}
        for r in trained:
            max_step = budget_s / rows_out[r.name]["step_seconds"]
            picks = [best_evaluation(list(rec.curve), max_step, table.score_split, metric) for rec in records.current(r)]
            equal["rows"][r.name] = {
                "max_step": max_step, "steps": [p["step"] for p in picks],
                "metrics": _metric_stats(picks, table.splits, lambda p, split: p["eval"][split]),
            }
    return {"rows": rows_out, "equal_time": equal}


def verdict(a: Stat, b: Stat, scale: float, num_seeds: int) -> tuple[float, float | None, str]:
    """(`a` − `b` in printed units, twice the larger sd or None, the rule's words)."""
    (ma, sa), (mb, sb) = a, b
    delta = (ma - mb) * scale
    if num_seeds < 2:
        return delta, None, "one seed: no spread to judge it by"
    bound = 2 * max(sa, sb) * scale
    return delta, bound, "difference" if abs(delta) > bound else "no measurable difference"


def difference(a: Stat, b: Stat, scale: float, num_seeds: int) -> str:
    """`a` − `b` (each a (mean, sd) over seeds, in units `scale` converts), called a difference
    only beyond twice the larger sd; with one seed there is no spread to judge by."""
    if np.isnan(a[0]) or np.isnan(b[0]):
        return "-"
    delta, bound, words = verdict(a, b, scale, num_seeds)
    if bound is None:
        return f"{signed(delta)} ({words})"
    # Where one decimal would print the difference and the bound alike, two show which is larger.
    digits = 2 if f"{abs(delta):.1f}" == f"{bound:.1f}" else 1
    return f"{signed(delta, digits)} (2 sd: {bound:.{digits}f}): {words}"


def signed(x: float, digits: int = 1) -> str:
    """`x` to `digits` decimals with its sign; a value that rounds to zero reads "±0.0"."""
    text = f"{x:+.{digits}f}"
    return "±" + text[1:] if float(text) == 0 else text


# ---------------------------------------------------------------------------------------------
# The sections of table.md


class _Report:
    """What every section reads: the table, its records and their summary."""

    def __init__(self, table: Table, records: Records, summary: dict):
        self.table, self.records, self.summary = table, records, summary
        self.rows = summary["rows"]
        self.cols = [(c, k, s) for c, k, s in METRICS if c in table.metrics]
        self.compared = [(c, k, s) for c, k, s in METRICS if c in table.compared]
        self.metric = select_metric(table)
        self.base = table.baseline

    def seeds(self, name: str) -> int:
        """How many seeds row `name` reports."""
        return len(self.rows[name]["seeds"])

    def num_seeds(self, a: str, b: str) -> int:
        return min(self.seeds(a), self.seeds(b))

    def metrics_table(self, title: str, values: Callable[[str, str], dict | None],
                      extra: Callable[[str], str]) -> list[str]:
        lines = [f"## {title}", "", "| agent | split | " + " | ".join(c for c, _, _ in self.cols) + " | |",
                 "|---|---|" + "---|" * len(self.cols) + "---|"]
        for row in self.table.rows:
            for split in self.table.splits:
                v = values(row.name, split)
                if v is None:
                    continue
                cells = [mean_sd(v[k][0] * s, v[k][1] * s, 2 if s == 1.0 else 1, self.seeds(row.name))
                         for _, k, s in self.cols]
                lines.append(f"| {row.label} | {split} | " + " | ".join(cells) + f" | {extra(row.name)} |")
        return lines + [""]


def _header(rep: _Report) -> list[str]:
    t = rep.table
    lines = [f"# {t.name}: {t.title}", "",
             f"Data: {t.data_note}. Command: `python -m experiments.results {t.name}`. "
             "Mean ± standard deviation over seeds (sample sd; a row of one seed shows its value alone); SR, OSR, "
             "SPL, nDTW, SDTW, CLS in %, TL and NE in metres. A difference is called one only beyond twice the "
             "larger seed sd.", ""]
    return lines


def _at_convergence(rep: _Report) -> list[str]:
    def extra(name: str) -> str:
        r = rep.rows[name]
        if "best_step" not in r:
            return _seeds(rep.seeds(name))
        t = r.get("step_seconds")
        time_s = f", {r['best_step'][0] * t / 60:.1f} min to the best at {t:.3f} s/step" if t else ""
        conv_flags = "all converged" if all(r["converged"]) else f"converged: {r['converged']}"
        paper = f"; paper: {rep.table.row(name).paper}" if rep.table.row(name).paper else ""
        step = mean_sd(*r["best_step"], digits=0, seeds=rep.seeds(name))
        return (f"{_seeds(rep.seeds(name))}{paper}; best at step {step} of "
                f"{r['iterations']}{time_s}; {conv_flags}")

    return rep.metrics_table(
        f"At convergence (each seed's best checkpoint by {rep.table.score_split} {SELECT_METRICS[rep.metric]})",
        lambda name, split: rep.rows[name].get("at_convergence", {}).get(split), extra)


def _equal_time(rep: _Report) -> list[str]:
    eq = rep.summary["equal_time"]
    if eq is None:
        return []
    lines = [f"Equal training time: {eq['budget_seconds'] / 60:.1f} min of training per agent (the fastest-converging "
             "agent's mean steps to its best, times its step time; each agent's steps = that time / its own step "
             "time).", ""]
    return lines + rep.metrics_table(
        "At equal training time", lambda n, s: eq["rows"].get(n, {}).get("metrics", {}).get(s),
        lambda n: f"steps ≤ {eq['rows'][n]['max_step']:.0f} (best at {eq['rows'][n]['steps']})" if n in eq["rows"] else "")


def _differences(rep: _Report) -> list[str]:
    base, rows, eq = rep.base, rep.rows, rep.summary["equal_time"]
    if not rows.get(base, {}).get("at_convergence"):
        return []
    lines = [f"## Differences from {rep.table.row(base).label} (mean difference; a difference only beyond twice the "
             "larger seed sd)", ""]
    for row in rep.table.rows:
        if row.name == base or "at_convergence" not in rows[row.name]:
            continue
        n = rep.num_seeds(row.name, base)
        for split in rep.table.splits:
            for c, k, s in rep.compared:
                d = difference(rows[row.name]["at_convergence"][split][k], rows[base]["at_convergence"][split][k], s, n)
                line = f"- {row.label} − `{base}`, {split} {c}, at convergence: {d}"
                if eq is not None and row.name in eq["rows"] and base in eq["rows"]:
                    d2 = difference(eq["rows"][row.name]["metrics"][split][k], eq["rows"][base]["metrics"][split][k], s, n)
                    line += f"; at equal time: {d2}"
                lines.append(line)
    return lines + [""]


def _ablations(rep: _Report) -> list[str]:
    """Each ablation row against the row it changes one thing of (`Row.versus`), in the three
    readings of the score split: the paper's comparison."""
    pairs = [(r, rep.table.row(r.versus)) for r in rep.table.rows if r.versus and rep.rows[r.name]["seeds"]
             and rep.rows[r.versus]["seeds"]]
    if not pairs:
        return []
    split = rep.table.score_split
    lines = [f"## Ablations against the row they change ({split}; a difference only beyond twice the larger seed sd)",
             ""]
    for row, ref in pairs:
        n = rep.num_seeds(row.name, ref.name)
        a, b = rep.rows[row.name], rep.rows[ref.name]
        for c, k, s in rep.compared:
            parts = [f"at convergence: {difference(a['at_convergence'][split][k], b['at_convergence'][split][k], s, n)}"]
            if "val_seen_pick" in a and "val_seen_pick" in b:
                parts.append(f"picked on {PICK_SPLIT}: "
                             f"{difference(a['val_seen_pick']['metrics'][k], b['val_seen_pick']['metrics'][k], s, n)}")
            if "last_quarter" in a and "last_quarter" in b:
                parts.append(f"no pick: {difference(a['last_quarter'][k], b['last_quarter'][k], s, n)}")
            paper = f" (paper: {row.paper} against {ref.paper})" if row.paper and ref.paper and c == "SR" else ""
            lines.append(f"- {row.label} − `{ref.name}`, {c}{paper}: " + "; ".join(parts))
    return lines + [""]


def _reading_table(rep: _Report, key: str, title: str, intro: str, counts: Callable[[dict], str],
                   count_title: str) -> list[str]:
    """A row per trained row of one reading of the score split (`key` in the summary's rows),
    each compared metric judged against the baseline's same reading."""
    picked = [r for r in rep.table.rows if key in rep.rows[r.name]]
    if not picked:
        return []
    base_v = rep.rows.get(rep.base, {}).get(key)
    lines = [f"## {title}", "", intro, "",
             "| agent | " + " | ".join(c for c, _, _ in rep.compared) + f" | {count_title} |"
             + (" " + " | ".join(f"{c} − `{rep.base}`" for c, _, _ in rep.compared) + " |" if base_v else ""),
             "|---|" + "---|" * len(rep.compared) + "---|" + ("---|" * len(rep.compared) if base_v else "")]
    for r in picked:
        v = rep.rows[r.name][key]
        v = v.get("metrics", v)
        cells = [mean_sd(v[k][0] * s, v[k][1] * s, seeds=rep.seeds(r.name)) for _, k, s in rep.compared]
        line = f"| {r.label} | " + " | ".join(cells) + f" | {counts(rep.rows[r.name])} |"
        if base_v:
            b = base_v.get("metrics", base_v)
            n = rep.num_seeds(r.name, rep.base)
            line += " " + " | ".join("" if r.name == rep.base else difference(v[k], b[k], s, n)
                                     for _, k, s in rep.compared) + " |"
        lines.append(line)
    return lines + [""]


def _without_pick(rep: _Report) -> list[str]:
    return _reading_table(
        rep, "last_quarter",
        f"Without the best-checkpoint pick ({rep.table.score_split}, each seed's mean over the evaluations after the "
        f"first {CONVERGED_FRACTION:.0%} of its run)",
        "The best of a run's evaluations on the split that picks it overstates the run, and the more evaluations a "
        "run had, the more; the mean over the converged plateau picks nothing.",
        lambda r: str(r["evaluations"]), "evaluations per seed")


def _picked_on_val_seen(rep: _Report) -> list[str]:
    return _reading_table(
        rep, "val_seen_pick",
        f"Picked on {PICK_SPLIT} ({rep.table.score_split} at each seed's evaluation with the best {PICK_SPLIT} "
        f"{SELECT_METRICS[rep.metric]})",
        f"The checkpoint is chosen on {PICK_SPLIT} and read on {rep.table.score_split}, so no selection touches the "
        "split that is reported (computed from the recorded evaluation curves, the same evaluations as the other "
        "readings).", lambda r: str(r["val_seen_pick"]["steps"]), "picked steps")


def _movement(rep: _Report) -> list[str]:
    dec_rows = [r for r in rep.table.rows if rep.rows[r.name].get("decisions")]
    if not dec_rows:
        return []
    splits = rep.table.splits
    # Rows whose top-K drops candidates also report how often the neighbour the local baseline
    # would take (the reference's next step) was left out of the graph.
    ranked = any("ranker_dropped_share" in rep.rows[r.name]["decisions"][s] for r in dec_rows for s in splits)
    extra = (" top-K left out the reference's next neighbour |", "---|") if ranked else ("", "")
    lines = ["## How the trained agents move (best checkpoints, means over seeds)", "",
             "| agent | split | decisions / episode | jumps (> 1 hop) / moves | backtracks / moves | "
             "episodes with a jump | SR with a jump | SR without |" + extra[0],
             "|---|---|---|---|---|---|---|---|" + extra[1]]
    for r in dec_rows:
        for split in splits:
            d = rep.rows[r.name]["decisions"][split]
            n = rep.seeds(r.name)
            pct = lambda k: mean_sd(d[k][0] * 100, d[k][1] * 100, seeds=n) if k in d else "-"  # noqa: E731
            lines.append(f"| {r.label} | {split} | {mean_sd(*d['decisions_per_episode'], digits=2, seeds=n)} | "
                         f"{pct('jump_share_of_moves')} | {pct('backtrack_share_of_moves')} | "
                         f"{pct('episodes_with_jump')} | {pct('sr_with_jump')} | {pct('sr_without_jump')} |"
                         + (f" {pct('ranker_dropped_share')} |" if ranked else ""))
    return lines + [""]


def _jumps_off(rep: _Report) -> list[str]:
    off_rows = [r for r in rep.table.rows if "jumps_off" in rep.rows[r.name]]
    if not off_rows:
        return []
    judged = [(c, k, s) for c, k, s in METRICS if k in ("success_rate", rep.metric)]
    lines = ["## Diagnostic: the trained EGP agent with its jumps disabled at test time", "",
             "The same best checkpoints, evaluated again with `rollout.max_jump_hops=1` (the actions cut to the "
             "frontier nodes one hop away and STOP; no jump and no return to an earlier frontier).", "",
             "| agent | split | " + " | ".join(f"{c} with jumps | {c} jumps off" for c, _, _ in rep.compared) + " | "
             + " | ".join(f"{c}: off − with" for c, _, _ in judged) + " | seeds |",
             "|---|---|" + "---|---|" * len(rep.compared) + "---|" * len(judged) + "---|"]
    for r in off_rows:
        d = rep.rows[r.name]["jumps_off"]
        for split in rep.table.splits:
            w, o = d["with"][split], d["without"][split]
            n = len(d["seeds"])
            cells = [f"{mean_sd(w[k][0] * s, w[k][1] * s, seeds=n)} | {mean_sd(o[k][0] * s, o[k][1] * s, seeds=n)}"
                     for _, k, s in rep.compared]
            diffs = [difference(o[k], w[k], s, n) for _, k, s in judged]
            lines.append(f"| {r.label} | {split} | " + " | ".join(cells) + " | " + " | ".join(diffs)
                         + f" | {n} |")
    for r in off_rows:
        again = rep.rows[r.name]["jumps_off"].get("retrained")
        if not again:
            continue
        many = len(again) > 1
        lines += ["", f"{r.label}: seed{'s' if many else ''} {', '.join(str(a['seed']) for a in again)} "
                  f"{'were' if many else 'was'} trained afresh for this diagnostic, "
                  f"{'their run folders' if many else 'its run folder'} gone (`--jumps-off --retrain`); the "
                  "\"with jumps\" numbers are the fresh checkpoints', so each difference is within one checkpoint. "
                  f"Fresh run against record ({rep.table.score_split}): "
                  + "; ".join(f"seed {a['seed']} best at step {a['best_step']} (the record's {a['record_best_step']}), "
                              + ", ".join(f"{c} {_num(a['with'][k], s)} (the record's {_num(a['record'][k], s)})"
                                          for c, k, s in judged)
                              for a in again) + "."]
    return lines + [""]


def _step_times(rep: _Report) -> list[str]:
    st = rep.records.step_times
    if st is None:
        return []
    if st.reference:  # each row alternated with the reference in one process
        per = ", ".join(f"{n} {v.median_s:.3f} s ({v.ratio:.2f}x)" for n, v in st.rows.items())
        how = f"each row alternated with `{st.reference}` in one process, its ratio to `{st.reference}` in those rounds in brackets"
    else:  # records measured before the pairing: every row alternated together
        per = ", ".join(f"{n} {v.median_s:.3f} s" for n, v in st.rows.items())
        how = "side by side"
    commit = st.provenance.commit[:10] if st.provenance.known else UNKNOWN
    return [f"Step times (median, {how}, {st.measured}, {st.machine.get('cpu', UNKNOWN)}, "
            f"{st.machine.get('cores', '?')} cores, commit {commit}): {per}."]


def _short(commit: str) -> str:
    return commit[:10] if commit != UNKNOWN else UNKNOWN


def commit_note(rows: dict, name: str) -> str:
    """The code a row's seeds were made by; flagged when more than one commit made them (different
    seeds, or one seed resumed on later code)."""
    commits = rows[name].get("commits", [])
    if len(commits) > 1:
        who = "one seed's run spans commits" if len(rows[name]["seeds"]) == 1 else "seeds from different commits"
        return f"**{who}**: {', '.join(_short(c) for c in commits)}"
    if commits == [UNKNOWN]:
        return "commit unknown (recorded before records named their code)"
    return f"commit {_short(commits[0])}" if commits else ""


def _provenance(rep: _Report) -> list[str]:
    reported = [r for row in rep.table.rows for r in rep.records.current(row)]
    if not reported:
        return []
    machines = sorted({(r.machine.get("cpu", UNKNOWN), r.machine.get("cores", "?")) for r in reported})
    dates = sorted(r.finished[:10] for r in reported)
    lines = ["", f"Runs finished {dates[0]} to {dates[-1]} on "
             + "; ".join(f"{c} ({n} cores)" for c, n in machines) + ".", "", "Code of each row:", ""]
    for row in rep.table.rows:
        if rep.rows[row.name]["seeds"]:
            lines.append(f"- {row.label}: {commit_note(rep.rows, row.name)}")
    return lines


def _superseded(rep: _Report) -> list[str]:
    old = rep.records.superseded()
    if not old:
        return []
    return ["", "Superseded (made before their row's config changed; kept in `results.json`, not reported): "
            + ", ".join(f"`{k}`" for k in old) + "."]


SECTIONS = (_header, _at_convergence, _equal_time, _differences, _ablations, _without_pick, _picked_on_val_seen, _movement,
            _jumps_off, _step_times, _provenance, _superseded)


def format_report(table: Table, records: Records, summary: dict) -> str:
    rep = _Report(table, records, summary)
    lines: list[str] = []
    for section in SECTIONS:
        lines += section(rep)
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# Pictures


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
                vals = [100 * r.eval[split].metrics[key] for r in seeds if split in r.eval]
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
            steps = np.array([p["step"] for p in rec.curve])
            score = np.array([100 * p["eval"][table.score_split][metric] for p in rec.curve])
            label = row.label if rec.seed == 0 else None
            ax_it.plot(steps, score, color=f"C{i}", lw=1, marker="o", ms=2, alpha=0.8, label=label)
            seconds = steps * step_s if step_s else np.array([p["train_s"] for p in rec.curve])
            ax_t.plot(seconds / 60, score, color=f"C{i}", lw=1, marker="o", ms=2, alpha=0.8, label=label)
    ax_it.set_xlabel("iterations")
    ax_t.set_xlabel("training time, min (iterations × step time measured side by side)")
    for ax in (ax_it, ax_t):
        ax.set_ylabel(f"{table.score_split} {SELECT_METRICS[metric]}, %")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # no trained seed reported yet: no legend
            ax.legend(fontsize=7)
    fig.suptitle(f"{table.name}: learning curves, one line per seed", fontsize=10)
    fig.tight_layout()
    return viz.save_png(fig, out_path, dpi=100)


def write_report(table: Table, records: Records, dirs: list[pathlib.Path]) -> dict:
    """The summary (saved into the records), `table.md` and the pictures in each of `dirs`."""
    summary = summarize(table, records)
    records.set_summary(summary)
    text = format_report(table, records, summary)
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
        fileio.atomic_write_text(d / "table.md", text)
        if records.seeds:
            plot_table(table, records, summary, d / f"{table.name}.png")
            if any(r.trained for r in table.rows):
                plot_curves(table, records, summary, d / f"{table.name}_curves.png")
    return summary
