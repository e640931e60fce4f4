"""The training loop: a run folder trained (or resumed) step by step, evaluated and checkpointed.

`train` restores or initialises the train state (`egp_jax.training.state`), runs the jitted
step, and at its intervals logs the step metrics, evaluates the validation splits (greedy, whole
splits unless `data.max_eval_episodes`) and saves checkpoints, the latest and the best by the
score split's SPL. A run folder (default `runs/<config name>`; files in
`egp_jax.training.runs`) never loses what it has: a run is resumed from its newest intact
checkpoint and replays exactly the steps an uninterrupted run takes.
"""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from egp_jax import config as config_lib
from egp_jax.config import Config
from egp_jax.env.dataset import Dataset, load_dataset
from egp_jax.env.episodes import EpisodeSet
from egp_jax.errors import DataError
from egp_jax.evaluation import evaluate
from egp_jax.training import checkpoint as checkpoint_lib
from egp_jax.training import parallel
from egp_jax.training.runs import CONFIG_FILE, CURVES_FILE, METRICS_FILE, eval_key, read_events, read_run_config
from egp_jax.training.state import (
    StepMetrics,
    batch_indices,
    effective_config,
    fresh_train_state,
    make_agent,
    make_train_step,
)

BEST_SPLIT = "val_unseen"  # the best checkpoint is chosen by this split's SPL when it is evaluated
# Fields that may change when a run is resumed: the schedule, the hardware and how the rollout
# is computed (each choice gives the same outputs and gradients, tested), not the model, the
# data or the optimisation, which would make the resumed run a different run.
RESUMABLE_CHANGES = (
    "num_iterations", "eval_every", "log_every", "checkpoint_every", "max_checkpoints", "devices",
    "eval_batch_size", "data.max_eval_episodes", "data.eval_splits",
    "rollout.early_exit", "rollout.remat_decisions", "rollout.capacity_chunks",
)


# ---------------------------------------------------------------------------------------------
# Data (not jittable)


def synth_size_of(data_dir: str | pathlib.Path) -> str | None:
    """The generator size a synth data folder name implies (`synth` -> "default",
    `synth_small` -> "small", `synth_large` -> "large"); None for any other folder."""
    name = pathlib.Path(data_dir).name
    if name == "synth":
        return "default"
    if name.startswith("synth_") and name.removeprefix("synth_") in ("small", "default", "large"):
        return name.removeprefix("synth_")
    return None


def prepare_dataset(cfg: Config, *, generate_data: bool = True, progress: bool = True) -> Dataset:
    """Loads the train and evaluation splits, generating missing synth data first.

    Raises:
      DataError: the data folder is missing and is not a synth folder (or generation is off).
    """
    data_dir = pathlib.Path(cfg.data.data_dir)
    if not data_dir.exists():
        size = synth_size_of(data_dir)
        if size is None or not generate_data:
            raise DataError(
                f"{data_dir}: data folder not found"
                + ("" if size is None else " (generation of synth data is turned off: run `make data`)")
            )
        from egp_jax.env import synth  # only needed the first time

        print(f"generating the synth benchmark ({size}) into {data_dir}", file=sys.stderr)
        synth.generate(str(data_dir), seed=0, size=size, progress=progress)
    splits = [cfg.data.train_split, *[s for s in cfg.data.eval_splits if s != cfg.data.train_split]]
    return load_dataset(cfg.data, splits, progress=progress)


def config_differences(old: Config, new: Config) -> list[str]:
    """Dotted names of the fields whose values differ."""
    a, b = config_lib.flatten(old), config_lib.flatten(new)
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def _best_score_split(cfg: Config) -> str:
    return BEST_SPLIT if BEST_SPLIT in cfg.data.eval_splits else cfg.data.eval_splits[-1]


# ---------------------------------------------------------------------------------------------
# The loop


class _Window:
    """Step metrics between two log events (device arrays until the log fetches them)."""

    def __init__(self):
        self.metrics: list[StepMetrics] = []
        self.start = time.perf_counter()
        self.untimed = 0  # steps in `metrics` that ran before `start` (the compiling one)

    def exclude(self, since: float) -> None:
        """Leaves the time from `since` until now (a checkpoint save) out of the throughput."""
        self.start += time.perf_counter() - since

    def summary(self, batch_size: int) -> dict[str, float]:
        elapsed = max(time.perf_counter() - self.start, 1e-9)
        stacked = jax.device_get(jax.tree.map(lambda *xs: jnp.stack(xs), *self.metrics))
        out = {f.name: float(np.mean(getattr(stacked, f.name))) for f in dataclasses.fields(StepMetrics)}
        for name in ("num_graph_overflow", "num_invalid_steps"):
            out[name] = int(np.sum(getattr(stacked, name)))
        timed = max(len(self.metrics) - self.untimed, 1)
        out["episodes_per_s"] = timed * batch_size / elapsed
        out["s_per_step"] = elapsed / timed
        return out


