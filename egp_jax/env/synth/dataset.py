"""Writes a procedurally generated R2R-style dataset in the real file formats (not jittable).

Layout of the output directory (the same as the real data's, so the same readers serve both):

  connectivity/<scan>_connectivity.json, connectivity/scans.txt
  R2R/R2R_train.json, R2R_val_seen.json, R2R_val_unseen.json, R2R_test.json
  features/synth_features.npz  (scan [R] str, viewpoint [R] str, features [R, 36, F] float32;
                                every viewpoint, included or not, scans in sorted order)
  features/synth_features.tsv  (only with write_tsv: the standard ResNet TSV format)
  vocab/train_vocab.txt        (the R2R baseline's build_vocab over the train split)
  manifest.json                (seed, size, version, counts, the scans of each split, and
                                every file's size and sha256; written last)

The generator writes only where it may: a missing or empty folder, or one that holds its own
manifest (an earlier generation) or its own in-progress marker (`INCOMPLETE_MARKER`, an
interrupted one). Anything else is refused before a file is touched, and it never deletes a file
it did not write: files of an earlier generation that the new one does not write are removed
only when the earlier manifest (or marker) lists them. The marker is written first and removed
after the manifest, so a generation killed midway is seen (`check_complete`, which the loaders
call) and regenerated, never read as a dataset. Every file is written atomically.

Splits as in R2R: `train` and `val_seen` paths come from the training buildings (val_seen's
are new start-goal pairs), `val_unseen` and `test` from buildings of their own; test entries
hold only the start viewpoint and no distance, as the released test split does.

Every random draw comes from a numpy Generator seeded by (seed, building, stream), so the same
seed and options give byte-identical files, a building does not depend on the others, and the
feature size changes only the features. JSON is written with fixed key order; the npz archive
is written with fixed member dates (numpy's own `savez` stamps the current time).
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import pathlib
import string
import sys
import tempfile
import zipfile

import numpy as np

from egp_jax import fileio
from egp_jax.env import features as feature_io
from egp_jax.env.dataset import SYNTH_INCOMPLETE_MARKER as INCOMPLETE_MARKER
from egp_jax.errors import DataError
from egp_jax.env.synth import features as synth_features
from egp_jax.env.synth import houses, instructions, objects, paths
from egp_jax.env.tokenizer import Vocabulary

__all__ = [
    "FEATURES_NPZ", "FEATURES_TSV", "FLOOR_WEIGHTS", "GENERATOR_NAME", "GENERATOR_VERSION", "INSTRUCTIONS_PER_PATH",
    "MANIFEST", "SIZES", "SPLITS", "VOCAB_FILE", "VOCAB_MIN_COUNT", "Building", "check_complete",
    "connectivity_entries", "generate", "make_building", "size_preset", "SizePreset",
]

GENERATOR_VERSION = "1"
SPLITS = ("train", "val_seen", "val_unseen", "test")
FEATURES_NPZ = "features/synth_features.npz"
FEATURES_TSV = "features/synth_features.tsv"
VOCAB_FILE = "vocab/train_vocab.txt"
VOCAB_MIN_COUNT = 5  # the R2R baseline's build_vocab threshold
INSTRUCTIONS_PER_PATH = 3
FLOOR_WEIGHTS = (0.3, 0.5, 0.2)  # buildings of 1, 2, 3 floors
_SCAN_ALPHABET = string.digits + string.ascii_letters
_SCAN_NAME_LENGTH = 11
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # the earliest date a zip member can carry
# Independent random streams per building.
_STREAM_WORLD, _STREAM_FEATURES, _STREAM_PATHS, _STREAM_INSTRUCTIONS = 0, 1, 2, 3
_STREAM_NAMES = 1_000_000  # the dataset-wide stream: scan names, path ids, entry order


@dataclasses.dataclass(frozen=True)
class SizePreset:
    """How many buildings and paths a dataset has."""

    train_buildings: int
    unseen_buildings: int  # val_unseen
    test_buildings: int
    train_paths: int  # per training building
    val_seen_paths: int  # per training building
    unseen_paths: int  # per val_unseen or test building


SIZES = {
    "small": SizePreset(train_buildings=4, unseen_buildings=1, test_buildings=1, train_paths=8,
                        val_seen_paths=3, unseen_paths=8),
    "default": SizePreset(train_buildings=50, unseen_buildings=9, test_buildings=9, train_paths=32,
                          val_seen_paths=3, unseen_paths=28),
    "large": SizePreset(train_buildings=150, unseen_buildings=20, test_buildings=20, train_paths=40,
                        val_seen_paths=4, unseen_paths=40),
}


def size_preset(size: str) -> SizePreset:
    """The preset called `size`.

    Raises:
      ValueError: an unknown name, listing the valid ones.
    """
    try:
        return SIZES[size]
    except KeyError:
        raise ValueError(f"unknown dataset size {size!r}; valid sizes: {', '.join(SIZES)}") from None


@dataclasses.dataclass(frozen=True)
class Building:
    """One generated building and its names (numpy, not jittable)."""

    scan: str
    split: str  # "train" (also serves val_seen), "val_unseen" or "test"
    index: int  # position in generation order, part of its random seeds
    plan: houses.FloorPlan
    graph: houses.NavGraph
    objects: objects.ObjectSet
    viewpoint_ids: tuple[str, ...]  # [V] in graph order
    poses: np.ndarray  # [V, 16] float64 row-major camera poses, as written


def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *stream]))


def _scan_names(rng: np.random.Generator, count: int) -> list[str]:
    names: list[str] = []
    while len(names) < count:
        name = "".join(_SCAN_ALPHABET[i] for i in rng.integers(len(_SCAN_ALPHABET), size=_SCAN_NAME_LENGTH))
        if name not in names:
            names.append(name)
    return names


def make_building(seed: int, index: int, scan: str, split: str) -> Building:
    """Generates building `index` of the dataset with seed `seed` (plan, graph, objects, ids)."""
    rng = _rng(seed, index, _STREAM_WORLD)
    num_floors = 1 + int(rng.choice(3, p=np.asarray(FLOOR_WEIGHTS)))
    plan = houses.make_floor_plan(rng, num_floors)
    graph = houses.make_nav_graph(rng, plan)
    objs = objects.place_objects(rng, plan)
    ids: list[str] = []
    while len(ids) < graph.num_viewpoints:
        vp = rng.bytes(16).hex()
        if vp not in ids:
            ids.append(vp)
    poses = np.array([houses.pose_matrix(graph.positions[v], float(graph.yaw[v]), rng)
                      for v in range(graph.num_viewpoints)])
    return Building(scan, split, index, plan, graph, objs, tuple(ids), poses)


def connectivity_entries(building: Building) -> list[dict]:
    """The building's connectivity file content: one entry per viewpoint, in graph order."""
    g = building.graph
    return [
        {
            "image_id": building.viewpoint_ids[v],
            "pose": [float(x) for x in building.poses[v]],
            "included": bool(g.included[v]),
            "visible": [bool(x) for x in g.visible[v]],
            "unobstructed": [bool(x) for x in g.unobstructed[v]],
            "height": float(g.heights[v]),
        }
        for v in range(g.num_viewpoints)
    ]


