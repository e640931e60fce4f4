"""Assembles a dataset (world, features, vocabulary, episode splits) from a `DataConfig`.

The same path serves the real R2R/R4R data and the generated benchmark, since both are in the
real file formats. Not jittable; `Dataset.sim_params` is the jittable part.
"""
from __future__ import annotations

import dataclasses
import logging
import pathlib
from typing import Sequence

from egp_jax.env import episodes as episodes_lib
from egp_jax.env import features as features_lib
from egp_jax.env.episodes import EpisodeSet
from egp_jax.env.tokenizer import Vocabulary
from egp_jax.env.world import SimParams, World, load_world
from egp_jax.errors import DataError

__all__ = [
    "SYNTH_INCOMPLETE_MARKER", "connectivity_dir", "DataConfig", "Dataset", "load_dataset", "load_vocab", "log",
    "resolve_features",
]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the episodes, graphs and features come from.

    `features`: a file (.tsv, .npz, .h5), `"synthetic"` (random, for timing on real graphs),
    `"none"` (angle features only), or `"auto"` (the data dir's `features/*.npz` if present).
    """

    data_dir: str = "data/synth"
    connectivity_dir: str | None = None  # default: <data_dir>/connectivity
    dataset: str = "R2R"  # file prefix: R2R_<split>.json or R4R_<split>.json
    features: str = "auto"
    feature_size: int | None = None  # for "synthetic"
    vocab: str | None = None  # default: <data_dir>/vocab/train_vocab.txt, else built from train
    min_word_count: int = 1
    max_tokens: int = 80
    train_split: str = "train"
    eval_splits: tuple[str, ...] = ("val_seen", "val_unseen")
    max_train_episodes: int | None = None  # subsample (tests, quick runs)
    max_eval_episodes: int | None = None


@dataclasses.dataclass(frozen=True)
class Dataset:
    world: World
    sim_params: SimParams
    vocab: Vocabulary
    splits: dict[str, EpisodeSet]
    feature_report: features_lib.FeatureLoadReport

    def summary(self) -> dict:
        return {
            "scans": self.world.num_scans,
            "max_viewpoints": self.world.max_viewpoints,
            "feature_size": self.sim_params.feature_size,
            "vocab_size": len(self.vocab),
            "episodes": {name: len(s) for name, s in self.splits.items()},
            "unknown_words": {name: s.num_unknown_tokens for name, s in self.splits.items()},
            "truncated_instructions": {name: s.num_truncated for name, s in self.splits.items()},
        }


def connectivity_dir(data: DataConfig) -> pathlib.Path:
    return pathlib.Path(data.connectivity_dir or pathlib.Path(data.data_dir) / "connectivity")


def resolve_features(data: DataConfig) -> str:
    """The feature source a config names; `auto` picks `<data_dir>/features/*.npz`, else none."""
    if data.features != "auto":
        return data.features
    found = sorted((pathlib.Path(data.data_dir) / "features").glob("*.npz"))
    if len(found) > 1:
        raise DataError(f"{data.data_dir}/features holds several .npz files {found}; name one in data.features")
    return str(found[0]) if found else "none"


def load_vocab(data: DataConfig) -> Vocabulary:
    path = pathlib.Path(data.vocab) if data.vocab else pathlib.Path(data.data_dir) / "vocab" / "train_vocab.txt"
    if path.is_file():
        return Vocabulary.from_file(path)
    if data.vocab:
        raise DataError(f"{path}: vocabulary file not found")
    train = episodes_lib.load_r2r_entries(episodes_lib.split_path(data.data_dir, data.train_split, data.dataset))
    log.info("no vocabulary file at %s: building one from the %s split", path, data.train_split)
    return Vocabulary.build((t for e in train for t in e["instructions"]), min_count=data.min_word_count)


# Written first and removed last by `egp data synth` (`egp_jax.env.synth.dataset`): a folder that
# holds it is an interrupted generation, not a dataset.
SYNTH_INCOMPLETE_MARKER = ".egp_synth_incomplete"


def load_dataset(data: DataConfig, splits: Sequence[str], *, progress: bool = False) -> Dataset:
    """Reads `splits` and everything they need (not jittable).

    Only the scans the splits use are loaded. Every viewpoint of those scans needs features
    (an agent may walk anywhere), so a feature file missing one of them is an error.

    Raises:
      DataError: a missing file, a scan without connectivity, a path off its graph, features
        of the wrong size or missing, a folder left by an interrupted `egp data synth`.
    """
    if (pathlib.Path(data.data_dir) / SYNTH_INCOMPLETE_MARKER).is_file():
        raise DataError(f"{data.data_dir}: an interrupted `egp data synth` left this folder incomplete; run it again")
    entries = {}
    for split in splits:
        path = episodes_lib.split_path(data.data_dir, split, data.dataset)
        if not path.is_file():
            raise DataError(f"{path}: episode file not found ({data.dataset} split {split!r})")
        entries[split] = (path, episodes_lib.load_r2r_entries(path))
    scans = sorted({e["scan"] for _, es in entries.values() for e in es})
    world = load_world(connectivity_dir(data), scans=scans)
    vocab = load_vocab(data)
    max_path_len = max(len(e["path"]) for _, es in entries.values() for e in es)
    sets = {
        split: episodes_lib.build_episodes(
            es, world, vocab, max_tokens=data.max_tokens, max_path_len=max_path_len, source=str(path)
        )
        for split, (path, es) in entries.items()
    }
    source = resolve_features(data)
    table, report = features_lib.load_features_with_report(
        source, world, feature_size=data.feature_size, progress=progress
    )
    return Dataset(world=world, sim_params=world.sim_params(table), vocab=vocab, splits=sets, feature_report=report)
