"""Imitation learning of the EGP (and local) agent: the jitted train step and the training loop.

Training follows the paper (section 3, "Supervising imitation learning" and "Training
objective") and docs/design.md: student forcing (actions sampled from the policy, `Mode.SAMPLE`),
cross-entropy of the policy against the supervision target chosen inside the rollout
(`config.rollout.supervision`), masked after each episode ends (`rollout.imitation_loss`), and
Adam after gradient clipping by global norm. The whole step (rollout, targets, loss, gradient,
update) is one jitted function, `train_step`; the local baseline agent trains through the same
step and loop.

Reproducibility: the episodes of step `s` depend only on `(seed, s)` (`batch_indices`: one
permutation per epoch drawn from `(seed, epoch)`), and the rollout key of step `s` is split from
the key carried in the `TrainState`. A run resumed from its checkpoint at step `s` therefore
replays exactly the steps an uninterrupted run takes.

A run folder (default `runs/<config name>`) holds `config.json` (the effective config, with the
vocabulary size of the data), `metrics.jsonl` (one JSON object per log or evaluation event),
the orbax checkpoints (`checkpoints/`: the latest `max_checkpoints`; `checkpoints_best/`: the
best by validation SPL), `learning_curves.png`, and `eval/` with the final submission and
metrics files of every evaluation split.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
import sys
import time
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tqdm
from flax import struct

from egp_jax import checkpoint as checkpoint_lib
from egp_jax import config as config_lib
from egp_jax import evaluate, parallel, rollout
from egp_jax.runs import CONFIG_FILE, CURVES_FILE, METRICS_FILE, read_events, read_run_config
from egp_jax.agent import Agent
from egp_jax.config import Config, OptimConfig
from egp_jax.data import Dataset, load_dataset
from egp_jax.episodes import EpisodeBatch, EpisodeSet
from egp_jax.errors import DataError
from egp_jax.rollout import Mode, RolloutConfig
from egp_jax.world import SimParams

Params = Any
BEST_SPLIT = "val_unseen"  # the best checkpoint is chosen by this split's SPL when it is evaluated
# Fields that may change when a run is resumed: the schedule, the hardware and how the rollout
# is computed (each choice gives the same outputs and gradients, tested), not the model, the
# data or the optimisation, which would make the resumed run a different run.
RESUMABLE_CHANGES = (
    "num_iterations", "eval_every", "log_every", "checkpoint_every", "max_checkpoints", "devices",
    "eval_batch_size", "data.max_eval_episodes", "data.eval_splits",
    "rollout.early_exit", "rollout.remat_decisions", "rollout.capacity_chunks",
)


@struct.dataclass
class TrainState:
    """Everything a train step reads and writes; what a checkpoint holds."""

    step: jax.Array  # [] int32 updates applied so far
    params: Params  # the agent's parameter tree
    opt_state: optax.OptState  # optax chain state (clipping, Adam moments)
    key: jax.Array  # [] PRNG key from which the next step's rollout key is split


@struct.dataclass
class StepMetrics:
    """What one train step reports (device arrays; fetched only when logged)."""

    loss: jax.Array  # [] float32 mean cross-entropy over active decisions
    grad_norm: jax.Array  # [] float32 global norm before clipping
    target_accuracy: jax.Array  # [] float32 active decisions where the policy's argmax is the target
    decisions_per_episode: jax.Array  # [] float32 mean active decisions
    num_graph_overflow: jax.Array  # [] int32 episodes whose graph dropped a node or edge
    num_invalid_steps: jax.Array  # [] int32 simulator steps refused (must stay 0)


def make_agent(cfg: Config) -> Agent:
    return Agent(cfg.agent)


def make_optimizer(optim: OptimConfig) -> optax.GradientTransformation:
    """Gradient clipping by global norm (when `grad_clip_norm > 0`), then Adam (AdamW with
    decoupled weight decay when `weight_decay > 0`)."""
    adam = (
        optax.adamw(optim.learning_rate, weight_decay=optim.weight_decay)
        if optim.weight_decay > 0 else optax.adam(optim.learning_rate)
    )
    if optim.grad_clip_norm > 0:
        return optax.chain(optax.clip_by_global_norm(optim.grad_clip_norm), adam)
    return adam


def batch_indices(seed: int, step: int, num_episodes: int, batch_size: int) -> np.ndarray:
    """[batch_size] int64 episode rows of train step `step` (not jittable).

    The stream of episodes is the concatenation of epochs, epoch `e` being a permutation drawn
    from `(seed, e)`; step `s` takes entries `s * batch_size ...` of that stream, so it depends on
    nothing but its arguments.
    """
    if num_episodes < 1:
        raise ValueError("batch_indices needs at least one episode")
    pos = np.int64(step) * batch_size + np.arange(batch_size, dtype=np.int64)
    epochs = pos // num_episodes
    out = np.empty(batch_size, np.int64)
    for epoch in np.unique(epochs):
        rows = epochs == epoch
        out[rows] = _epoch_permutation(seed, int(epoch), num_episodes)[pos[rows] % num_episodes]
    return out


@functools.lru_cache(maxsize=4)
def _epoch_permutation(seed: int, epoch: int, num_episodes: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(num_episodes)


def _init_state(
    agent: Agent, rollout_config: RolloutConfig, optimizer: optax.GradientTransformation,
    sim_params: SimParams, episode: EpisodeBatch, key: jax.Array,
) -> TrainState:
    init_key, train_key = jax.random.split(key)
    params = rollout.init_params(agent, rollout_config, sim_params, episode, init_key)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=optimizer.init(params), key=train_key)


def init_train_state(
    agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig, sim_params: SimParams,
    episode: EpisodeBatch, key: jax.Array, mesh: jax.sharding.Mesh | None = None,
) -> TrainState:
    """A fresh TrainState (jitted init), replicated over `mesh` when given.

    Args:
      episode: one unbatched episode giving the input shapes.
      key: the run's root key; the parameters and the step keys are split from it.
    """
    return _jitted_init(agent, rollout_config, optim, mesh)(sim_params, episode, key)


@functools.lru_cache(maxsize=None)
def _jitted_init(agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig, mesh):
    # Cached on the (hashable) model description, so repeated runs in one process compile once.
    out_shardings = None if mesh is None else parallel.replicated_sharding(mesh)
    fn = functools.partial(_init_state, agent, rollout_config, make_optimizer(optim))
    return jax.jit(fn, out_shardings=out_shardings)


def train_step(
    agent: Agent, rollout_config: RolloutConfig, optimizer: optax.GradientTransformation,
    train_state: TrainState, sim_params: SimParams, batch: EpisodeBatch,
) -> tuple[TrainState, StepMetrics]:
    """One update: student-forced rollout, imitation loss, gradient, optax update. Jittable
    with `agent`, `rollout_config`, `optimizer` bound (see `make_train_step`)."""
    key, rollout_key = jax.random.split(train_state.key)

    def loss_fn(params):
        out = rollout.rollout(agent, params, rollout_config, sim_params, batch, rollout_key, Mode.SAMPLE)
        return rollout.imitation_loss(out), out

    (loss, out), grads = jax.value_and_grad(loss_fn, has_aux=True)(train_state.params)
    updates, opt_state = optimizer.update(grads, train_state.opt_state, train_state.params)
    params = optax.apply_updates(train_state.params, updates)
    active = out.active.astype(jnp.float32)
    hit = (jnp.argmax(out.logits, axis=-1) == out.target).astype(jnp.float32)
    metrics = StepMetrics(
        loss=loss,
        grad_norm=optax.tree.norm(grads),
        target_accuracy=jnp.sum(hit * active) / jnp.maximum(jnp.sum(active), 1.0),
        decisions_per_episode=jnp.mean(jnp.sum(active, axis=1)),
        num_graph_overflow=jnp.sum(out.graph_overflow.astype(jnp.int32)),
        num_invalid_steps=jnp.sum(out.num_invalid_steps),
    )
    new_state = TrainState(step=train_state.step + 1, params=params, opt_state=opt_state, key=key)
    return new_state, metrics


def make_train_step(
    agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig, mesh: jax.sharding.Mesh | None = None,
):
    """`train_step` jitted, `(train_state, sim_params, batch) -> (train_state, metrics)`.

    With a mesh: the state and the world tables replicated, the batch sharded along its
    leading axis (`egp_jax.parallel`), the new state replicated. The jitted function is cached
    on its (hashable) arguments, so every run of one model in a process shares one compile.
    """
    return _jitted_train_step(agent, rollout_config, optim, mesh)


@functools.lru_cache(maxsize=None)
def _jitted_train_step(agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig, mesh):
    fn = functools.partial(train_step, agent, rollout_config, make_optimizer(optim))
    if mesh is None:
        return jax.jit(fn)
    rep, shard = parallel.replicated_sharding(mesh), parallel.batch_sharding(mesh)
    return jax.jit(fn, in_shardings=(rep, rep, shard), out_shardings=(rep, rep))


def enable_compilation_cache(cache_dir: str | pathlib.Path) -> None:
    """Turns on JAX's persistent compilation cache in `cache_dir` (not jittable).

    The rollout's compile takes tens of seconds on a CPU; with the cache, a resumed run, an
    evaluation or a second process compiling the same program loads it from disk instead.
    Call before the first compile of the process.
    """
    pathlib.Path(cache_dir).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache_dir))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


# ---------------------------------------------------------------------------------------------
# Data and run folders (not jittable)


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
        from egp_jax import synth  # only needed the first time

        print(f"generating the synth benchmark ({size}) into {data_dir}", file=sys.stderr)
        synth.generate(str(data_dir), seed=0, size=size, progress=progress)
    splits = [cfg.data.train_split, *[s for s in cfg.data.eval_splits if s != cfg.data.train_split]]
    return load_dataset(cfg.data, splits, progress=progress)


def effective_config(cfg: Config, dataset: Dataset) -> Config:
    """`cfg` with the agent's vocabulary size set to the data's."""
    return dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, vocab_size=len(dataset.vocab)))


def config_differences(old: Config, new: Config) -> list[str]:
    """Dotted names of the fields whose values differ."""
    a, b = config_lib.flatten(old), config_lib.flatten(new)
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def eval_key(cfg: Config) -> jax.Array:
    """The key of a run's evaluations (the same at every evaluation, so they are comparable)."""
    return jax.random.fold_in(jax.random.key(cfg.seed), 1)


