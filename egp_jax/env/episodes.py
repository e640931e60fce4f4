"""Navigation episodes: the R2R/R4R JSON reader and the padded `EpisodeBatch` pytree.

This is the only module that reads R2R/R4R episode JSON: a list of `{path_id: int, scan: str,
path: [viewpoint ids], heading: float (radians), instructions: [str], distance?: float}`.
Every instruction is one episode, named `instr_id = "<path_id>_<k>"` (k counts from 0 in the
entry's instruction order). R4R files (see `egp_jax.env.r4r`) have the same fields plus extra ones
that are ignored here.

A reference path with a single viewpoint is read as "no reference": test-split entries hold
only the start viewpoint. Their `has_reference` is False, `path = [start]` and `goal = start`.

The numpy side (`EpisodeSet`, the readers) is not jittable; `EpisodeSet.batch` gives the
`EpisodeBatch` pytree that the jitted simulator, rollout and metrics read.
"""
from __future__ import annotations

import collections
import dataclasses
import math
import pathlib
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from egp_jax.env.tokenizer import MAX_TOKENS, Vocabulary, tokenize
from egp_jax.env.world import World
from egp_jax.errors import DataError, read_json

__all__ = [
    "DATASETS", "OFFICIAL_R2R_INSTRUCTIONS", "build_episodes", "EpisodeBatch", "EpisodeSet", "instr_ids_of",
    "load_r2r_entries", "load_split", "officially_scored", "resolve_path", "split_path", "validate_entries",
]

DATASETS = ("R2R", "R4R")


@struct.dataclass
class EpisodeBatch:
    """One episode (unbatched; a batch carries a leading [B] axis on every field).

    P = max reference-path length, L = max instruction tokens. Viewpoints are local indices
    of `scan` in the World (see egp_jax.env.world).
    """

    scan: jax.Array  # [] int32 scan index in the World
    start: jax.Array  # [] int32 start viewpoint
    heading: jax.Array  # [] float32 start heading, radians (0 = +y, clockwise)
    goal: jax.Array  # [] int32 last viewpoint of the reference path (= start without one)
    path: jax.Array  # [P] int32 reference path, padded with its last viewpoint
    path_mask: jax.Array  # [P] bool
    tokens: jax.Array  # [L] int32 instruction token ids (0 = <PAD>)
    token_mask: jax.Array  # [L] bool
    index: jax.Array  # [] int32 row in the EpisodeSet (maps back to instr_id)
    has_reference: jax.Array  # [] bool False for test-split entries (start viewpoint only)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_entry(entry: Any, where: str) -> None:
    if not isinstance(entry, dict):
        raise DataError(f"{where}: expected an object, got {type(entry).__name__}")
    for name in ("path_id", "scan", "path", "heading", "instructions"):
        if name not in entry:
            raise DataError(f"{where}: missing field {name!r}")
    if not isinstance(entry["path_id"], int) or isinstance(entry["path_id"], bool):
        raise DataError(f"{where}: 'path_id' must be an integer, got {entry['path_id']!r}")
    if not isinstance(entry["scan"], str) or not entry["scan"]:
        raise DataError(f"{where}: 'scan' must be a non-empty string, got {entry['scan']!r}")
    path = entry["path"]
    if not isinstance(path, list) or not path or not all(isinstance(v, str) for v in path):
        raise DataError(f"{where}: 'path' must be a non-empty list of viewpoint id strings")
    if not _is_number(entry["heading"]):
        raise DataError(f"{where}: 'heading' must be a finite number, got {entry['heading']!r}")
    instructions = entry["instructions"]
    if not isinstance(instructions, list) or not instructions or not all(isinstance(t, str) for t in instructions):
        raise DataError(f"{where}: 'instructions' must be a non-empty list of strings")
    if "distance" in entry and not _is_number(entry["distance"]):
        raise DataError(f"{where}: 'distance' must be a finite number, got {entry['distance']!r}")


