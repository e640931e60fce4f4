"""The training loop: a run folder trained (or resumed) step by step, evaluated and checkpointed.

`train` restores or initialises the train state (`egp_jax.training.state`), runs the jitted
step, and at its intervals logs the step metrics, evaluates the validation splits (greedy, whole
splits unless `data.max_eval_episodes`) and saves checkpoints, the latest and the best by the
score split's `select_metric` (SPL unless the config says otherwise). A run folder (default
`runs/<config name>`; files in `egp_jax.training.runs`) never loses what it has:

* a folder that holds a run is trained only with `resume` (continue it) or `restart` (move the
  old run aside into `restarted/<time>/` inside the folder, deleting nothing, and start over);
* a run is resumed from its newest intact checkpoint and replays exactly the steps an
  uninterrupted run takes; when it has checkpoints and none restores, `resume` raises
  `RunFolderError` naming each step and why, and changes nothing;
* config.json and the cut-back log are written atomically, the log is fsynced before every
  checkpoint, and a log line that is not an event is kept aside (`metrics.bad.jsonl`), never
  silently dropped;
* the log's scalars are also TensorBoard event files in `tensorboard/`, rewritten from the log
  at every start (`egp_jax.training.tensorboard`).

Several processes (`egp_jax.training.distributed`): every process runs `train` alike, feeds its
own rows of each batch and takes part in every checkpoint; process 0 alone writes the folder's
files and prints, and each process evaluates whole splits on its own devices.
"""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from egp_jax import config as config_lib
from egp_jax import fileio, provenance
from egp_jax.config import Config
from egp_jax.env.dataset import SYNTH_INCOMPLETE_MARKER, Dataset, load_dataset
from egp_jax.env.episodes import EpisodeSet
from egp_jax.errors import DataError, RunFolderError
from egp_jax.evaluation import evaluate
from egp_jax.training import checkpoint as checkpoint_lib
from egp_jax import parallel
from egp_jax.training import distributed, tensorboard
from egp_jax.training.runs import (
    BAD_LINES_FILE,
    CONFIG_FILE,
        METRICS_FILE,
    RESTARTED_DIR,
    eval_key,
    read_events,
    read_run_config,
    run_files,
    scan_events,
)
from egp_jax.training.state import (
    StepMetrics,
    TrainState,
    batch_indices,
    effective_config,
    fresh_train_state,
    make_agent,
    make_compacting_train_step,
)


__all__ = [
    "BEST_SPLIT", "SELECT_METRICS", "RESUMABLE_CHANGES", "synth_size_of", "prepare_dataset",
    "training_splits", "config_differences", "train", "move_run_aside",
]

BEST_SPLIT = "val_unseen"  # the best checkpoint is chosen on this split when it is evaluated
SELECT_METRICS = config_lib.SELECT_METRICS  # the valid `Config.select_metric`s and their printed names
# Fields that may change when a run is resumed: the schedule, the hardware and how the rollout
# is computed (`config.RUN_SETTINGS`), not the model, the data or the optimisation, which would
# make the resumed run a different run.
RESUMABLE_CHANGES = config_lib.RUN_SETTINGS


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
    interrupted = (data_dir / SYNTH_INCOMPLETE_MARKER).is_file()
    if not data_dir.exists() or (interrupted and synth_size_of(data_dir) is not None and generate_data):
        size = synth_size_of(data_dir)
        if size is None or not generate_data:
            raise DataError(
                f"{data_dir}: data folder not found"
                + ("" if size is None else " (generation of synth data is turned off: run `make data`)")
            )
        from egp_jax.env import synth  # only needed the first time

        print(f"generating the synth benchmark ({size}) into {data_dir}", file=sys.stderr)
        synth.generate(str(data_dir), seed=0, size=size, progress=progress)
    return load_dataset(cfg.data, training_splits(cfg), progress=progress)


