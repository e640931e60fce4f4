"""Batched evaluation: jitted rollouts over whole splits, metrics, submission files.

`evaluate_split` is the one loop every evaluation goes through (reference agents and trained
models alike): fixed-size jitted batches (the last one padded and masked, so one compile serves
the split), the jitted metrics, and the submission entries that the offline scorer accepts.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from egp_jax import metrics as metrics_lib
from egp_jax import reference_agents
from egp_jax import trajectory as trajectory_lib
from egp_jax.data import DataConfig, Dataset, load_dataset
from egp_jax.episodes import EpisodeBatch, EpisodeSet
from egp_jax.trajectory import Trajectory
from egp_jax.world import SimParams

# (sim_params, batch, key) -> (trajectory [B, H], per-episode statistics {name: [B]})
RolloutFn = Callable[[SimParams, EpisodeBatch, jax.Array], tuple[Trajectory, dict[str, jax.Array]]]


@dataclasses.dataclass(frozen=True)
class SplitResult:
    """Evaluation of one split (numpy)."""

    split: str
    summary: dict[str, float]  # metrics.SUMMARY_KEYS plus rollout statistics
    per_episode: dict[str, np.ndarray]  # metric name -> [N]
    submission: list[dict]  # [{instr_id, trajectory: [[viewpoint_id, heading, elevation]]}]


def evaluate_split(
    rollout_fn: RolloutFn,
    dataset: Dataset,
    split: str,
    *,
    batch_size: int,
    key: jax.Array,
    max_episodes: int | None = None,
    progress: bool = True,
) -> SplitResult:
    """Rolls `rollout_fn` out over a split in jitted batches and scores it (not jittable).

    `rollout_fn` is jitted here once; every batch has `batch_size` rows (the last one padded
    with copies of row 0 whose results are discarded), so the split compiles once.
    """
    episodes: EpisodeSet = dataset.splits[split]
    n = len(episodes) if max_episodes is None else min(len(episodes), max_episodes)
    step = jax.jit(
        lambda sim_params, batch, k: _rollout_and_score(rollout_fn, sim_params, batch, k)
    )
    per: dict[str, list[np.ndarray]] = {}
    submission: list[dict] = []
    keys = jax.random.split(key, max(1, -(-n // batch_size)))
    bar = tqdm.tqdm(range(0, n, batch_size), desc=f"eval {split}", disable=not progress, leave=False)
    for b, lo in enumerate(bar):
        rows = np.arange(lo, min(lo + batch_size, n))
        padded = np.concatenate([rows, np.zeros(batch_size - len(rows), np.int64)])
        traj, stats = step(dataset.sim_params, episodes.batch(padded), keys[b])
        stats = jax.device_get(stats)
        for name, value in stats.items():
            per.setdefault(name, []).append(np.asarray(value)[: len(rows)])
        traj = jax.tree.map(lambda x: np.asarray(x)[: len(rows)], traj)
        submission += trajectory_lib.to_submission(
            dataset.world.viewpoint_ids, [episodes.instr_ids[i] for i in rows], episodes.scan[rows], traj
        )
    per_episode = {k: np.concatenate(v) for k, v in per.items()}
    has_ref = episodes.has_reference[:n]
    summary = _summarize(per_episode, has_ref)
    return SplitResult(split=split, summary=summary, per_episode=per_episode, submission=submission)


def _rollout_and_score(rollout_fn: RolloutFn, sim_params: SimParams, batch: EpisodeBatch, key: jax.Array):
    traj, stats = rollout_fn(sim_params, batch, key)
    m = metrics_lib.batch_metrics(
        sim_params, batch.scan, traj.viewpoint, traj.mask, batch.path, batch.path_mask, batch.has_reference
    )
    stats = dict(stats)
    stats.update({f.name: getattr(m, f.name) for f in dataclasses.fields(m)})
    stats["trajectory_overflow"] = traj.overflow
    return traj, stats


def _summarize(per_episode: dict[str, np.ndarray], has_reference: np.ndarray) -> dict[str, float]:
    m = metrics_lib.EpisodeMetrics(**{f.name: per_episode[f.name] for f in dataclasses.fields(metrics_lib.EpisodeMetrics)})
    summary = metrics_lib.summarize(m, has_reference)
    summary["num_without_reference"] = int((~has_reference).sum())
    known = {f.name for f in dataclasses.fields(metrics_lib.EpisodeMetrics)}
    for name, value in per_episode.items():
        if name in known:
            continue
        value = np.asarray(value)
        if value.dtype == bool:
            summary[f"num_{name}"] = int(value.sum())  # counted events: overflows, stops
        else:
            summary[f"mean_{name}"] = float(np.mean(value)) if value.size else 0.0
    return summary


def format_table(results: dict[str, dict[str, float]]) -> str:
    """The standard VLN table (TL, NE, SR, OSR, SPL, nDTW, SDTW, CLS), one row per split."""
    cols = [("TL", "trajectory_length", 1), ("NE", "nav_error", 1), ("SR", "success_rate", 100),
            ("OSR", "oracle_success_rate", 100), ("SPL", "spl", 100), ("nDTW", "ndtw", 100),
            ("SDTW", "sdtw", 100), ("CLS", "cls", 100)]
    width = max([5] + [len(k) for k in results])
    lines = [f"{'split':<{width}} " + " ".join(f"{c:>6}" for c, _, _ in cols) + "      n"]
    for name, s in results.items():
        lines.append(f"{name:<{width}} " + " ".join(f"{s[k] * f:6.2f}" for _, k, f in cols) + f" {s['num_episodes']:6d}")
    return "\n".join(lines)


def write_result(result: SplitResult, out_dir: str | pathlib.Path, prefix: str) -> dict[str, str]:
    """Writes `<prefix>_<split>_submission.json` and `<prefix>_<split>_metrics.json`."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sub = out / f"{prefix}_{result.split}_submission.json"
    met = out / f"{prefix}_{result.split}_metrics.json"
    sub.write_text(json.dumps(result.submission))
    met.write_text(json.dumps(result.summary, indent=2, sort_keys=True))
    return {"submission": str(sub), "metrics": str(met)}


def reference_rollout_fn(kind: str, max_hops: int) -> RolloutFn:
    agent = reference_agents.ReferenceAgent.parse(kind)

    def fn(sim_params: SimParams, batch: EpisodeBatch, key: jax.Array):
        keys = jax.random.split(key, batch.scan.shape[0])
        traj, sim_state = jax.vmap(
            lambda e, k: reference_agents.rollout_reference(agent, sim_params, e, k, max_hops=max_hops)
        )(batch, keys)
        return traj, {"invalid_steps": sim_state.num_invalid_steps}

    return fn


def run_reference_agent(
    kind: str,
    *,
    data_dir: str,
    split: str,
    out: str,
    seed: int = 0,
    batch_size: int = 256,
    dataset: str = "R2R",
    connectivity_dir: str | None = None,
) -> dict[str, float]:
    """`egp agent`: rolls a reference agent out over a split and writes a submission file.

    Returns the jitted metrics' summary (the scorer gives the same numbers from the file).
    """
    data = DataConfig(data_dir=data_dir, connectivity_dir=connectivity_dir, dataset=dataset, features="none",
                      vocab=None)
    ds = load_dataset(data, [split])
    max_hops = max(ds.splits[split].max_path_len - 1, 5) + 1
    result = evaluate_split(
        reference_rollout_fn(kind, max_hops), ds, split, batch_size=batch_size, key=jax.random.key(seed)
    )
    pathlib.Path(out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(out).write_text(json.dumps(result.submission))
    return result.summary
