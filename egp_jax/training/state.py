"""The learning step of the EGP (and local) agent: train state, optimiser, batches, jitted step.

Training follows the paper (section 3, "Supervising imitation learning" and "Training
objective") and docs/design.md: student forcing (actions sampled from the policy, `Mode.SAMPLE`),
cross-entropy of the policy against the supervision target chosen inside the rollout
(`config.rollout.supervision`), masked after each episode ends (`rollout.imitation_loss`; an EGP
agent whose top-K drops candidates also trains that ranking, `RolloutConfig.ranker_loss`), and
Adam after gradient clipping by global norm. The whole step (rollout, targets, loss, gradient,
update) is one jitted function, `train_step`; the local baseline agent trains through the same
step.

Reproducibility: the episodes of step `s` depend only on `(seed, s)` (`batch_indices`: one
permutation per epoch drawn from `(seed, epoch)`), and the rollout key of step `s` is split from
the key carried in the `TrainState`. A run resumed from its checkpoint at step `s` therefore
replays exactly the steps an uninterrupted run takes (`egp_jax.training.train`).

Batch compaction (`ExecutionConfig.compaction`, `CompactingTrainStep`): the same step, its later
decision groups run on the episodes still running only, in one of a few compiled variants
chosen on the host; a step whose running episodes do not fit its variant runs again, wider, so
every step computes what `train_step` computes.
"""
from __future__ import annotations

import collections
import dataclasses
import functools
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from egp_jax.agent import rollout
from egp_jax.agent.networks import Agent, Params
from egp_jax.agent.rollout import Compaction, CompactionReport, Mode, RolloutConfig
from egp_jax.compiled import per_model_cache
from egp_jax.config import Config, OptimConfig
from egp_jax.env.dataset import Dataset
from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.world import SimParams
from egp_jax import parallel


__all__ = [
    "TrainState", "StepMetrics", "make_agent", "make_optimizer", "batch_indices", "init_train_state",
    "train_step", "compacted_train_step", "make_train_step", "make_compacting_train_step",
    "CompactingTrainStep", "effective_config", "fresh_train_state",
]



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
    ranker_loss: jax.Array  # [] float32 the top-K ranker's cross-entropy (0 where it is not trained)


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


@per_model_cache()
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
    new_state, metrics, _ = compacted_train_step(agent, rollout_config, optimizer, None, train_state, sim_params, batch)
    return new_state, metrics


def compacted_train_step(
    agent: Agent, rollout_config: RolloutConfig, optimizer: optax.GradientTransformation,
    compaction: Compaction | None, train_state: TrainState, sim_params: SimParams, batch: EpisodeBatch,
) -> tuple[TrainState, StepMetrics, CompactionReport | None]:
    """`train_step` with its rollout compacted by `compaction` (`rollout.Compaction`; None:
    not compacted, no report). The state and metrics are `train_step`'s unless the report's
    `overflow` is set. Jittable with the first four arguments bound."""
    key, rollout_key = jax.random.split(train_state.key)

    def loss_fn(params):
        out = rollout.rollout(agent, params, rollout_config, sim_params, batch, rollout_key, Mode.SAMPLE, compaction)
        weight = rollout_config.ranker_weight(agent.config.policy, sim_params.max_degree)
        return rollout.imitation_loss(out, weight), out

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
        ranker_loss=rollout.ranker_loss(out),
    )
    new_state = TrainState(step=train_state.step + 1, params=params, opt_state=opt_state, key=key)
    return new_state, metrics, out.compaction


def make_train_step(
    agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig, mesh: jax.sharding.Mesh | None = None,
):
    """`train_step` jitted, `(train_state, sim_params, batch) -> (train_state, metrics)`.

    With a mesh: the state and the world tables replicated, the batch sharded along its
    leading axis (`egp_jax.parallel`), the new state replicated. The jitted function is cached
    on its (hashable) arguments, so every run of one model in a process shares one compile.
    """
    return _jitted_train_step(agent, rollout_config, optim, mesh)


@per_model_cache()
def _jitted_train_step(agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig, mesh):
    fn = functools.partial(train_step, agent, rollout_config, make_optimizer(optim))
    if mesh is None:
        return jax.jit(fn)
    rep, shard = parallel.replicated_sharding(mesh), parallel.batch_sharding(mesh)
    return jax.jit(fn, in_shardings=(rep, rep, shard), out_shardings=(rep, rep))


def make_compacting_train_step(
    agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig, mesh: jax.sharding.Mesh | None = None,
) -> "CompactingTrainStep":
    """The train step as training runs it: `make_train_step`'s, compacted where
    `rollout_config.execution.compaction` is on (`CompactingTrainStep`); the same call, the same results."""
    return CompactingTrainStep(agent, rollout_config, optim, mesh)