def training_splits(cfg: Config) -> list[str]:
    """The splits a training run loads: the train split, then the evaluation splits. Their scans
    together set the world's shapes (`SimParams`: scans, the largest degree and so the graph's
    capacity), so a program that must be training's own (e.g. a step timed apart from the run)
    loads the same ones."""
    return [cfg.data.train_split, *[s for s in cfg.data.eval_splits if s != cfg.data.train_split]]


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
    # Several processes: each one evaluates whole splits on its own devices (one process: as is).
    params, mesh = parallel.process_local(train_state.params, mesh), parallel.local_mesh(mesh)
    fn = evaluate.model_rollout_fn(agent, cfg.rollout, params, evaluate.stream_slots(cfg.eval_batch_size, mesh))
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
    restart: bool = False,
) -> dict:
    """Trains `cfg` into a run folder and evaluates it (not jittable); see the module docstring.

    Args:
      cfg: the run's config (a preset with overrides).
      run_dir: default `runs/<cfg.name>`.
      resume: continue from the folder's newest intact checkpoint (damaged ones are warned
        about and skipped); a folder without any checkpoint starts at step 0.
      restart: move the folder's run (config, log, checkpoints, evaluations) aside into
        `restarted/<UTC time>/` inside it, then start afresh.
      generate_data: generate a missing synth data folder (`synth_size_of`).
      progress: show a progress bar: loss and episodes/s of the last log window, and SR and
        SPL (%) of the latest evaluation on the split that picks the best checkpoint.

    Returns:
      `{"run_dir", "step", "final": {split: summary}, "best": {"step", "score", "split"},
      "reference_random": {split: summary}, "seconds_per_step" (mean over the log windows,
      without compilation, evaluation and checkpointing), "compile_seconds", "train_seconds",
      "steps_run", "files" (the final evaluation's files), "train_state" (the final one)}`.

    Raises:
      RunFolderError: the folder holds a run and neither `resume` nor `restart` is on; `resume`
        finds checkpoints and none restores (each step named with its problem; nothing is
        changed); a resumed run whose config differs in a field outside `RESUMABLE_CHANGES`.
      ValueError: an invalid config (`Config.validate`); a batch size that does not split over
        the devices.
      DataError: see `prepare_dataset`.
    """
    cfg.validate()
    run_dir = pathlib.Path(run_dir if run_dir is not None else pathlib.Path("runs") / cfg.name)
    if resume and restart:
        raise ValueError("resume and restart exclude each other")
    cfg, dataset = _open_run(cfg, run_dir, resume, restart, generate_data, progress)
    mesh = parallel.make_mesh(cfg.devices)
    parallel.check_batch_size(cfg.batch_size, mesh)
    parallel.check_batch_size(cfg.eval_batch_size, mesh, "eval_batch_size")
    primary = distributed.is_primary()  # the process that writes the folder (the only one, mostly)
    distributed.barrier("egp_jax:train:opened")  # every process read the folder before it changes
    if restart and primary:
        moved = move_run_aside(run_dir)
        if moved is not None:
            print(f"{run_dir}: the previous run was moved to {moved}", file=sys.stderr)
    train_state, start, best = _restore(cfg, dataset, run_dir, mesh, resume)
    distributed.barrier("egp_jax:train:restored")
    # Nothing was written so far: the folder is changed only once the run can go on.
    if primary:
        run_dir.mkdir(parents=True, exist_ok=True)
        for tmp in fileio.stale_temporaries(run_dir):  # a killed write's temporary file, never a whole one
            tmp.unlink()
        fileio.atomic_write_text(run_dir / CONFIG_FILE, config_lib.to_json(cfg))
        _cut_log(run_dir, start)
    ckpts = checkpoint_lib.RunCheckpoints(run_dir, cfg.max_checkpoints)
    if start > 0:
        ckpts.best.drop_after(start)  # the lost part of the run's best, which the replay recomputes
    hooks = _Hooks(cfg, dataset, run_dir, ckpts, mesh, make_agent(cfg), best, start, progress)
    hooks.log({"event": "start", "step": start, "resumed": bool(resume and start > 0), **provenance.provenance()})
    try:
        train_state = _step_loop(cfg, dataset, mesh, train_state, start, hooks)
    finally:
        hooks.close()
    return _finish(cfg, dataset, run_dir, mesh, train_state, start, hooks)


