"""Pictures: how the evolving graph grew in an episode (the paper's figure 2) and learning curves.

`visualize_run` rolls a run's agent greedily over a few episodes and draws, per episode, one
panel per decision: the scan's navigation graph faintly, seen from above (x, y); the agent's
graph at that decision with visited and frontier nodes coloured apart and its edges; the
current node, the chosen node (and the supervision target); the reference path, the agent's
path so far and the route it takes at this decision.

The graph at each decision is derived from the episode's final graph, not stored per step: a
node is present at decision t when `step_added <= t`; the visited nodes at t are the start and
the nodes chosen before t; an edge is present when its source is visited and its target
present (every edge leaves a visited node and is added when that node is expanded).

Each picture is its own `matplotlib.figure.Figure` on an Agg canvas, written atomically
(`fileio.atomic_path`): no pyplot, and matplotlib's backend and rcParams stay as the caller set
them (a notebook keeps its own). Nothing here is jittable.
"""
from __future__ import annotations

import dataclasses
import math
import pathlib
import re
import textwrap
from typing import Sequence

import jax
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from egp_jax import fileio
from egp_jax.agent import rollout
from egp_jax.agent.networks import Agent
from egp_jax.agent.rollout import Mode, RolloutConfig
from egp_jax.compiled import per_model_cache
from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.world import SimParams
from egp_jax.training import runs

__all__ = [
    "CHOSEN_COLOR", "FRONTIER_COLOR", "REFERENCE_COLOR", "VISITED_COLOR", "WORLD_COLOR", "draw_episode",
    "graph_snapshots", "GraphSnapshot", "new_figure", "plot_learning_curves", "rollout_graphs", "save_png",
    "visualize_run",
]

VISITED_COLOR = "#1f77b4"
FRONTIER_COLOR = "#ff7f0e"
CHOSEN_COLOR = "#d62728"
REFERENCE_COLOR = "#2ca02c"
WORLD_COLOR = "#d9d9d9"


def new_figure(figsize: tuple[float, float]) -> Figure:
    """A figure on its own Agg canvas: drawn without pyplot or any global backend (not jittable)."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, out_path: str | pathlib.Path, dpi: float) -> pathlib.Path:
    """Writes `fig` as a PNG atomically (a temporary file beside `out_path`, then a rename, see
    `fileio.atomic_path`), so that a kill leaves the old picture or the new one; returns the path.

    Raises:
      OSError: the folder does not exist or is not writable, the disk is full.
    """
    out_path = pathlib.Path(out_path)
    with fileio.atomic_path(out_path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)  # the temporary name ends in .tmp: say the format
    return out_path


@dataclasses.dataclass(frozen=True)
class GraphSnapshot:
    """The agent's graph at one decision (numpy, one episode). N node slots, E edge slots."""

    decision: int
    node_mask: np.ndarray  # [N] bool nodes in the graph at this decision
    visited: np.ndarray  # [N] bool
    edge_mask: np.ndarray  # [E] bool edges present at this decision
    current: int  # slot of the agent
    action: int  # slot chosen (== current: STOP)
    target: int  # supervision slot
    stop: bool
    path_start: int  # trajectory entries before this decision: [0, path_start)
    path_end: int  # entries after this decision's route: [0, path_end)
    probabilities: np.ndarray  # [N] float policy over the valid actions (0 elsewhere)


