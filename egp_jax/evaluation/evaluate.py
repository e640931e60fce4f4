"""Batched evaluation: jitted rollouts over whole splits, metrics, submission files.

`evaluate_split` is the one loop every evaluation goes through (reference agents and trained
models alike): fixed-size jitted batches (the last one padded and masked, so one compile serves
the split), the jitted metrics, and the submission entries that the offline scorer accepts.

A rollout function is either a plain function (compiled once per function object) or a
`jax.tree_util.Partial` whose bound arguments are arrays, such as `model_rollout_fn`'s
parameters: those are traced, so evaluating new parameters reuses the compiled rollout.
`evaluate_run` restores a run folder's checkpoint and evaluates whole splits (`make eval`).
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from egp_jax import fileio, parallel
from egp_jax.agent import rollout
from egp_jax.agent.networks import Agent
from egp_jax.agent.rollout import Mode, RolloutConfig
from egp_jax.compiled import per_model_cache
from egp_jax.env import trajectory as trajectory_lib
from egp_jax.env.dataset import DataConfig, Dataset, load_dataset
from egp_jax.env.episodes import EpisodeBatch, EpisodeSet
from egp_jax.env.trajectory import Trajectory
from egp_jax.env.world import SimParams
from egp_jax.evaluation import metrics as metrics_lib
from egp_jax.evaluation import reference_agents

__all__ = [
    "EPISODES_PER_SLOT", "decision_statistics", "decision_summary", "evaluate_split",
    "format_table", "model_rollout_fn", "reference_rollout_fn", "reference_scan_hops",
    "RolloutFn", "run_reference_agent", "SplitResult", "stream_slots", "write_result",
]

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
    mesh: jax.sharding.Mesh | None = None,
    all_instructions: bool = False,
) -> SplitResult:
    """Rolls `rollout_fn` out over a split in jitted batches and scores it (not jittable).

    Every episode is rolled out and written to the submission; the summary averages over the
    episodes the official evaluation scores (`EpisodeSet.scored`: on R2R the first three
    instructions of each path, so real val_seen counts 1,020 of its 1,021), or over all of them
    with `all_instructions`; `num_unscored` says how many were left out.

    Every batch has `batch_size` rows (the last one padded with copies of row 0 whose results
    are discarded), so the split compiles once; see the module docstring for what is traced.

    Args:
      max_episodes: evaluate the first `max_episodes` episodes only.
      mesh: data-parallel evaluation: batches sharded over its devices, the rollout function's
        arrays and the world tables replicated; `batch_size` must split over the devices.
    """
    episodes: EpisodeSet = dataset.splits[split]
    n = len(episodes) if max_episodes is None else min(len(episodes), max_episodes)
    sim_params = dataset.sim_params
    if mesh is not None:
        parallel.check_batch_size(batch_size, mesh, "eval batch_size")
        sim_params = parallel.replicate(sim_params, mesh)
        if isinstance(rollout_fn, jax.tree_util.Partial):
            rollout_fn = parallel.replicate(rollout_fn, mesh)
    per: dict[str, list[np.ndarray]] = {}
    submission: list[dict] = []
    keys = jax.random.split(key, max(1, -(-n // batch_size)))
    bar = tqdm.tqdm(range(0, n, batch_size), desc=f"eval {split}", disable=not progress, leave=False)
    for b, lo in enumerate(bar):
        rows = np.arange(lo, min(lo + batch_size, n))
        padded = np.concatenate([rows, np.zeros(batch_size - len(rows), np.int64)])
        batch = episodes.batch(padded)
        if mesh is not None:
            batch = parallel.shard_batch(batch, mesh)
        traj, stats = _score_batch(rollout_fn, sim_params, batch, keys[b])
        stats = jax.device_get(stats)
        for name, value in stats.items():
            per.setdefault(name, []).append(np.asarray(value)[: len(rows)])
        traj = jax.tree.map(lambda x: np.asarray(x)[: len(rows)], traj)
        submission += trajectory_lib.to_submission(
            dataset.world.viewpoint_ids, [episodes.instr_ids[i] for i in rows], episodes.scan[rows], traj
        )
    per_episode = {k: np.concatenate(v) for k, v in per.items()}
    summary = _summarize(per_episode, episodes.has_reference[:n], None if all_instructions else episodes.scored[:n])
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


_score_traced = jax.jit(_rollout_and_score)  # rollout_fn is a Partial: its arrays are traced
_score_static = jax.jit(_rollout_and_score, static_argnums=0)  # a plain function: part of the cache key


def _score_batch(rollout_fn: RolloutFn, sim_params: SimParams, batch: EpisodeBatch, key: jax.Array):
    fn = _score_traced if isinstance(rollout_fn, jax.tree_util.Partial) else _score_static
    return fn(rollout_fn, sim_params, batch, key)


def _summarize(per_episode: dict[str, np.ndarray], has_reference: np.ndarray,
               scored: np.ndarray | None = None) -> dict[str, float]:
    m = metrics_lib.EpisodeMetrics(**{f.name: per_episode[f.name] for f in dataclasses.fields(metrics_lib.EpisodeMetrics)})
    scored = np.ones_like(has_reference) if scored is None else scored
    summary = metrics_lib.summarize(m, has_reference & scored)
    summary["num_without_reference"] = int((~has_reference).sum())
    summary["num_unscored"] = int((~scored).sum())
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
    fileio.atomic_write_text(sub, json.dumps(result.submission))
    fileio.atomic_write_text(met, json.dumps(result.summary, indent=2, sort_keys=True))
    return {"submission": str(sub), "metrics": str(met)}


def reference_scan_hops(episodes: EpisodeSet, num_hops: int = reference_agents.RANDOM_HOPS) -> int:
    """The hops a reference agent's scan needs on a split: room for its longest reference path
    (the shortest agent walks it) and for a walk of `num_hops`, plus the final stop."""
    return max(episodes.max_path_len - 1, num_hops) + 1


@per_model_cache()
def reference_rollout_fn(kind: str, max_hops: int, num_hops: int = reference_agents.RANDOM_HOPS) -> RolloutFn:
    """A reference agent as a `RolloutFn` (one function object per arguments: compiled once).

    `num_hops` is the length of the random and blind walks (the R2R paper's 5 by default); the
    scan runs `max_hops + 1` hops, so for those walks `max_hops` must be at least `num_hops`.
    """
    agent = reference_agents.ReferenceAgent.parse(kind)
    walks = (reference_agents.ReferenceAgent.RANDOM, reference_agents.ReferenceAgent.BLIND)
    if agent in walks and not 1 <= num_hops <= max_hops:
        raise ValueError(f"num_hops must be in [1, max_hops={max_hops}], got {num_hops}")

    def fn(sim_params: SimParams, batch: EpisodeBatch, key: jax.Array):
        keys = jax.random.split(key, batch.scan.shape[0])
        traj, sim_state = jax.vmap(
            lambda e, k: reference_agents.rollout_reference(agent, sim_params, e, k, max_hops=max_hops,
                                                            num_hops=num_hops)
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
    num_hops: int = reference_agents.RANDOM_HOPS,
    max_episodes: int | None = None,
    vocab: str | None = None,
) -> dict[str, float]:
    """`egp agent`: rolls a reference agent out over a split and writes a submission file.

    `num_hops`: the random and blind walks' length; `max_episodes`: the split's first episodes
    only (file order); `vocab`: the vocabulary file when the data folder has none and no train
    split to build one from (the agents read no instruction, but episodes are tokenized).
    Returns the jitted metrics' summary (the scorer gives the same numbers from the file).
    """
    data = DataConfig(data_dir=data_dir, connectivity_dir=connectivity_dir, dataset=dataset, features="none",
                      vocab=vocab)
    ds = load_dataset(data, [split])
    max_hops = reference_scan_hops(ds.splits[split], num_hops)
    result = evaluate_split(
        reference_rollout_fn(kind, max_hops, num_hops), ds, split, batch_size=batch_size, key=jax.random.key(seed),
        max_episodes=max_episodes,
    )
    pathlib.Path(out).parent.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write_text(out, json.dumps(result.submission))
    return result.summary


# Greedy model evaluation streams each batch through this many times fewer slots
# (`rollout.rollout_stream`): a slot starts the batch's next episode as soon as its own ends.
EPISODES_PER_SLOT = 4


def stream_slots(batch_size: int, mesh: jax.sharding.Mesh | None) -> int | None:
    """Slots for streaming a model's evaluation batches; None (the batched rollout) on a mesh of
    several devices, each of which takes a fixed shard of the batch."""
    if mesh is not None and mesh.size > 1:
        return None
    return max(1, batch_size // EPISODES_PER_SLOT)


def decision_statistics(out: rollout.RolloutOutput) -> dict[str, jax.Array]:
    """Per episode [B]: how the agent used its global action space (jittable).

    `moves`: decisions that did not STOP; `jumps`: moves of more than one hop (a graph jump to
    a node not adjacent to the agent); `backtracks`: moves to a node that entered the graph at
    an earlier decision (an option passed up before, or, for the local agent, a visited
    neighbour); `jumped`: the episode made at least one jump; `target_jumps`: decisions whose
    supervision target (at the states the agent reached) was a jump. Where the rollout trains a top-K
    ranker (`RolloutConfig.ranker_loss`), also `ranker_targets`: decisions whose one-hop
    (local baseline's) target is a neighbour, and `ranker_dropped`: those whose target neighbour
    the expansion left out of the graph.
    """
    moves = out.active & ~out.stop
    steps = jnp.arange(out.active.shape[1], dtype=jnp.int32)[None, :]
    jumps = moves & (out.route_hops > 1)
    count = lambda x: jnp.sum(x.astype(jnp.int32), axis=1)  # noqa: E731
    return {
        "moves": count(moves), "jumps": count(jumps), "backtracks": count(moves & (out.action_added < steps)),
        "jumped": jnp.any(jumps, axis=1),
    } | ({} if out.target_hops is None else {
        "target_jumps": count(out.active & (out.target_hops > 1)),
    }) | ({} if out.ranker is None else {
        "ranker_targets": count(out.active & (out.ranker.target < out.ranker.logits.shape[-1] - 1)),
        "ranker_dropped": count(out.active & ~out.ranker.in_graph),
    })


@per_model_cache()
def _model_rollout(agent: Agent, rollout_config: RolloutConfig, num_slots: int | None, mode: Mode = Mode.ARGMAX):
    """One function object per (agent, rollout config, slots, mode), so that jit caches hit across calls."""

    def fn(params: Any, sim_params: SimParams, batch: EpisodeBatch, key: jax.Array):
        if num_slots is None:
            out = rollout.rollout(agent, params, rollout_config, sim_params, batch, key, mode)
        else:
            out = rollout.rollout_stream(agent, params, rollout_config, sim_params, batch, key, num_slots)
        stats = {
            "graph_overflow": out.graph_overflow,
            "stopped": out.stopped,
            "invalid_steps": out.num_invalid_steps,
            "decisions": jnp.sum(out.active.astype(jnp.int32), axis=1),
            "graph_nodes": jnp.max(out.num_nodes, axis=1),
            **decision_statistics(out),
        }
        return out.trajectory, stats

    return fn


def model_rollout_fn(agent: Agent, rollout_config: RolloutConfig, params: Any, num_slots: int | None = None,
                     mode: Mode = Mode.ARGMAX) -> RolloutFn:
    """A trained agent's greedy (`Mode.ARGMAX`) rollout as a `RolloutFn` for `evaluate_split`
    (or, with `mode=Mode.TEACHER`, its supervision's; see `evaluate_teacher`).

    Its statistics: `graph_overflow`, `stopped` and `jumped` (counted), `invalid_steps`,
    `decisions`, `graph_nodes`, `moves`, `jumps` and `backtracks` (averaged) per episode, and
    the top-K ranker's counts where it has one (`decision_statistics`). `params` are traced, not compiled in. With
    `num_slots`, each batch is streamed through that many slots (`rollout.rollout_stream`: the
    same results, less work when episodes end at different decisions; see `stream_slots`;
    greedy rollouts only).
    """
    if num_slots is not None and mode is not Mode.ARGMAX:
        raise ValueError(f"a streamed rollout is greedy only, got mode {mode.value!r}")
    return jax.tree_util.Partial(_model_rollout(agent, rollout_config, num_slots, mode), params)


def decision_summary(result: SplitResult) -> dict[str, float | int | None]:
    """How an agent moved over a split, from a model rollout's per-episode statistics
    (`decision_statistics`): decisions per episode, the shares of moves that were jumps (more
    than one hop) and backtracks (to a node that entered the graph earlier), the episodes with a
    jump and their SR against the others', graph overflows, the share of decisions whose
    supervision target was a jump, and the top-K ranker's dropped share where it has one."""
    per = result.per_episode
    moves, jumps, backtracks = (np.asarray(per[k], np.float64) for k in ("moves", "jumps", "backtracks"))
    jumped = np.asarray(per["jumped"], bool)
    success = np.asarray(per["success"], np.float64)
    total_moves = max(moves.sum(), 1.0)
    return {
        "decisions_per_episode": float(np.mean(per["decisions"])),
        "jump_share_of_moves": float(jumps.sum() / total_moves),
        "backtrack_share_of_moves": float(backtracks.sum() / total_moves),
        "episodes_with_jump": float(jumped.mean()),
        "sr_with_jump": float(success[jumped].mean()) if jumped.any() else None,
        "sr_without_jump": float(success[~jumped].mean()) if (~jumped).any() else None,
        "graph_overflows": int(np.sum(per["graph_overflow"])),
    } | ({} if "target_jumps" not in per else {
        # How often the supervision, at the states this agent reached, asked for a jump.
        "target_jump_share_of_decisions": float(np.sum(per["target_jumps"]) / max(np.sum(per["decisions"]), 1)),
    }) | ({} if "ranker_targets" not in per else {
        # Decisions whose reference neighbour (the local baseline's target) top-K left out.
        "ranker_dropped_share": float(np.sum(per["ranker_dropped"]) / max(np.sum(per["ranker_targets"]), 1)),
    })