def _open_run(cfg: Config, run_dir: pathlib.Path, resume: bool, restart: bool, generate_data: bool,
              progress: bool) -> tuple[Config, Dataset]:
    """Checks the run folder against `cfg` and loads the data; writes nothing."""
    found = run_files(run_dir)
    if found and not (resume or restart):
        raise RunFolderError(
            f"{run_dir} already holds a run ({', '.join(found)}): pass --resume to continue it, --restart to move "
            "it aside and start over, or choose another --run")
    with distributed.primary_first("egp_jax:train:data"):  # process 0 generates missing synth data
        dataset = prepare_dataset(cfg, generate_data=generate_data, progress=progress and distributed.is_primary())
    cfg = effective_config(cfg, dataset)
    config_path = run_dir / CONFIG_FILE
    if resume and config_path.is_file():
        changed = [k for k in config_differences(read_run_config(run_dir), cfg)
                   if not config_lib.covers(RESUMABLE_CHANGES, k)]
        if changed:
            raise RunFolderError(f"{config_path}: cannot resume with a different config; changed fields: {changed}")
    return cfg, dataset


def move_run_aside(run_dir: pathlib.Path) -> pathlib.Path | None:
    """Moves every file of a run folder but earlier restarts into `restarted/<UTC time>/` inside
    it (nothing is deleted); returns that folder, or None when there was nothing to move."""
    entries = [p for p in run_dir.iterdir() if p.name != RESTARTED_DIR] if run_dir.is_dir() else []
    if not entries:
        return None
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target = run_dir / RESTARTED_DIR / stamp
    n = 1
    while target.exists():
        n += 1
        target = run_dir / RESTARTED_DIR / f"{stamp}-{n}"
    target.mkdir(parents=True)
    for p in entries:
        p.rename(target / p.name)
    return target


def _restore(cfg: Config, dataset: Dataset, run_dir: pathlib.Path, mesh: jax.sharding.Mesh,
             resume: bool) -> tuple[TrainState, int, dict]:
    """The train state to start from (the newest intact checkpoint when resuming), its step and
    the best evaluation so far. Reads only.

    Raises:
      RunFolderError: resuming, the folder holds checkpoints and none of the latest restores.
    """
    train_state = fresh_train_state(cfg, dataset, mesh)
    best = {"step": None, "score": -math.inf, "split": _best_score_split(cfg)}
    if not resume:
        return train_state, 0, best
    found = checkpoint_lib.checkpoint_steps(run_dir)
    if not found:
        return train_state, 0, best  # nothing saved yet: the run starts (again) at step 0
    problems: list[str] = []
    restored = None
    if checkpoint_lib.LATEST_DIR in found:  # opened only where it exists: a refusal creates nothing
        latest = checkpoint_lib.CheckpointStore(run_dir / checkpoint_lib.LATEST_DIR, cfg.max_checkpoints)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", checkpoint_lib.CheckpointWarning)  # reported below, all at once
                restored = latest.restore_newest(train_state, problems)
        finally:
            latest.close()
    else:
        problems.append(f"{checkpoint_lib.LATEST_DIR}/ holds no step (only {checkpoint_lib.BEST_DIR}/ does)")
    if restored is None:
        raise RunFolderError(
            f"{run_dir}: cannot resume: no checkpoint restores ({'; '.join(problems)}). Nothing was changed; "
            f"--restart moves this run aside into {run_dir / RESTARTED_DIR} and starts over")
    for step in reversed(found.get(checkpoint_lib.BEST_DIR, [])):
        problem, info = checkpoint_lib.verify(run_dir / checkpoint_lib.BEST_DIR / str(step))
        if problem is None and step <= restored.step:
            best = {"step": step, "score": float(info["score"]), "split": best["split"]}
            break
    for problem in problems:
        print(f"{run_dir}: skipping a checkpoint that does not restore: {problem}", file=sys.stderr)
    return restored.tree, restored.step, best


def _cut_log(run_dir: pathlib.Path, start: int) -> None:
    """Cuts `metrics.jsonl` back to the events at or before `start` (what follows belongs to the
    lost part of the run, which is replayed), atomically; lines that are not events are
    appended to `metrics.bad.jsonl` with their line numbers and reported."""
    events_path = run_dir / METRICS_FILE
    events, bad = scan_events(events_path)
    if bad:
        with open(run_dir / BAD_LINES_FILE, "a", encoding="utf-8") as f:
            for number, line in bad:
                f.write(json.dumps({"file": METRICS_FILE, "line": number, "text": line, "found": provenance.timestamp()})
                        + "\n")
        print(f"{events_path}: {len(bad)} line(s) that are not events (torn writes; lines "
              f"{', '.join(str(n) for n, _ in bad)}) kept aside in {run_dir / BAD_LINES_FILE}", file=sys.stderr)
    kept = [e for e in events if e["step"] <= start]
    if kept == events and not bad and events_path.is_file():
        return
    if not kept and not events_path.is_file():
        return
    fileio.atomic_write_text(events_path, "".join(json.dumps(e, sort_keys=True) + "\n" for e in kept))


