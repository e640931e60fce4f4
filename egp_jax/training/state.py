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
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from egp_jax.agent import rollout
from egp_jax.agent.networks import Agent
from egp_jax.agent.rollout import Mode, RolloutConfig
from egp_jax.compiled import per_model_cache
from egp_jax.config import Config, OptimConfig
from egp_jax.env.dataset import Dataset
from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.world import SimParams
from egp_jax.training import parallel

Params = Any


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
    key, rollout_key = jax.random.split(train_state.key)

    def loss_fn(params):
        out = rollout.rollout(agent, params, rollout_config, sim_params, batch, rollout_key, Mode.SAMPLE)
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
    return new_state, metrics


def make_train_step(
    agent: Agent, rollout_config: RolloutConfig, optim: OptimConfig, mesh: jax.sharding.Mesh | None = None,
):
    """`train_step` jitted, `(train_state, sim_params, batch) -> (train_state, metrics)`.

    With a mesh: the state and the world tables replicated, the batch sharded along its
    leading axis (`egp_jax.training.parallel`), the new state replicated. The jitted function is cached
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


def effective_config(cfg: Config, dataset: Dataset) -> Config:
    """`cfg` with the agent's vocabulary size set to the data's."""
    return dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, vocab_size=len(dataset.vocab)))


def fresh_train_state(cfg: Config, dataset: Dataset, mesh: jax.sharding.Mesh) -> TrainState:
    """The initial TrainState of `cfg` on `dataset`'s shapes, placed on `mesh`: where training
    starts, and the target a checkpoint is restored against."""
    agent = make_agent(cfg)
    episode = jax.tree.map(lambda x: x[0], next(iter(dataset.splits.values())).batch([0]))
    return init_train_state(agent, cfg.rollout, cfg.optim, dataset.sim_params, episode, jax.random.key(cfg.seed), mesh)