def graph_snapshots(
    step_added: np.ndarray, node_mask: np.ndarray, edge_src: np.ndarray, edge_dst: np.ndarray, edge_mask: np.ndarray,
    action: np.ndarray, stop: np.ndarray, active: np.ndarray, target: np.ndarray, route_hops: np.ndarray,
    logits: np.ndarray, action_mask: np.ndarray,
) -> list[GraphSnapshot]:
    """The graph at every active decision of one episode, from its final graph and records.

    Args:
      step_added: [N] int, node_mask: [N] bool, edge_src, edge_dst: [E] int, edge_mask: [E] bool: the
        final graph.
      action, target, route_hops: [T] int; stop, active: [T] bool; logits: [T, N] float;
        action_mask: [T, N] bool: the stacked decision records.
    """
    visited = np.zeros_like(node_mask)
    current = 0  # the start is slot 0 (graph.init)
    path_start = 1  # the trajectory starts with the start viewpoint
    out = []
    for t in np.flatnonzero(active):
        visited = visited.copy()
        visited[current] = True
        present = node_mask & (step_added <= t)
        edges = edge_mask & visited[edge_src] & present[edge_dst]
        z = np.where(action_mask[t], logits[t] - np.max(np.where(action_mask[t], logits[t], -np.inf)), -np.inf)
        p = np.exp(z)
        p = p / max(p.sum(), 1e-12)
        path_end = path_start + int(route_hops[t])
        out.append(GraphSnapshot(
            decision=int(t), node_mask=present, visited=visited, edge_mask=edges, current=current,
            action=int(action[t]), target=int(target[t]), stop=bool(stop[t]), path_start=path_start,
            path_end=path_end, probabilities=p,
        ))
        path_start = path_end
        if not stop[t]:
            current = int(action[t])
    return out


def _draw_world(ax, positions: np.ndarray, neighbors: np.ndarray, neighbor_mask: np.ndarray, n: int) -> None:
    for i in range(n):
        for j in neighbors[i][neighbor_mask[i]]:
            if i < j:
                ax.plot(positions[[i, j], 0], positions[[i, j], 1], color=WORLD_COLOR, lw=0.6, zorder=0)
    ax.scatter(positions[:n, 0], positions[:n, 1], s=6, color=WORLD_COLOR, zorder=1)