def validate_entries(entries: Any, source: str) -> list[dict]:
    """Checks R2R/R4R entries already parsed from JSON; see `load_r2r_entries`.

    Raises:
      DataError: naming `source`, the entry index and the problem.
    """
    if not isinstance(entries, list):
        raise DataError(f"{source}: expected a JSON list of episode entries, got {type(entries).__name__}")
    seen: dict[int, int] = {}
    for i, entry in enumerate(entries):
        _check_entry(entry, f"{source}: entry {i}")
        pid = entry["path_id"]
        if pid in seen:
            raise DataError(
                f"{source}: entry {i}: path_id {pid} repeats entry {seen[pid]} (instr_ids would collide)"
            )
        seen[pid] = i
    return entries


def load_r2r_entries(path: str | pathlib.Path) -> list[dict]:
    """Reads and validates an R2R or R4R JSON file (not jittable).

    Args:
      path: a list of `{path_id, scan, path, heading, instructions, distance?}` objects.

    Returns:
      The entries, unchanged.

    Raises:
      DataError: unreadable file, malformed JSON, a missing field or a field of the wrong type,
        or a repeated path_id; the message names the file and the entry index.
    """
    return validate_entries(read_json(path, "episode file"), str(path))


def split_path(data_dir: str | pathlib.Path, split: str, dataset: str = "R2R") -> pathlib.Path:
    """`data_dir/<dataset>/<dataset>_<split>.json`, e.g. `data/R2R/R2R_val_unseen.json`."""
    if dataset not in DATASETS:
        raise DataError(f"unknown dataset {dataset!r}; expected one of {DATASETS}")
    return pathlib.Path(data_dir) / dataset / f"{dataset}_{split}.json"


OFFICIAL_R2R_INSTRUCTIONS = 3  # the official R2R evaluation scores `<path_id>_0 .. _2` of every path


def officially_scored(entry: dict) -> list[bool]:
    """Which of an entry's instructions the official evaluation scores.

    R2R's `tasks/R2R/eval.py` scores `<path_id>_0`, `_1`, `_2` of every path and ignores any
    other instruction (one real val_seen path has a fourth); R4R's evaluation scores every
    instruction. R4R entries are told apart by the `first_path_id` field its generator writes
    (`egp_jax.env.r4r`, google-research's script).
    """
    n = len(entry["instructions"])
    if "first_path_id" in entry:
        return [True] * n
    return [k < OFFICIAL_R2R_INSTRUCTIONS for k in range(n)]


def instr_ids_of(entry: dict) -> list[str]:
    """The instr_ids of an entry's instructions, `"<path_id>_<k>"`."""
    return [f"{entry['path_id']}_{k}" for k in range(len(entry["instructions"]))]


def resolve_path(entry: dict, world: World, where: str) -> tuple[int, list[int]]:
    """Maps an entry's scan and path to World indices, checking the path (not jittable).

    Returns:
      (scan index, the path's local viewpoint indices).

    Raises:
      DataError: naming `where`: a scan without a connectivity graph in `world`, a viewpoint
        that is not in its scan, or consecutive viewpoints that are not adjacent.
    """
    try:
        s = world.scan_index(entry["scan"])
    except DataError as err:
        raise DataError(f"{where}: {err}") from None
    indices = []
    for viewpoint in entry["path"]:
        try:
            indices.append(world.viewpoint_index(s, viewpoint))
        except DataError as err:
            raise DataError(f"{where}: path {err}") from None
    for k, (a, b) in enumerate(zip(indices[:-1], indices[1:])):
        if not _adjacent(world, s, a, b):
            raise DataError(
                f"{where}: path steps {k} -> {k + 1} ({entry['path'][k]!r} -> {entry['path'][k + 1]!r}) "
                f"are not adjacent in the navigation graph of scan {entry['scan']!r}"
            )
    return s, indices


def _adjacent(world: World, scan: int, a: int, b: int) -> bool:
    row = world.neighbors[scan, a]
    return bool(np.any((row == b) & world.neighbor_mask[scan, a])) and a != b