def _best_score_split(cfg: Config) -> str:
    return BEST_SPLIT if BEST_SPLIT in cfg.data.eval_splits else cfg.data.eval_splits[-1]


class LoadedRun(NamedTuple):
    """A run folder's config, data, agent and restored train state (see `load_run`)."""

    config: Config
    dataset: Dataset
    agent: Agent
    train_state: TrainState
    step: int
    mesh: jax.sharding.Mesh


def fresh_train_state(cfg: Config, dataset: Dataset, mesh: jax.sharding.Mesh) -> TrainState:
    """The initial TrainState of `cfg` on `dataset`'s shapes, placed on `mesh`: where training
    starts, and the target a checkpoint is restored against."""
    agent = make_agent(cfg)
    episode = jax.tree.map(lambda x: x[0], next(iter(dataset.splits.values())).batch([0]))
    return init_train_state(agent, cfg.rollout, cfg.optim, dataset.sim_params, episode, jax.random.key(cfg.seed), mesh)


def load_run(
    run_dir: str | pathlib.Path, splits: list[str], checkpoint: str | int = "best", devices: int | None = None,
) -> LoadedRun:
    """Reads a run folder's config, loads `splits` and restores a checkpoint (not jittable).

    Args:
      checkpoint: "best" (falls back to the latest, with a warning, when the run has none),
        "latest", or a step number.
      devices: data-parallel devices; None takes the run's config.

    Raises:
      FileNotFoundError: not a run folder. ValueError: no intact checkpoint of that kind.
      DataError: the data no longer matches the run (another vocabulary).
    """
    run_dir = pathlib.Path(run_dir)
    cfg = read_run_config(run_dir)
    if devices is not None:
        cfg = dataclasses.replace(cfg, devices=devices)
    dataset = load_dataset(cfg.data, list(splits))
    if len(dataset.vocab) != cfg.agent.vocab_size:
        raise DataError(
            f"{cfg.data.data_dir}: vocabulary has {len(dataset.vocab)} words, the run {run_dir} was trained "
            f"with {cfg.agent.vocab_size}"
        )
    mesh = parallel.make_mesh(cfg.devices)
    target = fresh_train_state(cfg, dataset, mesh)
    ckpts = checkpoint_lib.RunCheckpoints(run_dir, cfg.max_checkpoints)
    try:
        restored = None
        if checkpoint == "best":
            restored = ckpts.best.restore_newest(target)
            if restored is None:
                warnings.warn(f"{run_dir}: no intact best checkpoint; using the latest", checkpoint_lib.CheckpointWarning)
        if restored is None and checkpoint in ("best", "latest"):
            restored = ckpts.latest.restore_newest(target)
        elif checkpoint not in ("best", "latest"):
            try:
                step = int(checkpoint)
            except ValueError:
                raise ValueError(f"checkpoint must be 'best', 'latest' or a step number, got {checkpoint!r}") from None
            if step not in ckpts.latest.steps():
                raise ValueError(f"{ckpts.latest.directory}: no checkpoint at step {step} (have {ckpts.latest.steps()})")
            restored = ckpts.latest.restore(step, target)
    finally:
        ckpts.close()
    if restored is None:
        raise ValueError(f"{run_dir}: no intact checkpoint to restore")
    return LoadedRun(cfg, dataset, make_agent(cfg), restored.tree, restored.step, mesh)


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