def draw_episode(
    snapshots: Sequence[GraphSnapshot], node_viewpoint: np.ndarray, edge_src: np.ndarray, edge_dst: np.ndarray,
    positions: np.ndarray, neighbors: np.ndarray, neighbor_mask: np.ndarray, num_viewpoints: int,
    reference: np.ndarray, trajectory: np.ndarray, title: str, out_path: str | pathlib.Path,
) -> pathlib.Path:
    """Draws one panel per snapshot into a PNG; returns its path.

    Args:
      node_viewpoint: [N] viewpoint of each slot; edge_src/edge_dst: [E] slots (final graph).
      positions: [V, 3] the scan's viewpoint positions; neighbors/neighbor_mask: [V, D].
      reference: [P] the reference path's viewpoints (real entries only).
      trajectory: [H] the agent's viewpoints (real entries only).
    """
    n = max(len(snapshots), 1)
    cols = min(5, n)
    rows = math.ceil(n / cols)
    width = max(3.3 * cols, 7.0)  # room for the legend and the instruction
    fig = new_figure((width, 3.8 * rows + 1.2))
    axes = fig.subplots(rows, cols, squeeze=False)
    xy = positions[:, :2]
    shown = np.concatenate([reference, trajectory, node_viewpoint[snapshots[-1].node_mask]]) if snapshots else reference
    lo, hi = xy[shown].min(axis=0), xy[shown].max(axis=0)
    # Square limits around what matters, so that equal axes fill the panel.
    half = 0.6 * max(float(np.max(hi - lo)), 3.0)
    centre = (lo + hi) / 2.0
    for k, ax in enumerate(axes.flat):
        if k >= len(snapshots):
            ax.axis("off")
            continue
        s = snapshots[k]
        _draw_world(ax, xy, neighbors, neighbor_mask, num_viewpoints)
        ax.plot(xy[reference, 0], xy[reference, 1], color=REFERENCE_COLOR, lw=2.5, ls="--", alpha=0.8, zorder=2,
                label="reference")
        ax.scatter(*xy[reference[-1]], marker="*", s=160, color=REFERENCE_COLOR, zorder=6, label="goal")
        for e in np.flatnonzero(s.edge_mask):
            a, b = node_viewpoint[edge_src[e]], node_viewpoint[edge_dst[e]]
            frontier_edge = not s.visited[edge_dst[e]]
            ax.plot(xy[[a, b], 0], xy[[a, b], 1], color=FRONTIER_COLOR if frontier_edge else VISITED_COLOR,
                    lw=0.8 if frontier_edge else 1.4, ls=":" if frontier_edge else "-", alpha=0.9, zorder=3)
        walked = trajectory[: s.path_start]
        ax.plot(xy[walked, 0], xy[walked, 1], color="black", lw=1.8, zorder=4, label="agent path")
        route = trajectory[max(s.path_start - 1, 0): s.path_end]
        if len(route) > 1:
            ax.plot(xy[route, 0], xy[route, 1], color=CHOSEN_COLOR, lw=2.2, zorder=5, label="this jump")
        frontier = s.node_mask & ~s.visited
        vis = s.node_mask & s.visited
        ax.scatter(xy[node_viewpoint[frontier], 0], xy[node_viewpoint[frontier], 1],
                   s=18 + 160 * s.probabilities[frontier], color=FRONTIER_COLOR, edgecolor="white", lw=0.5,
                   zorder=6, label="frontier")
        ax.scatter(xy[node_viewpoint[vis], 0], xy[node_viewpoint[vis], 1], s=30, color=VISITED_COLOR, zorder=7,
                   label="visited")
        here = xy[node_viewpoint[s.current]]
        ax.scatter(*here, s=170, facecolor="none", edgecolor="black", lw=1.8, zorder=8, label="current")
        chosen = xy[node_viewpoint[s.action]]
        ax.scatter(*chosen, s=120, marker="X", color=CHOSEN_COLOR, edgecolor="white", lw=0.6, zorder=9,
                   label="chosen")
        if s.target != s.action:
            target = xy[node_viewpoint[s.target]]
            ax.scatter(*target, s=140, facecolor="none", edgecolor=REFERENCE_COLOR, lw=1.6, zorder=9,
                       label="target")
        what = "STOP" if s.stop else f"jump, {s.path_end - s.path_start} hop(s)"
        ax.set_title(f"decision {s.decision}: {what}\n{int(vis.sum())} visited, {int(frontier.sum())} frontier",
                     fontsize=9)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    for ax in list(axes.flat)[1: len(snapshots)]:  # "target" may appear in a later panel only
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    ncol = max(1, min(len(labels), int(width / 1.15)))
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    title = "\n".join(textwrap.fill(line, int(width * 12)) for line in title.split("\n"))
    fig.suptitle(title, fontsize=9)
    legend_rows = math.ceil(len(labels) / ncol)
    title_rows = title.count("\n") + 1
    height = fig.get_figheight()
    fig.tight_layout(h_pad=2.5, rect=(0, 0.03 + 0.35 * legend_rows / height, 1, 1 - (0.1 + 0.17 * title_rows) / height))
    out_path = pathlib.Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    return save_png(fig, out_path, dpi=110)


@per_model_cache()
def _jitted_episodes(agent: Agent, rollout_config: RolloutConfig):
    def one(params, sim_params, episode, key):
        return rollout.rollout_episode(agent, params, rollout_config, sim_params, episode, key, Mode.ARGMAX)

    return jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0)))


def rollout_graphs(
    agent: Agent, rollout_config: RolloutConfig, params, sim_params: SimParams, batch: EpisodeBatch, key: jax.Array,
) -> tuple[rollout.EpisodeCarry, rollout.DecisionRecord]:
    """Greedy rollouts that keep each episode's final graph (jitted; [B]-batched outputs).

    Returns:
      The final carries (graph, trajectory, ...) and the stacked decision records, [B] leading.
    """
    keys = jax.random.split(key, batch.scan.shape[0])
    return _jitted_episodes(agent, rollout_config)(params, sim_params, batch, keys)