@dataclasses.dataclass(frozen=True)
class EpisodeSet:
    """All episodes of a split, one row per instruction (numpy, not jittable).

    N episodes, P = `max_path_len`, L = `max_tokens`. Viewpoints are local indices of `scan` in
    the World they were built against. `batch(indices)` gives jittable `EpisodeBatch` rows.
    """

    source: str  # the file (or description) the entries came from
    instr_ids: tuple[str, ...]  # [N] "<path_id>_<k>"
    instructions: tuple[str, ...]  # [N] raw instruction text
    scan: np.ndarray  # [N] int32 scan index in the World
    start: np.ndarray  # [N] int32
    goal: np.ndarray  # [N] int32 last reference viewpoint (= start without a reference)
    heading: np.ndarray  # [N] float32 radians
    path: np.ndarray  # [N, P] int32 padded with each path's last viewpoint
    path_mask: np.ndarray  # [N, P] bool
    tokens: np.ndarray  # [N, L] int32, 0 = <PAD>
    token_mask: np.ndarray  # [N, L] bool
    has_reference: np.ndarray  # [N] bool
    scored: np.ndarray  # [N] bool the official evaluation scores it (`officially_scored`)
    unknown_words: dict[str, int]  # word -> how many times it became <UNK>
    num_truncated: int  # instructions longer than L - 1 words, cut before <EOS>

    def __len__(self) -> int:
        return len(self.instr_ids)

    def __repr__(self) -> str:
        return (
            f"EpisodeSet(source={self.source!r}, num_episodes={len(self)}, max_path_len={self.max_path_len}, "
            f"max_tokens={self.max_tokens}, num_unknown_tokens={self.num_unknown_tokens})"
        )

    @property
    def max_path_len(self) -> int:
        return int(self.path.shape[1])

    @property
    def max_tokens(self) -> int:
        return int(self.tokens.shape[1])

    @property
    def num_unknown_tokens(self) -> int:
        """How many kept instruction words became <UNK>."""
        return sum(self.unknown_words.values())

    def instr_index(self) -> dict[str, int]:
        """instr_id -> row."""
        cache = self.__dict__.get("_instr_index_cache")
        if cache is None:
            cache = {instr_id: i for i, instr_id in enumerate(self.instr_ids)}
            object.__setattr__(self, "_instr_index_cache", cache)
        return cache

    def batch(self, indices: Sequence[int] | np.ndarray) -> EpisodeBatch:
        """Rows `indices` as an `EpisodeBatch` with a leading [B] axis (jnp arrays)."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.ndim != 1:
            raise ValueError(f"indices must be one-dimensional, got shape {idx.shape}")
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"episode indices must lie in [0, {len(self)}), got {idx.min()}..{idx.max()}")
        return EpisodeBatch(
            scan=jnp.asarray(self.scan[idx]),
            start=jnp.asarray(self.start[idx]),
            heading=jnp.asarray(self.heading[idx]),
            goal=jnp.asarray(self.goal[idx]),
            path=jnp.asarray(self.path[idx]),
            path_mask=jnp.asarray(self.path_mask[idx]),
            tokens=jnp.asarray(self.tokens[idx]),
            token_mask=jnp.asarray(self.token_mask[idx]),
            index=jnp.asarray(idx.astype(np.int32)),
            has_reference=jnp.asarray(self.has_reference[idx]),
        )


def build_episodes(
    entries: list[dict],
    world: World,
    vocab: Vocabulary,
    *,
    max_tokens: int = MAX_TOKENS,
    max_path_len: int | None = None,
    source: str = "<entries>",
) -> EpisodeSet:
    """One episode per instruction, with paths mapped to World indices (not jittable).

    Args:
      entries: validated entries (`load_r2r_entries`).
      world: holds every scan the entries use.
      vocab: tokens are ids of this vocabulary; unknown words become <UNK> and are counted.
      max_tokens: L; longer instructions keep their first L - 1 words, then <EOS>.
      max_path_len: P; by default the longest path. A longer path is an error, not truncated.
      source: named in error messages (the file the entries came from).

    Raises:
      DataError: naming `source` and the entry: a scan with no connectivity graph in `world`,
        a viewpoint not in its scan, consecutive path viewpoints that are not adjacent, a path
        longer than `max_path_len`.
    """
    validate_entries(entries, source)
    resolved = [
        resolve_path(e, world, f"{source}: entry {i} (path_id {e['path_id']})") for i, e in enumerate(entries)
    ]
    longest = max((len(p) for _, p in resolved), default=1)
    p_cap = longest if max_path_len is None else max_path_len
    if longest > p_cap:
        i = next(i for i, (_, p) in enumerate(resolved) if len(p) > p_cap)
        raise DataError(
            f"{source}: entry {i} (path_id {entries[i]['path_id']}): path has {len(resolved[i][1])} "
            f"viewpoints, above max_path_len={p_cap}"
        )
    n = sum(len(e["instructions"]) for e in entries)
    scan = np.zeros(n, np.int32)
    start = np.zeros(n, np.int32)
    goal = np.zeros(n, np.int32)
    heading = np.zeros(n, np.float32)
    path = np.zeros((n, p_cap), np.int32)
    path_mask = np.zeros((n, p_cap), bool)
    tokens = np.zeros((n, max_tokens), np.int32)
    token_mask = np.zeros((n, max_tokens), bool)
    has_reference = np.zeros(n, bool)
    scored = np.zeros(n, bool)
    instr_ids: list[str] = []
    texts: list[str] = []
    unknown: collections.Counter[str] = collections.Counter()
    num_truncated = 0
    row = 0
    for entry, (s, indices) in zip(entries, resolved):
        for instr_id, text, official in zip(instr_ids_of(entry), entry["instructions"], officially_scored(entry)):
            words = tokenize(text)
            num_truncated += len(words) > max_tokens - 1
            ids, missing = vocab.encode_tokens(words, max_tokens)
            unknown.update(missing)
            scan[row] = s
            start[row] = indices[0]
            goal[row] = indices[-1]
            heading[row] = entry["heading"]
            path[row, : len(indices)] = indices
            path[row, len(indices) :] = indices[-1]
            path_mask[row, : len(indices)] = True
            tokens[row, : len(ids)] = ids
            token_mask[row, : len(ids)] = True
            has_reference[row] = len(indices) > 1
            scored[row] = official
            instr_ids.append(instr_id)
            texts.append(text)
            row += 1
    return EpisodeSet(
        source=source,
        instr_ids=tuple(instr_ids),
        instructions=tuple(texts),
        scan=scan,
        start=start,
        goal=goal,
        heading=heading,
        path=path,
        path_mask=path_mask,
        tokens=tokens,
        token_mask=token_mask,
        has_reference=has_reference,
        scored=scored,
        unknown_words=dict(unknown),
        num_truncated=num_truncated,
    )


def load_split(
    data_dir: str | pathlib.Path,
    split: str,
    world: World,
    vocab: Vocabulary,
    *,
    dataset: str = "R2R",
    max_tokens: int = MAX_TOKENS,
    max_path_len: int | None = None,
) -> EpisodeSet:
    """Reads `data_dir/<dataset>/<dataset>_<split>.json` into episodes (not jittable).

    Args:
      data_dir: holds `R2R/R2R_<split>.json` (and `R4R/R4R_<split>.json` for R4R).
      split: e.g. "train", "val_seen", "val_unseen", "test".
      world: holds every scan of the split.
      vocab: see `build_episodes`.
      dataset: "R2R" or "R4R".

    Raises:
      DataError: a missing or malformed file, or an entry `build_episodes` rejects.
    """
    path = split_path(data_dir, split, dataset)
    if not path.is_file():
        raise DataError(f"{path}: episode file not found ({dataset} split {split!r})")
    entries = load_r2r_entries(path)
    return build_episodes(
        entries, world, vocab, max_tokens=max_tokens, max_path_len=max_path_len, source=str(path)
    )