class CompactingTrainStep:
    """`make_train_step`'s step, `(train_state, sim_params, batch) -> (train_state, metrics)`,
    with batch compaction (`rollout.Compaction`) where `rollout_config.execution.compaction` is on and
    the rollout compacts (`rollout.compacts`); otherwise it is `make_train_step`'s program.

    Each step runs one compiled variant: the rows each decision group holds per block of the
    batch (one block per device of `mesh`, so that compaction never moves an episode between
    devices). The variant is chosen on the host from the running episodes of the last `window`
    steps (every step's program reports them, exactly): each group gets the most any of those
    steps had, rounded up to a ladder of `ladder` sizes per block. A variant costs a compile of
    the whole step (minutes on a 2-core CPU, the savings of hundreds of steps), so one is
    compiled only while fewer than `max_variants` are, and only where it scans at least
    `min_saving` fewer node slots (`weights`) than the cheapest compiled variant that covers the
    same counts; otherwise that one runs. The first `min_history` steps run the uncompacted
    variant (every group holds the whole batch).

    A step whose running episodes exceed its variant's rows (its program flags it) runs again
    from the same state, batch and key with the narrowest compiled variant that must fit (the
    counts up to the overflowing group are exact, and no later group runs more episodes), at
    worst the uncompacted one, so every step returns what `train_step` returns (tested).
    The call waits for each step's report (a host sync per step).

    Counters: `steps`, `reruns`, `variant_steps` (steps run per variant, re-runs included),
    `compile_s`; `log_fields` gives them for the training log.
    """

    def __init__(self, agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig,
                 mesh: jax.sharding.Mesh | None = None, *, window: int = 50, min_history: int = 50,
                 ladder: int = 8, max_variants: int = 4, min_saving: float = 0.2):
        self.agent, self.rollout_config, self.optim, self.mesh = agent, rollout_config, optim, mesh
        self.shards = 1 if mesh is None else int(mesh.devices.size)
        self.window, self.min_history, self.ladder = window, min_history, ladder
        self.max_variants, self.min_saving = max_variants, min_saving
        self.history: collections.deque[np.ndarray] = collections.deque(maxlen=window)
        self.programs: dict[Compaction, Any] = {}
        self.steps = self.reruns = 0
        self.variant_steps: collections.Counter[Compaction] = collections.Counter()
        self.compile_s = 0.0
        self._extra_compile_s = 0.0  # compiles after the first one, not yet taken by `take_compile_seconds`
        self._window_active = self._window_scanned = 0.0
        self._plain = None

    def enabled(self, sim_params: SimParams) -> bool:
        """Whether steps are compacted: the config asks for it and its rollout compacts."""
        return self.rollout_config.execution.compaction and rollout.compacts(self.agent, self.rollout_config, sim_params)

    def __call__(self, train_state: TrainState, sim_params: SimParams, batch: EpisodeBatch
                 ) -> tuple[TrainState, StepMetrics]:
        if not self.enabled(sim_params):
            if self._plain is None:
                self._plain = make_train_step(self.agent, self.rollout_config, self.optim, self.mesh)
            return self._plain(train_state, sim_params, batch)
        batch_size = int(batch.scan.shape[0])
        weights = self.weights(sim_params)
        plan = self.choose(batch_size, weights)
        args = (train_state, sim_params, batch)
        while True:
            new_state, metrics, report = self._program(plan, args)(*args)
            running, overflow = (np.asarray(x) for x in jax.device_get((report.running, report.overflow)))
            self.variant_steps[plan] += 1
            self._window_scanned += plan.scanned(self.rollout_config, sim_params.max_degree)
            if not overflow:
                break
            self.reruns += 1
            plan = self._covering(batch_size, self._must_fit(plan, running), weights)
        self.record(running)
        self.steps += 1
        self._window_active += float(metrics.decisions_per_episode) * batch_size
        return new_state, metrics

    # -- variant choice ---------------------------------------------------------------------

    def full(self, batch_size: int, groups: int) -> Compaction:
        """The uncompacted variant: every group holds the whole batch."""
        return Compaction((batch_size // self.shards,) * groups, self.shards)

    def weights(self, sim_params: SimParams) -> tuple[int, ...]:
        """The node slots one row scans in each decision group (decisions times the graph's
        slots): what a variant is costed by, since the planner, the known routes and the
        supervision grow with the slots (a row of the last group costs the most)."""
        return tuple((end - first) * nodes for first, end, nodes, _ in
                     self.rollout_config.decision_chunks(sim_params.max_degree))

    def _cost(self, plan: Compaction, weights: tuple[int, ...]) -> int:
        return sum(r * w for r, w in zip(plan.rows, weights))

    def rung(self, count: int, block: int) -> int:
        """`count` rows rounded up to the ladder of sizes per block: `block * k / ladder` rows,
        rounded up, for k = 1 ... `ladder`."""
        return min(s for s in (math.ceil(block * k / self.ladder) for k in range(1, self.ladder + 1)) if s >= count)

    def record(self, running) -> None:
        """Adds a step's running episodes per group ([G], most of one block) to the history the
        variants are chosen from."""
        self.history.append(np.asarray(running))

    def choose(self, batch_size: int, weights: tuple[int, ...]) -> Compaction:
        """The variant of the next step for a batch of `batch_size` and decision groups of
        `weights` (`weights`; see the class docstring)."""
        if len(self.history) < self.min_history:
            return self.full(batch_size, len(weights))
        block = batch_size // self.shards
        need = np.max(np.stack(list(self.history)), axis=0)
        wanted = Compaction(tuple([block] + [self.rung(int(c), block) for c in need[1:]]), self.shards)
        covering = self._covering(batch_size, wanted.rows, weights)
        if wanted in self.programs or len(self.programs) >= self.max_variants:
            return covering
        saves = self._cost(wanted, weights) <= (1.0 - self.min_saving) * self._cost(covering, weights)
        return wanted if saves else covering

    def _must_fit(self, plan: Compaction, running: np.ndarray) -> tuple[int, ...]:
        """Rows per group that the step `plan` overflowed must fit: its exact counts up to the
        first overflowing group, that group's count for every later one."""
        over = next(g for g, (c, r) in enumerate(zip(running, plan.rows)) if c > r)
        return tuple(int(max(r, running[g] if g < over else running[over])) for g, r in enumerate(plan.rows))

    def _covering(self, batch_size: int, rows: tuple[int, ...], weights: tuple[int, ...]) -> Compaction:
        """The cheapest compiled variant whose every group holds at least `rows` (the
        uncompacted one where none is compiled)."""
        fits = [c for c in self.programs if all(a >= b for a, b in zip(c.rows, rows))]
        return min(fits, key=lambda c: self._cost(c, weights)) if fits else self.full(batch_size, len(rows))

    def _program(self, plan: Compaction, args: tuple):
        if plan not in self.programs:
            since = time.perf_counter()
            jitted = _jitted_compacted_step(self.agent, self.rollout_config, self.optim, self.mesh, plan)
            self.programs[plan] = jitted.lower(*args).compile()
            seconds = time.perf_counter() - since
            if len(self.programs) > 1:
                self._extra_compile_s += seconds
            self.compile_s += seconds
        return self.programs[plan]

    # -- reporting --------------------------------------------------------------------------

    def take_compile_seconds(self) -> float:
        """Seconds spent compiling variants after the first one since the last call (what a
        throughput measurement leaves out, as it leaves out the first compile)."""
        out, self._extra_compile_s = self._extra_compile_s, 0.0
        return out

    def log_fields(self) -> dict[str, Any]:
        """The counters for a training log event: the variants run so far (rows per block of
        each group, and steps), re-runs, and the fraction of the decisions scanned since the
        last call that belong to running episodes. Empty where steps are not compacted."""
        if not self.variant_steps:
            return {}
        scanned, active = self._window_scanned, self._window_active
        self._window_scanned = self._window_active = 0.0
        return {
            "compaction_variants": {",".join(map(str, c.rows)): n for c, n in sorted(self.variant_steps.items(),
                                                                                   key=lambda kv: kv[0].rows)},
            "compaction_reruns": self.reruns,
            "compaction_rerun_rate": self.reruns / max(self.steps, 1),
            "compaction_compile_s": self.compile_s,
            "running_decisions": active / scanned if scanned else None,
        }


@per_model_cache()
def _jitted_compacted_step(agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig, mesh,
                           compaction: Compaction):
    fn = functools.partial(compacted_train_step, agent, rollout_config, make_optimizer(optim), compaction)
    if mesh is None:
        return jax.jit(fn)
    rep, shard = parallel.replicated_sharding(mesh), parallel.batch_sharding(mesh)
    return jax.jit(fn, in_shardings=(rep, rep, shard), out_shardings=(rep, rep, rep))


def effective_config(cfg: Config, dataset: Dataset) -> Config:
    """`cfg` with the agent's vocabulary size set to the data's."""
    return dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, vocab_size=len(dataset.vocab)))


def fresh_train_state(cfg: Config, dataset: Dataset, mesh: jax.sharding.Mesh) -> TrainState:
    """The initial TrainState of `cfg` on `dataset`'s shapes, placed on `mesh`: where training
    starts, and the target a checkpoint is restored against."""
    agent = make_agent(cfg)
    episode = jax.tree.map(lambda x: x[0], next(iter(dataset.splits.values())).batch([0]))
    return init_train_state(agent, cfg.rollout, cfg.optim, dataset.sim_params, episode, jax.random.key(cfg.seed), mesh)