def _evaluate(agent, cfg, train_state, dataset, mesh, key) -> dict[str, evaluate.SplitResult]:
    fn = evaluate.model_rollout_fn(
        agent, cfg.rollout, train_state.params, evaluate.stream_slots(cfg.eval_batch_size, mesh))
    return {
        split: evaluate.evaluate_split(
            fn, dataset, split, batch_size=cfg.eval_batch_size, key=key,
            max_episodes=cfg.data.max_eval_episodes, progress=False, mesh=mesh,
        )
        for split in cfg.data.eval_splits
    }


def _eval_event(step: int, elapsed: float, results: dict[str, evaluate.SplitResult]) -> dict:
    return {"event": "eval", "step": step, "time": time.time(), "elapsed_s": elapsed,
            "eval": {split: r.summary for split, r in results.items()}}


def train(
    cfg: Config,
    run_dir: str | pathlib.Path | None = None,
    resume: bool = False,
    generate_data: bool = True,
    progress: bool = True,
) -> dict:
    """Trains `cfg` into a run folder and evaluates it (not jittable); see the module docstring.

    Args:
      cfg: the run's config (a preset with overrides).
      run_dir: default `runs/<cfg.name>`.
      resume: continue from the folder's newest intact checkpoint (damaged ones are warned
        about and skipped); without a checkpoint, start afresh.
      generate_data: generate a missing synth data folder (`synth_size_of`).
      progress: show a progress bar: loss and episodes/s of the last log window, and SR and
        SPL (%) of the latest evaluation on the split that picks the best checkpoint.

    Returns:
      `{"run_dir", "step", "final": {split: summary}, "best": {"step", "score", "split"},
      "reference_random": {split: summary}, "seconds_per_step" (mean over the log windows,
      without compilation, evaluation and checkpointing), "compile_seconds", "train_seconds",
      "steps_run", "files" (the final evaluation's files), "train_state" (the final one)}`.

    Raises:
      ValueError: the folder already holds checkpoints and `resume` is off; a resumed run whose
        config differs in a field outside `RESUMABLE_CHANGES`; a batch size that does not split
        over the devices.
      DataError: see `prepare_dataset`.
    """
    run_dir = pathlib.Path(run_dir if run_dir is not None else pathlib.Path("runs") / cfg.name)
    if checkpoint_lib.has_checkpoints(run_dir) and not resume:
        raise ValueError(f"{run_dir} already holds checkpoints: pass --resume to continue it, or choose another --run")
    dataset = prepare_dataset(cfg, generate_data=generate_data, progress=progress)
    cfg = effective_config(cfg, dataset)
    config_path = run_dir / CONFIG_FILE
    if resume and config_path.is_file():
        changed = [k for k in config_differences(read_run_config(run_dir), cfg)
                   if not any(k == f or k.startswith(f + ".") for f in RESUMABLE_CHANGES)]
        if changed:
            raise ValueError(f"{config_path}: cannot resume with a different config; changed fields: {changed}")
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path.write_text(config_lib.to_json(cfg))

    mesh = parallel.make_mesh(cfg.devices)
    parallel.check_batch_size(cfg.batch_size, mesh)
    parallel.check_batch_size(cfg.eval_batch_size, mesh, "eval_batch_size")
    train_set: EpisodeSet = dataset.splits[cfg.data.train_split]
    num_train = len(train_set) if cfg.data.max_train_episodes is None else min(len(train_set), cfg.data.max_train_episodes)
    agent = make_agent(cfg)
    train_state = fresh_train_state(cfg, dataset, mesh)
    sim_params = parallel.replicate(dataset.sim_params, mesh)
    key = eval_key(cfg)
    score_split = _best_score_split(cfg)

    events_path = run_dir / METRICS_FILE
    ckpts = checkpoint_lib.RunCheckpoints(run_dir, cfg.max_checkpoints)
    best = {"step": None, "score": -math.inf, "split": score_split}
    start = 0
    if resume:
        restored = ckpts.latest.restore_newest(train_state)
        if restored is None:
            print(f"{run_dir}: no intact checkpoint to resume from; starting at step 0", file=sys.stderr)
        else:
            train_state, start = restored.tree, restored.step
        for step in reversed(ckpts.best.steps()):
            problem, info = checkpoint_lib.verify(ckpts.best.step_dir(step))
            if problem is None and step <= start:
                best = {"step": step, "score": float(info["score"]), "split": score_split}
                break
    # The log replays from the restored step: events after it belong to the lost part of the run.
    kept = [e for e in read_events(events_path) if e["step"] <= start]
    events_path.write_text("".join(json.dumps(e, sort_keys=True) + "\n" for e in kept))

    step_fn = make_train_step(agent, cfg.rollout, cfg.optim, mesh)
    postfix: dict[str, str] = {}  # loss, episodes/s, and the latest SR / SPL on the score split
    bar = tqdm.tqdm(total=cfg.num_iterations, initial=start, desc=f"train {cfg.name}", disable=not progress,
                    dynamic_ncols=True)
    t0 = time.perf_counter()
    window = _Window()
    compile_s = None
    last_results: dict[str, evaluate.SplitResult] | None = None

    def log(event: dict) -> None:
        with events_path.open("a") as f:
            f.write(json.dumps(event, sort_keys=True) + "\n")

    try:
        for step in range(start, cfg.num_iterations):
            idx = batch_indices(cfg.seed, step, num_train, cfg.batch_size)
            batch = parallel.shard_batch(train_set.batch(idx), mesh)
            train_state, metrics = step_fn(train_state, sim_params, batch)
            window.metrics.append(metrics)
            done = step + 1
            if compile_s is None:
                jax.block_until_ready(metrics)
                compile_s = time.perf_counter() - window.start
                window.start, window.untimed = time.perf_counter(), len(window.metrics)  # throughput excludes the compile
                log({"event": "compile", "step": done, "time": time.time(), "compile_s": compile_s})
            bar.update(1)
            if window.metrics and (done % cfg.log_every == 0 or done == cfg.num_iterations):
                summary = window.summary(cfg.batch_size)
                log({"event": "train", "step": done, "time": time.time(), "elapsed_s": time.perf_counter() - t0, **summary})
                postfix.update(loss=f"{summary['loss']:.3f}", eps=f"{summary['episodes_per_s']:.1f}")
                bar.set_postfix(postfix)
                window = _Window()
            if done % cfg.eval_every == 0 or done == cfg.num_iterations:
                since = time.perf_counter()
                last_results = _evaluate(agent, cfg, train_state, dataset, mesh, key)
                log(_eval_event(done, time.perf_counter() - t0, last_results))
                s = last_results[score_split].summary
                postfix.update(SR=f"{100 * s['success_rate']:.1f}", SPL=f"{100 * s['spl']:.1f}")
                bar.set_postfix(postfix)
                if s["spl"] > best["score"]:
                    ckpts.best.save(done, train_state, {"score": s["spl"], "split": score_split, "time": time.time()})
                    best = {"step": done, "score": s["spl"], "split": score_split}
                window.exclude(since)  # evaluation time is not training throughput
            if done % cfg.checkpoint_every == 0 or done == cfg.num_iterations:
                since = time.perf_counter()
                ckpts.latest.save(done, train_state, {"time": time.time()})
                window.exclude(since)
    finally:
        bar.close()
        ckpts.close()
    train_seconds = time.perf_counter() - t0

    if last_results is None:  # resumed at the end: evaluate what was restored
        last_results = _evaluate(agent, cfg, train_state, dataset, mesh, key)
    files = {}
    for split, result in last_results.items():
        files[split] = evaluate.write_result(result, run_dir / "eval", "final")
    reference = _reference_results(cfg, dataset, key)
    from egp_jax import viz  # matplotlib is imported only to draw

    viz.plot_learning_curves(events_path, run_dir / CURVES_FILE)
    final = {split: r.summary for split, r in last_results.items()}
    table = {**final, **{f"random:{k}": v for k, v in reference.items()}}
    print(f"\n{cfg.name}: step {int(train_state.step)}, best {score_split} SPL {best['score']:.3f} at step {best['step']}")
    print(evaluate.format_table(table))
    steps_run = cfg.num_iterations - start
    train_events = [e for e in read_events(events_path) if e.get("event") == "train"]
    return {
        "run_dir": str(run_dir),
        "step": int(train_state.step),
        "final": final,
        "best": best,
        "reference_random": reference,
        "seconds_per_step": float(np.mean([e["s_per_step"] for e in train_events])) if train_events else None,
        "compile_seconds": compile_s,
        "train_seconds": train_seconds,
        "steps_run": steps_run,
        "files": files,
        "train_state": train_state,
    }


def _reference_results(cfg: Config, dataset: Dataset, key: jax.Array) -> dict[str, dict[str, float]]:
    """The random reference agent on the evaluation splits, for comparison in the final table."""
    out = {}
    for split in cfg.data.eval_splits:
        max_hops = max(dataset.splits[split].max_path_len - 1, 5) + 1
        fn = evaluate.reference_rollout_fn("random", max_hops)
        out[split] = evaluate.evaluate_split(
            fn, dataset, split, batch_size=cfg.eval_batch_size, key=key, max_episodes=cfg.data.max_eval_episodes,
            progress=False,
        ).summary
    return out