def _entries_for(
    building: Building, samples: list[paths.PathSample], rng: np.random.Generator, split: str
) -> list[dict]:
    out = []
    for sample in samples:
        texts = instructions.describe(rng, building.plan, building.graph, building.objects, list(sample.path),
                                      sample.heading, INSTRUCTIONS_PER_PATH)
        ids = [building.viewpoint_ids[v] for v in sample.path]
        entry = {"distance": round(sample.distance, 2), "scan": building.scan, "path_id": -1, "path": ids,
                 "heading": sample.heading, "instructions": texts}
        if split == "test":
            # The released test split holds only the start viewpoint, and no distance.
            entry = {"scan": building.scan, "path_id": -1, "path": ids[:1], "heading": sample.heading,
                     "instructions": texts}
        out.append(entry)
    return out


MANIFEST = "manifest.json"
GENERATOR_NAME = "egp_jax.env.synth"


def _write_text(path: pathlib.Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write_text(path, text)


def _own_files(out: pathlib.Path) -> set[str] | None:
    """The files an earlier generation in `out` wrote (from its manifest, or from the marker of
    an interrupted one), relative to `out`; None when `out` holds files of someone else.

    Raises:
      DataError: `out` is not a folder.
    """
    if not out.exists():
        return set()
    if not out.is_dir():
        raise DataError(f"{out}: not a folder")
    present = [p for p in out.iterdir()]
    if not present:
        return set()
    for name in (INCOMPLETE_MARKER, MANIFEST):  # an interrupted generation's list covers the older manifest's
        path = out / name
        if path.is_file():
            try:
                record = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                return None
            if not isinstance(record, dict) or record.get("generator") != GENERATOR_NAME:
                return None
            files = record.get("files", {})
            return set(files if isinstance(files, (dict, list)) else [])
    return None


def _check_writable(out: pathlib.Path) -> set[str]:
    """The earlier generation's files (see `_own_files`); a DataError when `out` holds other files."""
    own = _own_files(out)
    if own is None:
        sample = sorted(p.name for p in out.iterdir())[:3]
        raise DataError(
            f"{out}: the folder holds files that `egp data synth` did not write ({', '.join(sample)}, ...) and no "
            f"{MANIFEST} of its own; choose an empty or new folder (nothing was written)")
    return own


def _planned_files(scans: list[str], write_tsv: bool) -> set[str]:
    files = {f"connectivity/{s}_connectivity.json" for s in scans} | {"connectivity/scans.txt", VOCAB_FILE,
                                                                    FEATURES_NPZ}
    files |= {f"R2R/R2R_{split}.json" for split in SPLITS}
    if write_tsv:
        files.add(FEATURES_TSV)
    return files


def check_complete(data_dir: str | pathlib.Path) -> None:
    """Raises DataError when `data_dir` holds an interrupted generation (its marker)."""
    if (pathlib.Path(data_dir) / INCOMPLETE_MARKER).is_file():
        raise DataError(f"{data_dir}: an interrupted `egp data synth` left this folder incomplete; run it again")


class _NpzWriter:
    """Writes an npz archive member by member, with fixed dates (byte-identical reruns)."""

    def __init__(self, path: pathlib.Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self._zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED)

    def _info(self, name: str) -> zipfile.ZipInfo:
        info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
        info.compress_type = zipfile.ZIP_STORED
        return info

    def array(self, name: str, value: np.ndarray) -> None:
        with self._zip.open(self._info(name), "w", force_zip64=True) as f:
            np.lib.format.write_array(f, np.ascontiguousarray(value), allow_pickle=False)

    def open_rows(self, name: str, shape: tuple[int, ...], dtype: np.dtype):
        """A member whose rows are then written in order with `.write(row_bytes)`."""
        f = self._zip.open(self._info(name), "w", force_zip64=True)
        header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": shape}
        np.lib.format.write_array_header_1_0(f, header)
        return f

    def close(self) -> None:
        self._zip.close()


def _sha256(path: pathlib.Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _log(progress: bool, message: str) -> None:
    if progress:
        print(f"synth: {message}", file=sys.stderr, flush=True)


def generate(
    out_dir: str | pathlib.Path,
    *,
    seed: int = 0,
    size: str = "default",
    feature_size: int | None = None,
    write_tsv: bool = False,
    progress: bool = True,
) -> dict:
    """Generates a dataset into `out_dir` (created if needed); not jittable.

    `out_dir` must be missing, empty, or an earlier generation's (its manifest or its
    interrupted marker; see the module docstring). Files of the earlier generation that this one
    does not write (connectivity of other scans, a TSV when `write_tsv` is off) are removed, so
    that the readers, which glob the folder, see only this dataset; no other file is touched.

    Args:
      out_dir: the data directory (the layout in the module docstring).
      seed: the dataset's seed.
      size: a name in SIZES.
      feature_size: F (default `egp_jax.env.synth.features.DEFAULT_FEATURE_SIZE`, 64; 2048 mimics
        ResNet-152).
      write_tsv: also write the features as the standard ResNet TSV.
      progress: print progress lines to stderr.

    Returns:
      The manifest (also written to `out_dir/manifest.json`).

    Raises:
      ValueError: an unknown size or a feature size below 1.
      DataError: `out_dir` holds files this generator did not write (nothing is written).
    """
    preset = size_preset(size)
    feature_size = synth_features.DEFAULT_FEATURE_SIZE if feature_size is None else int(feature_size)
    if feature_size < 1:
        raise ValueError(f"feature_size must be positive, got {feature_size}")
    out = pathlib.Path(out_dir)
    earlier = _check_writable(out)
    names_rng = _rng(seed, _STREAM_NAMES)
    splits = (["train"] * preset.train_buildings + ["val_unseen"] * preset.unseen_buildings
              + ["test"] * preset.test_buildings)
    scans = _scan_names(names_rng, len(splits))
    planned = _planned_files(scans, write_tsv)
    out.mkdir(parents=True, exist_ok=True)
    # The marker first (listing every file that may be ours from now on), then the old manifest
    # goes: from here until the new manifest, the folder reads as an interrupted generation.
    _write_text(out / INCOMPLETE_MARKER, json.dumps({"generator": GENERATOR_NAME, "files": sorted(earlier | planned)},
                                                    indent=1) + "\n")
    (out / MANIFEST).unlink(missing_ok=True)

    buildings = []
    entries: dict[str, list[dict]] = {s: [] for s in SPLITS}
    for index, (scan, split) in enumerate(zip(scans, splits)):
        b = make_building(seed, index, scan, split)
        buildings.append(b)
        routes = paths.shortest_routes(b.graph)
        path_rng = _rng(seed, index, _STREAM_PATHS)
        text_rng = _rng(seed, index, _STREAM_INSTRUCTIONS)
        taken: set[tuple[int, int]] = set()
        if split == "train":
            train = paths.sample_paths(path_rng, b.plan, b.graph, routes, preset.train_paths, taken)
            seen = paths.sample_paths(path_rng, b.plan, b.graph, routes, preset.val_seen_paths, taken)
            entries["train"] += _entries_for(b, train, text_rng, "train")
            entries["val_seen"] += _entries_for(b, seen, text_rng, "val_seen")
        else:
            samples = paths.sample_paths(path_rng, b.plan, b.graph, routes, preset.unseen_paths, taken)
            entries[split] += _entries_for(b, samples, text_rng, split)
        if (index + 1) % 10 == 0 or index + 1 == len(splits):
            _log(progress, f"{index + 1}/{len(splits)} buildings, paths and instructions")

    # Path ids: distinct integers in no particular order, as in the released files.
    total = sum(len(v) for v in entries.values())
    ids = names_rng.permutation(total)
    k = 0
    for split in SPLITS:
        order = names_rng.permutation(len(entries[split]))
        entries[split] = [entries[split][i] for i in order]
        for entry in entries[split]:
            entry["path_id"] = int(ids[k])
            k += 1

    conn = out / "connectivity"
    conn.mkdir(parents=True, exist_ok=True)
    for stale in sorted(earlier - planned):  # the earlier generation's files this one does not write
        (out / stale).unlink(missing_ok=True)
    for b in sorted(buildings, key=lambda x: x.scan):
        _write_text(conn / f"{b.scan}_connectivity.json", json.dumps(connectivity_entries(b), separators=(",", ":")))
    _write_text(conn / "scans.txt", "".join(f"{s}\n" for s in sorted(scans)))
    for split in SPLITS:
        _write_text(out / "R2R" / f"R2R_{split}.json", json.dumps(entries[split], indent=2) + "\n")
    vocab = Vocabulary.build((t for e in entries["train"] for t in e["instructions"]), min_count=VOCAB_MIN_COUNT)
    (out / VOCAB_FILE).parent.mkdir(parents=True, exist_ok=True)
    vocab.save(out / VOCAB_FILE)
    _log(progress, "wrote connectivity, R2R splits and vocabulary")

    _write_features(out, buildings, seed, feature_size, write_tsv, progress)

    files = sorted(planned)
    counts = {
        "buildings": len(buildings),
        "viewpoints": int(sum(b.graph.num_viewpoints for b in buildings)),
        "included_viewpoints": int(sum(b.graph.included.sum() for b in buildings)),
        "vocab_words": len(vocab),
    }
    for split in SPLITS:
        counts[split] = {
            "paths": len(entries[split]),
            "instructions": sum(len(e["instructions"]) for e in entries[split]),
            "scans": len({e["scan"] for e in entries[split]}),
        }
    manifest = {
        "generator": GENERATOR_NAME,
        "version": GENERATOR_VERSION,
        "seed": seed,
        "size": size,
        "feature_size": feature_size,
        "tsv": write_tsv,
        "vocab_min_count": VOCAB_MIN_COUNT,
        "counts": counts,
        "scans": {
            split: sorted(b.scan for b in buildings if b.split == split) for split in ("train", "val_unseen", "test")
        },
        "files": {name: {"bytes": (out / name).stat().st_size, "sha256": _sha256(out / name)} for name in files},
    }
    _write_text(out / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    (out / INCOMPLETE_MARKER).unlink()
    _log(progress, f"done: {out}")
    return manifest


def _write_features(
    out: pathlib.Path, buildings: list[Building], seed: int, feature_size: int, write_tsv: bool, progress: bool
) -> None:
    """Streams every building's view features into the npz (and TSV), scans in sorted order."""
    ordered = sorted(buildings, key=lambda x: x.scan)
    scan_col = np.array([b.scan for b in ordered for _ in b.viewpoint_ids], dtype=f"<U{_SCAN_NAME_LENGTH}")
    vp_col = np.array([vp for b in ordered for vp in b.viewpoint_ids], dtype="<U32")
    tsv_path = out / FEATURES_TSV
    tsv_path.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        npz_tmp = stack.enter_context(fileio.atomic_path(out / FEATURES_NPZ))
        tsv_tmp = stack.enter_context(fileio.atomic_path(tsv_path)) if write_tsv else None
        _stream_features(npz_tmp, tsv_tmp, ordered, scan_col, vp_col, seed, feature_size, progress)


def _stream_features(npz_path: pathlib.Path, tsv_path: pathlib.Path | None, ordered: list[Building],
                     scan_col: np.ndarray, vp_col: np.ndarray, seed: int, feature_size: int, progress: bool) -> None:
    npz = _NpzWriter(npz_path)
    tsv = open(tsv_path, "wb") if tsv_path is not None else None
    try:
        npz.array("scan", scan_col)
        npz.array("viewpoint", vp_col)
        member = npz.open_rows("features", (len(vp_col), synth_features.NUM_VIEWS, feature_size), np.float32)
        with member, tempfile.TemporaryDirectory() as tmp:
            for k, b in enumerate(ordered):
                feats = synth_features.view_features(_rng(seed, b.index, _STREAM_FEATURES), b.plan, b.graph,
                                                     b.objects, feature_size)
                member.write(np.ascontiguousarray(feats, dtype="<f4").tobytes())
                if tsv is not None:
                    # One building at a time through the project's TSV writer, appended in order.
                    part = pathlib.Path(tmp) / "part.tsv"
                    feature_io.write_tsv(part, [b.scan] * len(b.viewpoint_ids), b.viewpoint_ids, feats)
                    tsv.write(part.read_bytes())
                if (k + 1) % 10 == 0 or k + 1 == len(ordered):
                    _log(progress, f"{k + 1}/{len(ordered)} buildings, view features")
    finally:
        npz.close()
        if tsv is not None:
            tsv.close()