def visualize_run(
    run_dir: str | pathlib.Path, split: str = "val_unseen", num_episodes: int = 4,
    out_dir: str | pathlib.Path | None = None, checkpoint: str | int = "best",
) -> list[str]:
    """Draws the graph's evolution in the first `num_episodes` episodes of `split`.

    Rolls the run's checkpoint greedily (`Mode.ARGMAX`) and writes one PNG per episode,
    `<out_dir>/<split>_<instr_id>.png` (default `out_dir`: `<run_dir>/viz`).

    Returns:
      The PNG paths.
    """
    run_dir = pathlib.Path(run_dir)
    run = runs.load_run(run_dir, [split], checkpoint=checkpoint, devices=1)
    cfg, dataset = run.config, run.dataset
    episodes = dataset.splits[split]
    rows = np.arange(min(num_episodes, len(episodes)))
    if rows.size == 0:
        return []
    batch = episodes.batch(rows)
    carry, records = jax.device_get(
        rollout_graphs(run.agent, cfg.rollout, run.train_state.params, dataset.sim_params, batch, jax.random.key(cfg.seed))
    )
    g, traj = carry.graph, carry.trajectory
    world = dataset.world
    out = pathlib.Path(out_dir) if out_dir is not None else run_dir / "viz"
    paths = []
    for b, row in enumerate(rows):
        snaps = graph_snapshots(
            g.step_added[b], g.node_mask[b], g.edge_src[b], g.edge_dst[b], g.edge_mask[b], records.action[b], records.stop[b],
            records.active[b], records.target[b], records.route_hops[b], records.logits[b], records.action_mask[b],
        )
        scan = int(episodes.scan[row])
        reference = episodes.path[row][episodes.path_mask[row]]
        walked = traj.viewpoint[b][traj.mask[b]]
        ne = float(world.distances[scan, walked[-1], episodes.goal[row]])
        instr = textwrap.shorten(episodes.instructions[row], 180)
        title = (f"{split} {episodes.instr_ids[row]} ({world.scans[scan]}), step {run.step}: "
                 f"NE {ne:.1f} m, {'success' if ne < 3.0 else 'failure'}\n{instr}")
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{split}_{episodes.instr_ids[row]}.png")
        paths.append(str(draw_episode(
            snaps, g.viewpoint[b], g.edge_src[b], g.edge_dst[b], world.positions[scan], world.neighbors[scan],
            world.neighbor_mask[scan], int(world.num_viewpoints[scan]), reference, walked, title, out / name,
        )))
    return paths


def plot_learning_curves(events_path: str | pathlib.Path, out_path: str | pathlib.Path) -> pathlib.Path:
    """Loss and validation SR / SPL against the step, from a run's `metrics.jsonl`."""
    events = runs.read_events(events_path)
    train_events = [e for e in events if e.get("event") == "train"]
    eval_events = [e for e in events if e.get("event") == "eval"]
    fig = new_figure((10, 3.6))
    ax_loss, ax_eval = fig.subplots(1, 2)
    if train_events:
        ax_loss.plot([e["step"] for e in train_events], [e["loss"] for e in train_events], color="black", lw=1.2)
    ax_loss.set_xlabel("step")
    ax_loss.set_ylabel("imitation loss")
    ax_loss.set_title("training loss")
    ax_loss.grid(alpha=0.3)
    splits = sorted({s for e in eval_events for s in e["eval"]})
    for i, split in enumerate(splits):
        pts = [(e["step"], e["eval"][split]) for e in eval_events if split in e["eval"]]
        steps = [p[0] for p in pts]
        color = f"C{i}"
        ax_eval.plot(steps, [100 * p[1]["success_rate"] for p in pts], color=color, marker="o", ms=3,
                     label=f"{split} SR")
        ax_eval.plot(steps, [100 * p[1]["spl"] for p in pts], color=color, marker="s", ms=3, ls="--",
                     label=f"{split} SPL")
    ax_eval.set_xlabel("step")
    ax_eval.set_ylabel("%")
    ax_eval.set_title("validation")
    ax_eval.grid(alpha=0.3)
    if splits:
        ax_eval.legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, out_path, dpi=100)
