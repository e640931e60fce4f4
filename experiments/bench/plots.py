"""The benchmark's picture, `scaling.png`: planner time and compiled memory against graph capacity,
proxy against full-graph planning, with the proxy planner's GNN_L and GNN_P shares of its time.

Its own `matplotlib.figure.Figure` on an Agg canvas, written atomically (`egp_jax.fileio`): no
pyplot, and matplotlib's backend and settings stay as the caller set them. Not jittable.
"""
from __future__ import annotations

import pathlib

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from egp_jax import fileio

__all__ = ["plot_scaling"]


def plot_scaling(scaling: dict, path: pathlib.Path) -> None:
    """Draws the `scaling` section of the results into the PNG `path` (replaced atomically)."""
    fig = Figure(figsize=(10, 4))
    FigureCanvasAgg(fig)
    ax_t, ax_m = fig.subplots(1, 2)
    for mode, style, color in (("proxy", "o-", "C0"), ("full_graph", "s--", "C3")):
        rows = scaling[mode]
        if not rows:
            continue
        n = [r["nodes"] for r in rows]
        ax_t.plot(n, [r["median_s"] * 1e3 for r in rows], style, color=color, label=mode)
        ax_m.plot(n, [r["memory"]["total"] / 2 ** 20 for r in rows], style, color=color, label=mode)
        if all("parts" in r for r in rows):
            for part, part_style, part_color in (("GNN_L", "v:", "C1"), ("GNN_P", "^:", "C2")):
                ax_t.plot(n, [r["parts"]["est_ms"][part] for r in rows], part_style, color=part_color,
                          label=f"{mode}: its {part} (share of op time)")
    for ax, label in ((ax_t, "forward + backward (ms)"), (ax_m, "compiled memory (MiB)")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("graph capacity N (E = 2N)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(f"EGP planner scaling, batch {scaling['batch']}")
    fig.tight_layout()
    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)  # the temporary name ends in .tmp: say the format
