"""Statistics of an R2R-format data directory, real or generated (numpy, not jittable).

`compute_stats(data_dir)` reads `connectivity/*_connectivity.json` (every scan with a file, over
its `included` viewpoints, as the simulator sees it) and the `R2R/R2R_<split>.json` files that
exist, and returns a plain dict; `format_stats` prints it, side by side with a second directory's
when given (`python -m egp_jax data stats DIR`). The README's table of the embedded data against
the real R2R is made this way.

Path lengths in metres are summed over the path's consecutive viewpoints from the connectivity
poses (the R2R `distance` field holds the same number where present). Splits whose paths hold
only a start viewpoint (the released test split) have no path length. Instruction lengths are
counted in R2R tokens (`egp_jax.env.tokenizer.tokenize`, punctuation included); the vocabulary size
is the number of distinct train tokens, with the size of `vocab/train_vocab.txt` beside it when
that file exists (the R2R baseline's file keeps words seen at least 5 times).
"""
from __future__ import annotations

import pathlib

import numpy as np

from egp_jax.env.episodes import load_r2r_entries, split_path
from egp_jax.env.tokenizer import tokenize
from egp_jax.env.world import available_scans, connectivity_path, read_connectivity
from egp_jax.errors import DataError

__all__ = ["SPLITS", "VOCAB_FILE", "compute_stats", "format_stats"]

SPLITS = ("train", "val_seen", "val_unseen", "test")
VOCAB_FILE = "vocab/train_vocab.txt"


def _summary(values: list[float] | np.ndarray) -> dict | None:
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return None
    return {"min": float(values.min()), "mean": float(values.mean()), "max": float(values.max())}


def compute_stats(data_dir: str | pathlib.Path) -> dict:
    """The statistics of one data directory (not jittable).

    Args:
      data_dir: a directory with `connectivity/` and optionally `R2R/` and `vocab/`.

    Returns:
      A dict: `data_dir`, `buildings`, `viewpoints` (total and per building min/mean/max),
      `edges`, `degree` (mean, max), `edge_length_m` (mean), `splits` (per split present:
      `paths`, `instructions`, `scans`, `path_viewpoints` and `path_length_m` min/mean/max or
      None, `instruction_tokens` min/mean/max), `vocabulary` (`train_tokens`, `vocab_file`).

    Raises:
      DataError: no connectivity directory, no connectivity file, or a malformed file; a split
        path through a viewpoint that its scan does not include.
    """
    data_dir = pathlib.Path(data_dir)
    conn = data_dir / "connectivity"
    scans = available_scans(conn)
    if not scans:
        raise DataError(f"{conn}: no *_connectivity.json files")
    per_building, degrees, lengths = [], [], []
    positions: dict[str, dict[str, np.ndarray]] = {}
    for scan in scans:
        graph = read_connectivity(connectivity_path(conn, scan))
        per_building.append(graph.num_viewpoints)
        degree = np.bincount(graph.edges.ravel(), minlength=graph.num_viewpoints)
        degrees.append(degree)
        ends = graph.positions[graph.edges]  # [num_edges, 2, 3]
        lengths.append(np.linalg.norm(ends[:, 0] - ends[:, 1], axis=-1))
        positions[scan] = dict(zip(graph.viewpoint_ids, graph.positions))
    degrees_all = np.concatenate(degrees)
    lengths_all = np.concatenate(lengths)
    stats = {
        "data_dir": str(data_dir),
        "buildings": len(scans),
        "viewpoints": {"total": int(sum(per_building)), **_summary(per_building)},
        "edges": int(lengths_all.size),
        "degree": {"mean": float(degrees_all.mean()), "max": int(degrees_all.max())},
        "edge_length_m": {"mean": float(lengths_all.mean()) if lengths_all.size else 0.0},
        "splits": {},
        "vocabulary": {"train_tokens": None, "vocab_file": None},
    }
    for split in SPLITS:
        path = split_path(data_dir, split)
        if not path.is_file():
            continue
        entries = load_r2r_entries(path)
        tokens = [tokenize(t) for e in entries for t in e["instructions"]]
        hops, metres = [], []
        for i, e in enumerate(entries):
            if len(e["path"]) < 2:
                continue
            where = positions.get(e["scan"])
            if where is None:
                raise DataError(f"{path}: entry {i}: scan {e['scan']!r} has no connectivity file in {conn}")
            try:
                xyz = np.stack([where[v] for v in e["path"]])
            except KeyError as err:
                raise DataError(f"{path}: entry {i}: viewpoint {err} is not included in scan {e['scan']!r}") from None
            hops.append(len(e["path"]))
            metres.append(float(np.linalg.norm(np.diff(xyz, axis=0), axis=-1).sum()))
        stats["splits"][split] = {
            "paths": len(entries),
            "instructions": len(tokens),
            "scans": len({e["scan"] for e in entries}),
            "path_viewpoints": _summary(hops),
            "path_length_m": _summary(metres),
            "instruction_tokens": _summary([len(t) for t in tokens]),
        }
        if split == "train":
            stats["vocabulary"]["train_tokens"] = len({w for t in tokens for w in t})
    vocab = data_dir / VOCAB_FILE
    if vocab.is_file():
        lines = vocab.read_text(encoding="utf-8").splitlines()
        stats["vocabulary"]["vocab_file"] = sum(1 for line in lines if line.strip())
    return stats