def _step_loop(cfg: Config, dataset: Dataset, mesh: jax.sharding.Mesh, train_state: TrainState, start: int,
               hooks: "_Hooks") -> TrainState:
    """The jitted steps from `start` to `cfg.num_iterations`, each followed by the hooks."""
    train_set: EpisodeSet = dataset.splits[cfg.data.train_split]
    num_train = len(train_set) if cfg.data.max_train_episodes is None else min(
        len(train_set), cfg.data.max_train_episodes)
    sim_params = parallel.replicate(dataset.sim_params, mesh)
    step_fn = hooks.step_fn = make_compacting_train_step(hooks.agent, cfg.rollout, cfg.optim, mesh)
    rows = parallel.process_rows(cfg.batch_size, mesh)  # this process's rows of each batch (all, on one process)
    for step in range(start, cfg.num_iterations):
        indices = batch_indices(cfg.seed, step, num_train, cfg.batch_size)[rows]
        batch = parallel.shard_process_batch(train_set.batch(indices), mesh, cfg.batch_size)
        train_state, metrics = step_fn(train_state, sim_params, batch)
        hooks.after_step(step + 1, train_state, metrics)
    return train_state


class _Hooks:
    """What runs between steps: compile timing, log windows, evaluations and the best checkpoint,
    the latest checkpoints, the progress bar."""

    def __init__(self, cfg: Config, dataset: Dataset, run_dir: pathlib.Path, ckpts: checkpoint_lib.RunCheckpoints,
                 mesh: jax.sharding.Mesh, agent, best: dict, start: int, progress: bool):
        self.cfg, self.dataset, self.ckpts, self.mesh, self.agent, self.best = cfg, dataset, ckpts, mesh, agent, best
        self.events_path = run_dir / METRICS_FILE
        self.primary = distributed.is_primary()  # the other processes log nothing
        # The log's scalars for TensorBoard, its files rewritten from the log (cut back to `start`).
        self.board = tensorboard.EventWriter(run_dir / tensorboard.TENSORBOARD_DIR, read_events(self.events_path)) \
            if self.primary else None
        self.key = eval_key(cfg)
        self.bar = tqdm.tqdm(total=cfg.num_iterations, initial=start, desc=f"train {cfg.name}",
                             disable=not (progress and self.primary), dynamic_ncols=True)
        self.postfix: dict[str, str] = {}  # loss, episodes/s, and the latest SR / SPL on the score split
        self.t0 = time.perf_counter()
        self.window = _Window()
        self.compile_s: float | None = None
        self.last_results: dict[str, evaluate.SplitResult] | None = None
        self.step_fn = None  # the train step (`_step_loop`): its compaction counters go into the train events

    def log(self, event: dict) -> None:
        if not self.primary:
            return
        fileio.append_line(self.events_path, json.dumps(event, sort_keys=True))
        self.board.write(event)

    def after_step(self, done: int, train_state: TrainState, metrics: StepMetrics) -> None:
        cfg, window = self.cfg, self.window
        window.metrics.append(metrics)
        if self.compile_s is None:
            jax.block_until_ready(metrics)
            self.compile_s = time.perf_counter() - window.start
            window.start, window.untimed = time.perf_counter(), len(window.metrics)  # throughput excludes the compile
            self.log({"event": "compile", "step": done, "time": time.time(), "compile_s": self.compile_s})
        if self.step_fn is not None:
            window.start += self.step_fn.take_compile_seconds()  # so do later compacted variants' compiles
        self.bar.update(1)
        last = done == cfg.num_iterations
        if window.metrics and (done % cfg.log_every == 0 or last):
            self.end_window(done)
        if done % cfg.eval_every == 0 or last:
            self.evaluate(done, train_state)
        if done % cfg.checkpoint_every == 0 or last:
            since = time.perf_counter()
            fileio.fsync_path(self.events_path)  # the log up to `done` is durable before the checkpoint
            self.ckpts.latest.save(done, train_state, {"time": time.time()})
            self.window.exclude(since)

    def end_window(self, done: int) -> None:
        summary = self.window.summary(self.cfg.batch_size)
        self.log({"event": "train", "step": done, "time": time.time(), "elapsed_s": time.perf_counter() - self.t0,
                  "learning_rate": self.cfg.optim.learning_rate,  # constant (`state.make_optimizer`)
                  **summary, **(self.step_fn.log_fields() if self.step_fn is not None else {})})
        self.postfix.update(loss=f"{summary['loss']:.3f}", eps=f"{summary['episodes_per_s']:.1f}")
        self.bar.set_postfix(self.postfix)
        self.window = _Window()

    def evaluate(self, done: int, train_state: TrainState) -> None:
        """Evaluates the validation splits; a new best score-split `select_metric` saves the best
        checkpoint."""
        since = time.perf_counter()
        self.last_results = _evaluate(self.agent, self.cfg, train_state, self.dataset, self.mesh, self.key)
        self.log(_eval_event(done, time.perf_counter() - self.t0, self.last_results))
        split = self.best["split"]
        s = self.last_results[split].summary
        self.postfix.update(SR=f"{100 * s['success_rate']:.1f}", SPL=f"{100 * s['spl']:.1f}")
        self.bar.set_postfix(self.postfix)
        metric = self.cfg.select_metric
        if distributed.primary_decides(s[metric] > self.best["score"]):  # every process saves, or none
            fileio.fsync_path(self.events_path)
            self.ckpts.best.save(done, train_state, {"score": s[metric], "metric": metric, "split": split,
                                                     "time": time.time()})
            self.best = {"step": done, "score": s[metric], "split": split}
        self.window.exclude(since)  # evaluation time is not training throughput

    def close(self) -> None:
        self.bar.close()
        if self.board is not None:
            self.board.close()
        self.ckpts.close()


