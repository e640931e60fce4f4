"""A config's train step as training runs it, built to be measured apart from a training run:
the one builder that the benchmark (`experiments.bench`, a preset's step) and the results runner
(`experiments.results.runner`, a row's step side by side with the reference's) share.

Not jittable (it loads data, restores checkpoints and builds programs).
"""
from __future__ import annotations

import pathlib
from typing import Callable, NamedTuple

import jax

from egp_jax.agent.networks import Agent
from egp_jax.config import Config
from egp_jax.env.episodes import EpisodeBatch
from egp_jax.env.world import SimParams
from egp_jax import parallel
from egp_jax.training import runs, train
from egp_jax.training import state as state_lib

__all__ = ["TrainStep", "build_train_step"]


class TrainStep(NamedTuple):
    """A config's jitted train step and what it runs on (see `build_train_step`)."""

    cfg: Config  # the effective config: the vocabulary's size from the data (a run folder's own)
    agent: Agent
    sim_params: SimParams  # the world tables, replicated over `mesh` where there is one
    state: state_lib.TrainState  # untrained, or a run folder's latest checkpoint
    step_fn: Callable  # (state, sim_params, batch) -> (state, metrics), jitted
    batch: Callable[[int], EpisodeBatch]  # training step k -> its batch, sharded over `mesh` where there is one
    mesh: jax.sharding.Mesh | None


def build_train_step(cfg: Config, run_dir: pathlib.Path | None = None, on_mesh: bool = False) -> TrainStep:
    """`cfg`'s train step on its data (synth data is generated when missing), with the batch that
    training draws at each step (`state.batch_indices`).

    The step is training's own jitted function (`state.make_train_step`, cached on the agent,
    configs and mesh): no new compile when the same model trained in this process.

    Args:
      cfg: the run's config.
      run_dir: a run folder whose latest checkpoint gives the config, the parameters and the
        data (training's splits, so that the world, and with it the step's program, is
        training's; the run's mesh, as `runs.load_run` restores it). Where it has none (not a
        run folder, no intact checkpoint), `cfg`'s fresh state.
      on_mesh: the fresh state, world tables and batches on `cfg.devices`' data-parallel mesh,
        as training places them; off, on the default device, without shardings.
    """
    loaded = None
    if run_dir is not None:
        try:
            loaded = runs.load_run(run_dir, train.training_splits(cfg), checkpoint="latest")
        except (FileNotFoundError, ValueError):
            pass
    if loaded is not None:
        cfg, dataset, state, mesh = loaded.config, loaded.dataset, loaded.train_state, loaded.mesh
    else:
        dataset = train.prepare_dataset(cfg, progress=False)
        cfg = state_lib.effective_config(cfg, dataset)
        mesh = parallel.make_mesh(cfg.devices) if on_mesh else None
        state = state_lib.fresh_train_state(cfg, dataset, mesh)
    agent = state_lib.make_agent(cfg)
    split = dataset.splits[cfg.data.train_split]

    def batch(step: int) -> EpisodeBatch:
        episodes = split.batch(state_lib.batch_indices(cfg.seed, step, len(split), cfg.batch_size))
        return episodes if mesh is None else parallel.shard_batch(episodes, mesh)

    sim_params = dataset.sim_params if mesh is None else parallel.replicate(dataset.sim_params, mesh)
    return TrainStep(cfg, agent, sim_params, state, state_lib.make_train_step(agent, cfg.rollout, cfg.optim, mesh),
                     batch, mesh)
