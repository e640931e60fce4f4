"""What the benchmark measures: its settings (`BenchSettings`: the full run and `--quick`) and the
workload its sections share (`Bench`, from `setup`: the real R2R graphs with synthetic features,
the agent and its untrained parameters). Not jittable.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from egp_jax import presets
from egp_jax.agent import rollout as rollout_lib
from egp_jax.agent.networks import Agent
from egp_jax.config import Config
from egp_jax.env.dataset import Dataset, load_dataset
from egp_jax.training import state as state_lib

__all__ = ["DEFAULT_DATA", "REPO", "Bench", "BenchSettings", "full_settings", "quick_settings", "setup"]

REPO = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_DATA = pathlib.Path(os.environ.get("EGP_SHARED_DATA", REPO.parent / "shared" / "data"))


@dataclasses.dataclass(frozen=True)
class BenchSettings:
    """What `make bench` measures and how often.

    Attributes:
      name: "full" or "quick" (a resumed run only reuses sections of the same name).
      config: the run configuration whose sizes are measured (the `r2r` preset).
      feature_size: synthetic view-feature size F (candidate inputs are F + 128).
      split: the episodes rolled out (real R2R graphs).
      rollout_batches: batch sizes of the throughput comparison.
      rollout_min_episodes: smaller batch sizes run several batches of different episodes.
      rollout_min_batches: batches of different episodes per batch size, at least (the
        streamed rollout runs them all through one batch's worth of slots).
      train_batch: batch of the train-step measurement.
      iteration_batch: batch of the full-training-iteration measurement (the original's 28).
      breakdown_batch: batch at which the pieces of a decision are timed.
      breakdown_decisions: decisions rolled out to reach a mid-episode graph for the breakdown.
      scaling_sizes: graph capacities N (E = 2N) of the scaling curves.
      scaling_batch: graphs per planner call in the scaling curves.
      matmul_size: side of the square matmul of the roofline reference.
      min_reps / max_reps: repetitions per measurement.
      budget_s: seconds after which a measurement stops repeating (past min_reps).
      measure_forward: also time the train step's forward half alone (one more compile).
      breakdown_pieces: the breakdown's pieces to time (None: all; each piece is a compile).
      preset_pair: (EGP, local) presets whose train steps the `presets` section alternates,
        on their own data (`make train`'s `synth` and its local baseline).
      preset_data_dir: their data folder instead of the presets' own.
    """

    name: str
    config: Config
    feature_size: int = 2048
    split: str = "val_unseen"
    rollout_batches: tuple[int, ...] = (1, 16, 64)
    rollout_min_episodes: int = 8
    rollout_min_batches: int = 3
    train_batch: int = 64
    iteration_batch: int = 28
    breakdown_batch: int = 16
    breakdown_decisions: int = 5
    scaling_sizes: tuple[int, ...] = (64, 128, 256, 512, 1024)
    scaling_batch: int = 8
    matmul_size: int = 2048
    min_reps: int = 3
    max_reps: int = 7
    budget_s: float = 12.0
    measure_forward: bool = True
    breakdown_pieces: tuple[str, ...] | None = None
    preset_pair: tuple[str, str] = ("synth", "synth_local")
    preset_data_dir: str | None = None


def full_settings() -> BenchSettings:
    return BenchSettings(name="full", config=presets.get("r2r"))


def quick_settings() -> BenchSettings:
    """Tiny sizes, one repetition: seconds, for the test of the harness itself."""
    tiny = presets.get("tiny")
    cfg = dataclasses.replace(tiny, rollout=dataclasses.replace(tiny.rollout, max_decisions=3))
    return BenchSettings(
        name="quick", config=cfg, feature_size=16, rollout_batches=(2,), rollout_min_episodes=2, rollout_min_batches=2,
        train_batch=2,
        iteration_batch=2, breakdown_batch=2, breakdown_decisions=2, scaling_sizes=(16,), scaling_batch=2, matmul_size=128,
        min_reps=1, max_reps=1, budget_s=0.0, measure_forward=False,
        breakdown_pieces=("observe and embed", "score the actions (planner)"), preset_pair=("tiny", "tiny_local"),
    )


@dataclasses.dataclass
class Bench:
    """What the sections share: the data, the agent, its parameters."""

    settings: BenchSettings
    cfg: Config
    dataset: Dataset
    agent: Agent
    params: Any

    @property
    def episodes(self):
        return self.dataset.splits[self.settings.split]

    def batch(self, size: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        return self.episodes.batch(np.sort(rng.choice(len(self.episodes), size=size, replace=False)))

    def train_state(self, optimizer) -> state_lib.TrainState:
        """A fresh train state at the bench's parameters (the same key every time)."""
        return state_lib.TrainState(step=jnp.zeros((), jnp.int32), params=self.params,
                                    opt_state=optimizer.init(self.params), key=jax.random.key(2))


def setup(settings: BenchSettings, data_dir: pathlib.Path) -> Bench:
    """The settings' config on the real graphs of `data_dir` with synthetic features: its
    dataset (the settings' split), agent and untrained parameters (the config's seed)."""
    cfg = settings.config
    data = dataclasses.replace(cfg.data, data_dir=str(data_dir), features="synthetic",
                               feature_size=settings.feature_size, eval_splits=(settings.split,))
    dataset = load_dataset(data, [settings.split])
    cfg = dataclasses.replace(cfg, data=data, agent=dataclasses.replace(cfg.agent, vocab_size=len(dataset.vocab)))
    agent = Agent(cfg.agent)
    episode = jax.tree.map(lambda x: x[0], dataset.splits[settings.split].batch([0]))
    params = rollout_lib.init_params(agent, cfg.rollout, dataset.sim_params, episode, jax.random.key(cfg.seed))
    return Bench(settings, cfg, dataset, agent, params)