def _number(value: float | int | None, digits: int = 1) -> str:
    if value is None:
        return "-"
    if isinstance(value, int) or digits == 0:
        return f"{int(round(value)):,}"
    return f"{value:,.{digits}f}"


def _range(summary: dict | None, digits: int = 1) -> str:
    """min / mean / max; the extremes of counts print as integers."""
    if summary is None:
        return "-"
    ends = 0 if float(summary["min"]).is_integer() and float(summary["max"]).is_integer() else digits
    return f"{_number(summary['min'], ends)} / {_number(summary['mean'], digits)} / {_number(summary['max'], ends)}"


def _rows(stats: dict) -> list[tuple[str, str]]:
    rows = [
        ("buildings (scans)", _number(stats["buildings"])),
        ("viewpoints (included)", _number(stats["viewpoints"]["total"])),
        ("viewpoints per building, min / mean / max", _range(stats["viewpoints"])),
        ("edges", _number(stats["edges"])),
        ("degree, mean / max", f"{_number(stats['degree']['mean'], 2)} / {_number(stats['degree']['max'])}"),
        ("edge length, mean (m)", _number(stats["edge_length_m"]["mean"], 2)),
    ]
    for split in SPLITS:
        s = stats["splits"].get(split)
        if s is None:
            rows.append((f"{split}: paths / instructions / scans", "-"))
            continue
        rows += [
            (f"{split}: paths / instructions / scans",
             f"{_number(s['paths'])} / {_number(s['instructions'])} / {_number(s['scans'])}"),
            (f"{split}: path viewpoints, min / mean / max", _range(s["path_viewpoints"])),
            (f"{split}: path length (m), min / mean / max", _range(s["path_length_m"])),
            (f"{split}: instruction tokens, min / mean / max", _range(s["instruction_tokens"])),
        ]
    vocab = stats["vocabulary"]
    rows += [
        ("train vocabulary (distinct tokens)", _number(vocab["train_tokens"])),
        ("vocab/train_vocab.txt words", _number(vocab["vocab_file"])),
    ]
    return rows


def format_stats(stats: dict, other: dict | None = None) -> str:
    """A plain-text table of `stats`, with a second column for `other` when given.

    Columns are headed by the data directories' names.
    """
    rows = _rows(stats)
    headers = ["statistic", pathlib.Path(stats["data_dir"]).name or stats["data_dir"]]
    columns = [[label for label, _ in rows], [value for _, value in rows]]
    if other is not None:
        other_rows = dict(_rows(other))
        headers.append(pathlib.Path(other["data_dir"]).name or other["data_dir"])
        columns.append([other_rows.get(label, "-") for label, _ in rows])
    widths = [max(len(h), *(len(c) for c in col)) for h, col in zip(headers, columns)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths)).rstrip(),
             "  ".join("-" * w for w in widths)]
    for i in range(len(rows)):
        lines.append("  ".join(col[i].ljust(w) for col, w in zip(columns, widths)).rstrip())
    return "\n".join(lines)
