"""Run-level evaluation: a run folder's checkpoint on whole splits (`egp eval`), and a preset's
supervision taken as actions (`egp teacher`).

These sit above training (they restore run folders and build train states) and use split
evaluation from `egp_jax.evaluation.evaluate`, which itself knows nothing of training. Not
jittable.
"""
from __future__ import annotations

import pathlib
import warnings
from typing import Any, Sequence

from egp_jax.agent.networks import PolicyKind
from egp_jax.agent.rollout import Mode
from egp_jax.config import Config
from egp_jax.env.dataset import Dataset
from egp_jax.evaluation.evaluate import (
    decision_summary,
    evaluate_split,
    format_table,
    model_rollout_fn,
    stream_slots,
    write_result,
)
from egp_jax.training import runs
from egp_jax.training import state as state_lib

__all__ = ["evaluate_run", "evaluate_teacher"]


def evaluate_teacher(
    cfg: Config,
    dataset: Dataset,
    splits: Sequence[str],
    *,
    max_episodes: int | None = None,
    out_dir: str | pathlib.Path | None = None,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """`egp teacher`: the agent that takes its supervision's target at every decision (not jittable).

    The policy `cfg` trains, with its action space (local or global), graph, route walking and
    supervision rule, but every action is the imitation target (`Mode.TEACHER`): what a
    perfect imitator of that supervision would do. Its scores bound what training on the
    supervision can teach, and its decision statistics say whether the targets ever ask for a
    graph jump. The parameters are a fresh initialisation (seed `cfg.seed`); they matter only
    where the top-K ranker drops neighbours (`top_k` below the largest degree), which is then
    ranked by untrained logits (warned). `dataset` must hold `splits`, and `cfg` the dataset's
    vocabulary size (`egp_jax.training.state.effective_config`).

    Returns: split -> the standard summary plus `decisions` (`decision_summary`). With
    `out_dir`, writes `teacher_<name>_<split>_submission.json` / `_metrics.json` there.
    """
    top_k = cfg.rollout.top_k
    if top_k < dataset.sim_params.max_degree and cfg.agent.policy is not PolicyKind.LOCAL:
        warnings.warn(f"top_k={top_k} is below the largest degree ({dataset.sim_params.max_degree}): the teacher's "
                      f"graph keeps the neighbours an untrained ranker scores highest", stacklevel=2)
    agent = state_lib.make_agent(cfg)
    params = state_lib.fresh_train_state(cfg, dataset, None).params
    fn = model_rollout_fn(agent, cfg.rollout, params, mode=Mode.TEACHER)
    summaries = {}
    for split in splits:
        result = evaluate_split(fn, dataset, split, batch_size=cfg.eval_batch_size, key=runs.eval_key(cfg),
                                max_episodes=max_episodes, progress=progress)
        result.summary["decisions"] = decision_summary(result)
        if out_dir is not None:
            write_result(result, out_dir, f"teacher_{cfg.name}")
        summaries[split] = result.summary
    return summaries


def evaluate_run(
    run_dir: str | pathlib.Path,
    splits: str | Sequence[str] | None = None,
    checkpoint: str | int = "best",
    out_dir: str | pathlib.Path | None = None,
    devices: int | None = None,
    progress: bool = True,
) -> dict[str, dict[str, float]]:
    """`make eval`: restores a run's checkpoint and evaluates whole splits (not jittable).

    Writes `<out_dir>/<name>_step<step>_<split>_submission.json` and `..._metrics.json` (default
    `out_dir`: `<run_dir>/eval`) and prints the standard table.

    Args:
      splits: one name or several; default the run's evaluation splits.
      checkpoint: "best", "latest" or a step number (see `egp_jax.training.train.load_run`).
      devices: data-parallel devices (0 = all); default the run's.

    Returns:
      split -> summary (`egp_jax.evaluation.metrics.SUMMARY_KEYS` plus rollout statistics and
      `checkpoint_step`).
    """

    run_dir = pathlib.Path(run_dir)
    if splits is None:
        splits = list(runs.read_run_config(run_dir).data.eval_splits)
    elif isinstance(splits, str):
        splits = [splits]
    run = runs.load_run(run_dir, list(splits), checkpoint=checkpoint, devices=devices)
    cfg = run.config
    fn = model_rollout_fn(run.agent, cfg.rollout, run.train_state.params, stream_slots(cfg.eval_batch_size, run.mesh))
    key = runs.eval_key(cfg)
    out = pathlib.Path(out_dir) if out_dir is not None else run_dir / "eval"
    summaries = {}
    for split in splits:
        result = evaluate_split(
            fn, run.dataset, split, batch_size=cfg.eval_batch_size, key=key, progress=progress, mesh=run.mesh
        )
        result.summary["checkpoint_step"] = run.step
        write_result(result, out, f"{cfg.name}_step{run.step}")
        summaries[split] = result.summary
    print(f"{run_dir} ({cfg.name}), checkpoint {checkpoint!s} = step {run.step}")
    print(format_table(summaries))
    return summaries