def _finish(cfg: Config, dataset: Dataset, run_dir: pathlib.Path, mesh: jax.sharding.Mesh, train_state: TrainState,
            start: int, hooks: _Hooks) -> dict:
    """The final evaluation's files, the random reference and the summary (the caller draws the
    learning curves: `egp_jax.viz.plot_learning_curves`, as the CLI does)."""
    train_seconds = time.perf_counter() - hooks.t0
    last_results = hooks.last_results
    if last_results is None:  # resumed at the end: evaluate what was restored
        last_results = _evaluate(hooks.agent, cfg, train_state, dataset, mesh, hooks.key)
    files = {split: evaluate.write_result(result, run_dir / "eval", "final")
             for split, result in last_results.items()} if hooks.primary else {}
    reference = _reference_results(cfg, dataset, hooks.key)
    final = {split: r.summary for split, r in last_results.items()}
    table = {**final, **{f"random:{k}": v for k, v in reference.items()}}
    best = hooks.best
    if hooks.primary:
        print(f"\n{cfg.name}: step {int(train_state.step)}, best {best['split']} "
              f"{SELECT_METRICS[cfg.select_metric]} {best['score']:.3f} at step {best['step']}")
        print(evaluate.format_table(table))
    train_events = [e for e in read_events(hooks.events_path) if e.get("event") == "train"]
    return {
        "run_dir": str(run_dir),
        "step": int(train_state.step),
        "final": final,
        "best": best,
        "reference_random": reference,
        "seconds_per_step": float(np.mean([e["s_per_step"] for e in train_events])) if train_events else None,
        "compile_seconds": hooks.compile_s,
        "train_seconds": train_seconds,
        "steps_run": cfg.num_iterations - start,
        "files": files,
        "train_state": train_state,
    }


def _reference_results(cfg: Config, dataset: Dataset, key: jax.Array) -> dict[str, dict[str, float]]:
    """The random reference agent on the evaluation splits, for comparison in the final table."""
    out = {}
    for split in cfg.data.eval_splits:
        max_hops = evaluate.reference_scan_hops(dataset.splits[split])
        fn = evaluate.reference_rollout_fn("random", max_hops)
        out[split] = evaluate.evaluate_split(
            fn, dataset, split, batch_size=cfg.eval_batch_size, key=key, max_episodes=cfg.data.max_eval_episodes,
            progress=False,
        ).summary
    return out
