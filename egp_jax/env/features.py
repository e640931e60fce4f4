"""Per-view image features: the TSV, npz, HDF5, synthetic and "none" sources (numpy, not jittable).

This is the only module that reads feature files. Every source gives a `FeatureTable` aligned to
a `World` (see `egp_jax.env.world`):

  * `table` [R, 36, F] float32 has one zero row at index `ZERO_ROW` = 0 followed by one row per
    loaded (scan, viewpoint) in world order (scan by scan, local viewpoint index ascending);
  * `rows` [S, V] int32 gives each slot's row: padding slots, and real viewpoints that the source
    lacks but no episode needs, point at the zero row (so a padded slot reads zeros).

Only viewpoints of the world are kept; records for other scans or viewpoints are skipped. A
viewpoint in `required` (default: every real viewpoint) that the source lacks is an error.

Sources (`FeatureSource`, chosen by `detect_source` from the extension or a word):
  * TSV: the standard `ResNet-152-imagenet.tsv`: tab-separated, no header, fields `scanId,
    viewpointId, image_w, image_h, vfov, features`, `features` the base64 of little-endian
    float32 [36, F] (F = 2048 for ResNet-152). The file (4 GB for all scans) is streamed one
    record at a time into a table preallocated for the world's viewpoints, never held whole.
  * NPZ: arrays `scan` [R] str, `viewpoint` [R] str, `features` [R, 36, F] float; the features
    are read row by row from inside the archive, so only the needed rows are held.
  * HDF5 (optional extra, needs h5py): one dataset [36, F] per viewpoint, named
    `<scan>_<viewpoint>`.
  * SYNTHETIC: uniform [0, 1) features (non-negative like pooled ReLU activations), seeded per
    (seed, scan, viewpoint id), so a viewpoint's vector does not depend on the other scans loaded.
  * NONE: no table at all (`None`): the "no vision" setting, angle features only.

Views are in Matterport3D simulator order, index 12 * elevation + heading; files are trusted to
be in that order (the standard TSV and the shared npz are).
"""
from __future__ import annotations

import base64
import binascii
import contextlib
import csv
import dataclasses
import enum
import hashlib
import pathlib
import zipfile
from typing import Iterator, Sequence

import numpy as np
import tqdm

from egp_jax import fileio
from egp_jax.env.world import FeatureTable, World
from egp_jax.errors import DataError

__all__ = [
    "DEFAULT_SYNTHETIC_SIZE", "NUM_VIEWS", "TSV_FIELDNAMES", "ZERO_ROW", "detect_source", "FeatureLoadReport",
    "FeatureSource", "load_features", "load_features_with_report", "synthetic_seed", "write_tsv",
]

NUM_VIEWS = 36
ZERO_ROW = 0  # the shared all-zero row of every table: padding and not-required missing slots
DEFAULT_SYNTHETIC_SIZE = 2048  # the ResNet-152 feature size the original code uses
TSV_FIELDNAMES = ("scanId", "viewpointId", "image_w", "image_h", "vfov", "features")
# The image geometry the original feature-extraction script records in every TSV line.
TSV_IMAGE_W, TSV_IMAGE_H, TSV_VFOV = 640, 480, 60
# One ResNet record's base64 is ~393 KB, above csv's default 128 KB field limit; the original
# code raises the limit to sys.maxsize, which overflows a C long on some platforms.
_CSV_FIELD_LIMIT = 2**31 - 1
_BYTES_PER_FLOAT = 4


class FeatureSource(enum.Enum):
    """Where view features come from."""

    TSV = "tsv"
    NPZ = "npz"
    HDF5 = "hdf5"
    SYNTHETIC = "synthetic"
    NONE = "none"


_EXTENSIONS = {".tsv": FeatureSource.TSV, ".npz": FeatureSource.NPZ, ".h5": FeatureSource.HDF5,
               ".hdf5": FeatureSource.HDF5}
_WORDS = {"synthetic": FeatureSource.SYNTHETIC, "none": FeatureSource.NONE}


@dataclasses.dataclass(frozen=True)
class FeatureLoadReport:
    """What `load_features_with_report` read and what it filled in.

    The table holds `num_loaded + 1` rows (the zero row first) for a file source and
    `world viewpoints + 1` for SYNTHETIC; NONE has no table.
    """

    source: str  # the file path, or the word "synthetic" / "none"
    kind: FeatureSource
    feature_size: int  # F (0 for NONE)
    num_loaded: int  # (scan, viewpoint) rows read from the source into the table
    fallback_viewpoints: tuple[tuple[str, str], ...]  # (scan, viewpoint) not required, absent, zero row
    num_skipped: int  # records for viewpoints outside the world, ignored

    @property
    def num_fallbacks(self) -> int:
        """How many real viewpoints point at the zero row because the source lacks them."""
        return len(self.fallback_viewpoints)


def detect_source(path_or_name: str | pathlib.Path | FeatureSource) -> FeatureSource:
    """The feature source named by a file extension or by the word "synthetic" or "none".

    Args:
      path_or_name: a `.tsv`, `.npz`, `.h5` or `.hdf5` path, or "synthetic" / "none" (any case);
        a FeatureSource is returned as it is.

    Raises:
      DataError: anything else, listing what is accepted.
    """
    if isinstance(path_or_name, FeatureSource):
        return path_or_name
    name = str(path_or_name)
    if name.lower() in _WORDS:
        return _WORDS[name.lower()]
    suffix = pathlib.Path(name).suffix.lower()
    if suffix in _EXTENSIONS:
        return _EXTENSIONS[suffix]
    raise DataError(
        f"{name}: cannot tell the feature source; expected a file ending in "
        f"{', '.join(sorted(_EXTENSIONS))} or one of the words {', '.join(sorted(_WORDS))}"
    )


def load_features(
    source: str | pathlib.Path,
    world: World,
    *,
    required: np.ndarray | None = None,
    feature_size: int | None = None,
    seed: int = 0,
    progress: bool = False,
) -> FeatureTable | None:
    """Reads view features for `world` from a file or generates them; not jittable.

    See `load_features_with_report`, which also says what was skipped and filled with zeros.

    Returns:
      The table aligned to `world`, or None for the "none" source.
    """
    table, _ = load_features_with_report(
        source, world, required=required, feature_size=feature_size, seed=seed, progress=progress
    )
    return table


def load_features_with_report(
    source: str | pathlib.Path,
    world: World,
    *,
    required: np.ndarray | None = None,
    feature_size: int | None = None,
    seed: int = 0,
    progress: bool = False,
) -> tuple[FeatureTable | None, FeatureLoadReport]:
    """Reads view features for `world` and reports what was loaded; not jittable.

    Args:
      source: a `.tsv`, `.npz`, `.h5`/`.hdf5` file, or "synthetic" or "none" (`detect_source`).
      world: the scans and viewpoints to keep; the table is aligned to its slots.
      required: [S, V] bool, the (scan, viewpoint) slots episodes need; default every real
        viewpoint. Only real viewpoints may be required.
      feature_size: F; for a file, the size every record must have (default: the first
        record's); for SYNTHETIC, the size generated (default 2048). Ignored for NONE.
      seed: SYNTHETIC only: the seed mixed with each (scan, viewpoint) id.
      progress: show a tqdm bar over the world's viewpoints.

    Returns:
      (table, report): the FeatureTable (None for NONE), rows [S, V] int32 and table
      [R, 36, F] float32 as the module docstring lays out; and a FeatureLoadReport.

    Raises:
      DataError: a missing or malformed file, a record of the wrong size (naming the line or
        key and both sizes), a duplicated viewpoint, or required viewpoints the file lacks
        (naming the file, how many, and the first of them).
      ImportError: an HDF5 file without h5py installed (says to `pip install h5py`).
    """
    kind = detect_source(source)
    required = _required_mask(world, required)
    if kind is FeatureSource.NONE:
        return None, FeatureLoadReport(str(source), kind, 0, 0, (), 0)
    if kind is FeatureSource.SYNTHETIC:
        return _synthetic(world, feature_size, seed, progress)
    path = pathlib.Path(source)
    if not path.is_file():
        raise DataError(f"{path}: feature file not found")
    if kind is FeatureSource.TSV:
        return _read_tsv(path, world, required, feature_size, progress)
    if kind is FeatureSource.NPZ:
        return _read_npz(path, world, required, feature_size, progress)
    return _read_hdf5(path, world, required, feature_size, progress)


def write_tsv(
    path: str | pathlib.Path,
    scans: Sequence[str],
    viewpoints: Sequence[str],
    features: np.ndarray,
) -> None:
    """Writes features in the standard ResNet TSV format (as the original extraction script).

    Args:
      path: the file to create.
      scans: [R] scan id of each record.
      viewpoints: [R] viewpoint id of each record.
      features: [R, 36, F] float, stored as base64 of little-endian float32.

    Raises:
      ValueError: mismatched lengths or a features array not shaped [R, 36, F].
    """
    features = np.asarray(features)
    if features.ndim != 3 or features.shape[1] != NUM_VIEWS:
        raise ValueError(f"features must be [R, {NUM_VIEWS}, F], got shape {features.shape}")
    if not len(scans) == len(viewpoints) == features.shape[0]:
        raise ValueError(
            f"{len(scans)} scans, {len(viewpoints)} viewpoints and {features.shape[0]} feature rows differ"
        )
    with fileio.atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="ascii") as f:
        writer = csv.DictWriter(f, delimiter="\t", fieldnames=TSV_FIELDNAMES)
        for scan, viewpoint, feature in zip(scans, viewpoints, features):
            writer.writerow({
                "scanId": scan,
                "viewpointId": viewpoint,
                "image_w": TSV_IMAGE_W,
                "image_h": TSV_IMAGE_H,
                "vfov": TSV_VFOV,
                "features": base64.b64encode(feature.astype("<f4").tobytes()).decode("ascii"),
            })


def _required_mask(world: World, required: np.ndarray | None) -> np.ndarray:
    real = world.viewpoint_mask
    if required is None:
        return real
    required = np.asarray(required)
    if required.shape != real.shape or required.dtype != bool:
        raise DataError(
            f"required must be a bool mask of shape {real.shape} (scans, viewpoint slots), got "
            f"{required.dtype} {required.shape}"
        )
    if np.any(required & ~real):
        s, v = np.argwhere(required & ~real)[0]
        raise DataError(f"required marks padding slot {v} of scan {world.scans[s]!r}, not a viewpoint")
    return required


def _slot_lookup(world: World) -> dict[tuple[str, str], tuple[int, int]]:
    return {
        (scan, vp): (s, v)
        for s, (scan, ids) in enumerate(zip(world.scans, world.viewpoint_ids))
        for v, vp in enumerate(ids)
    }


def _row_layout(present: np.ndarray) -> np.ndarray:
    """[S, V] int32 rows: 1, 2, ... over `present` slots in world order, ZERO_ROW elsewhere."""
    rows = np.full(present.shape, ZERO_ROW, dtype=np.int32)
    rows[present] = np.arange(1, int(present.sum()) + 1, dtype=np.int32)
    return rows


def _check_required(path: pathlib.Path, world: World, required: np.ndarray, present: np.ndarray) -> None:
    missing = np.argwhere(required & ~present)
    if len(missing):
        s, v = missing[0]
        raise DataError(
            f"{path}: {len(missing)} required viewpoint(s) have no features, the first is scan "
            f"{world.scans[s]!r} viewpoint {world.viewpoint_ids[s][v]!r}"
        )


def _result(
    source: str | pathlib.Path,
    kind: FeatureSource,
    world: World,
    present: np.ndarray,
    table: np.ndarray,
    num_skipped: int,
) -> tuple[FeatureTable, FeatureLoadReport]:
    """The table for `present` [S, V] slots, laid out by `_row_layout`, and its report."""
    absent = np.argwhere(world.viewpoint_mask & ~present)
    fallback = tuple((world.scans[s], world.viewpoint_ids[s][v]) for s, v in absent)
    report = FeatureLoadReport(
        str(source), kind, int(table.shape[-1]), int(present.sum()), fallback, num_skipped
    )
    return FeatureTable(rows=_row_layout(present), table=table), report


def _progress(world: World, enabled: bool, desc: str) -> tqdm.tqdm:
    return tqdm.tqdm(total=int(world.num_viewpoints.sum()), disable=not enabled, unit="viewpoint", desc=desc)


def _views_shape_error(where: str, num_floats: int, feature_size: int | None) -> DataError:
    if feature_size is None:
        return DataError(f"{where}: {num_floats} float32 values are not {NUM_VIEWS} views of equal size")
    return DataError(
        f"{where}: {num_floats} float32 values, expected {NUM_VIEWS} x {feature_size} = "
        f"{NUM_VIEWS * feature_size} (feature size {feature_size})"
    )


def _b64_decoded_length(field: str) -> int:
    """Bytes that a padded base64 string decodes to, without decoding it."""
    return len(field) // 4 * 3 - (len(field) - len(field.rstrip("=")))


def _tsv_records(path: pathlib.Path) -> Iterator[tuple[int, list[str]]]:
    """Yields (line number, fields) of each non-blank TSV line, one at a time."""
    previous_limit = csv.field_size_limit(_CSV_FIELD_LIMIT)
    try:
        with open(path, newline="", encoding="ascii") as f:
            reader = csv.reader(f, delimiter="\t")
            try:
                for fields in reader:
                    if fields:
                        yield reader.line_num, fields
            except (csv.Error, UnicodeDecodeError) as err:
                where = f"{path}, line {reader.line_num + 1}"
                raise DataError(f"{where}: not a feature TSV line ({err})") from err
    finally:
        csv.field_size_limit(previous_limit)


def _read_tsv(
    path: pathlib.Path, world: World, required: np.ndarray, feature_size: int | None, progress: bool
) -> tuple[FeatureTable, FeatureLoadReport]:
    lookup = _slot_lookup(world)
    real = world.viewpoint_mask
    # Preallocated for every viewpoint of the world; rows the file lacks are squeezed out after.
    slot_rows = _row_layout(real)
    seen_line = np.zeros(real.shape, dtype=np.int64)  # 0 = not yet read
    table = None
    num_skipped = 0
    # closing() runs the reader's cleanup (file, csv limit) at once when a record raises.
    with contextlib.closing(_tsv_records(path)) as records, _progress(world, progress, path.name) as bar:
        for line, fields in records:
            if len(fields) != len(TSV_FIELDNAMES):
                raise DataError(
                    f"{path}, line {line}: {len(fields)} tab-separated fields, expected "
                    f"{len(TSV_FIELDNAMES)} ({', '.join(TSV_FIELDNAMES)})"
                )
            scan, viewpoint, encoded = fields[0], fields[1], fields[5]
            where = f"{path}, line {line} (scan {scan!r} viewpoint {viewpoint!r})"
            num_bytes = _b64_decoded_length(encoded)
            if feature_size is None:
                if num_bytes <= 0 or num_bytes % (NUM_VIEWS * _BYTES_PER_FLOAT):
                    raise _views_shape_error(where, num_bytes // _BYTES_PER_FLOAT, None)
                feature_size = num_bytes // (NUM_VIEWS * _BYTES_PER_FLOAT)
            expected_bytes = NUM_VIEWS * feature_size * _BYTES_PER_FLOAT
            if num_bytes != expected_bytes:
                raise _views_shape_error(where, num_bytes // _BYTES_PER_FLOAT, feature_size)
            slot = lookup.get((scan, viewpoint))
            if slot is None:
                num_skipped += 1
                continue
            if seen_line[slot]:
                raise DataError(f"{where}: duplicate record, already read on line {seen_line[slot]}")
            try:
                raw = base64.b64decode(encoded)
            except binascii.Error as err:
                raise DataError(f"{where}: features are not valid base64 ({err})") from err
            if len(raw) != expected_bytes:
                raise _views_shape_error(where, len(raw) // _BYTES_PER_FLOAT, feature_size)
            if table is None:
                table = np.zeros((int(real.sum()) + 1, NUM_VIEWS, feature_size), dtype=np.float32)
            table[slot_rows[slot]] = np.frombuffer(raw, dtype="<f4").reshape(NUM_VIEWS, feature_size)
            seen_line[slot] = line
            bar.update(1)
    present = seen_line > 0
    _check_required(path, world, required, present)
    if feature_size is None:
        raise DataError(f"{path}: no feature records, so the feature size is unknown; pass feature_size")
    rows = _row_layout(present)
    if table is None:
        table = np.zeros((1, NUM_VIEWS, feature_size), dtype=np.float32)
    elif not present[real].all():
        table = _compact(table, slot_rows[present], rows[present])
    return _result(path, FeatureSource.TSV, world, present, table, num_skipped)


def _compact(table: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Moves rows `src` to `dst` (both increasing, dst <= src) in place and drops the tail."""
    for d, s in zip(dst.tolist(), src.tolist()):
        if d != s:
            table[d] = table[s]
    num_rows = int(dst[-1]) + 1 if len(dst) else 1
    # resize reallocates in place, so the table is never held twice. Without refcheck, because
    # the caller holds the same array; no view of it exists (rows were copied in by assignment).
    table.resize((num_rows, *table.shape[1:]), refcheck=False)
    return table


def _read_npz(
    path: pathlib.Path, world: World, required: np.ndarray, feature_size: int | None, progress: bool
) -> tuple[FeatureTable, FeatureLoadReport]:
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise DataError(f"{path}: cannot read npz archive: {err}") from err
    with archive:
        missing_keys = {"scan", "viewpoint", "features"} - set(archive.files)
        if missing_keys:
            raise DataError(
                f"{path}: missing array(s) {sorted(missing_keys)}; a feature npz holds scan [R], "
                f"viewpoint [R] and features [R, {NUM_VIEWS}, F] (it has {sorted(archive.files)})"
            )
        try:
            scans, viewpoints = archive["scan"], archive["viewpoint"]
        except ValueError as err:
            raise DataError(f"{path}: scan and viewpoint must be string arrays ({err})") from err
    strings = scans.dtype.kind in "US" and viewpoints.dtype.kind in "US"
    if scans.ndim != 1 or viewpoints.shape != scans.shape or not strings:
        raise DataError(
            f"{path}: scan and viewpoint must be string arrays of one shape [R], got "
            f"{scans.dtype} {scans.shape} and {viewpoints.dtype} {viewpoints.shape}"
        )
    with _NpyRows(path, "features") as reader:
        shape = reader.shape
        if len(shape) != 3 or shape[0] != len(scans) or shape[1] != NUM_VIEWS or reader.dtype.kind != "f":
            raise DataError(
                f"{path}: features must be float [{len(scans)}, {NUM_VIEWS}, F] to match {len(scans)} "
                f"scan/viewpoint entries, got {reader.dtype} {shape}"
            )
        if feature_size is not None and shape[2] != feature_size:
            raise DataError(f"{path}: features have size {shape[2]}, expected {feature_size}")
        feature_size = int(shape[2])
        lookup = _slot_lookup(world)
        present = np.zeros(world.viewpoint_mask.shape, dtype=bool)
        source_row = np.full(present.shape, -1, dtype=np.int64)
        num_skipped = 0
        for i, key in enumerate(zip(scans.astype(str).tolist(), viewpoints.astype(str).tolist())):
            slot = lookup.get(key)
            if slot is None:
                num_skipped += 1
            elif present[slot]:
                raise DataError(
                    f"{path}: scan {key[0]!r} viewpoint {key[1]!r} appears twice (entries "
                    f"{source_row[slot]} and {i})"
                )
            else:
                present[slot] = True
                source_row[slot] = i
        _check_required(path, world, required, present)
        rows = _row_layout(present)
        table = np.zeros((int(present.sum()) + 1, NUM_VIEWS, feature_size), dtype=np.float32)
        order = np.argsort(source_row[present], kind="stable")  # read the archive forwards only
        with _progress(world, progress, path.name) as bar:
            for src, dst in zip(source_row[present][order].tolist(), rows[present][order].tolist()):
                table[dst] = reader.row(src)
                bar.update(1)
    return _result(path, FeatureSource.NPZ, world, present, table, num_skipped)


class _NpyRows:
    """Reads rows of one array of an npz archive without loading the whole array."""

    def __init__(self, path: pathlib.Path, name: str):
        self._path, self._name = path, name
        self._zip = zipfile.ZipFile(path)
        self._file = self._zip.open(f"{name}.npy")
        self._whole = None
        try:
            version = np.lib.format.read_magic(self._file)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(self._file)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(self._file)
            else:
                shape, fortran, dtype = None, True, None
        except ValueError as err:
            self.close()
            raise DataError(f"{path}: {name} is not a valid .npy member ({err})") from err
        if fortran or dtype.hasobject:
            # Rows of a Fortran-ordered array are not contiguous: fall back to a whole load.
            try:
                self._whole = np.load(path, allow_pickle=False)[name]
            except ValueError as err:
                self.close()
                raise DataError(f"{path}: cannot read {name} ({err})") from err
            shape, dtype = self._whole.shape, self._whole.dtype
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)
        self._offset = self._file.tell()
        self._row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize

    def row(self, i: int) -> np.ndarray:
        if self._whole is not None:
            return self._whole[i]
        self._file.seek(self._offset + i * self._row_bytes)
        raw = self._file.read(self._row_bytes)
        if len(raw) != self._row_bytes:
            raise DataError(f"{self._path}: {self._name} is truncated at row {i}")
        return np.frombuffer(raw, dtype=self.dtype).reshape(self.shape[1:])

    def close(self) -> None:
        self._file.close()
        self._zip.close()

    def __enter__(self) -> "_NpyRows":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _read_hdf5(
    path: pathlib.Path, world: World, required: np.ndarray, feature_size: int | None, progress: bool
) -> tuple[FeatureTable, FeatureLoadReport]:
    try:
        import h5py  # the optional extra: only HDF5 users need it
    except ImportError as err:
        raise ImportError(
            f"{path}: reading HDF5 features needs h5py, which is not installed: pip install h5py "
            "(or pip install 'egp_jax[hdf5]')"
        ) from err
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        raise DataError(f"{path}: cannot open HDF5 file: {err}") from err
    with h5:
        keys = {
            (s, v): f"{world.scans[s]}_{world.viewpoint_ids[s][v]}"
            for s, v in np.argwhere(world.viewpoint_mask)
        }
        present = np.zeros(world.viewpoint_mask.shape, dtype=bool)
        for slot, key in keys.items():
            present[slot] = key in h5
        _check_required(path, world, required, present)
        rows = _row_layout(present)
        num_skipped = len(h5) - int(present.sum())  # datasets for viewpoints outside the world
        table = None
        with _progress(world, progress, path.name) as bar:
            for slot, key in keys.items():
                if not present[slot]:
                    continue
                values = np.asarray(h5[key][()])
                if feature_size is None and values.ndim == 2 and values.shape[0] == NUM_VIEWS:
                    feature_size = int(values.shape[1])
                if values.shape != (NUM_VIEWS, feature_size):
                    raise DataError(
                        f"{path}: dataset {key!r} has shape {values.shape}, expected "
                        f"({NUM_VIEWS}, {feature_size if feature_size is not None else 'F'})"
                    )
                if table is None:
                    table = np.zeros((int(present.sum()) + 1, NUM_VIEWS, feature_size), dtype=np.float32)
                table[rows[slot]] = values
                bar.update(1)
    if feature_size is None:
        raise DataError(
            f"{path}: no dataset for any viewpoint of the world, so the feature size is unknown; "
            "pass feature_size"
        )
    if table is None:
        table = np.zeros((1, NUM_VIEWS, feature_size), dtype=np.float32)
    return _result(path, FeatureSource.HDF5, world, present, table, num_skipped)


def synthetic_seed(seed: int, scan: str, viewpoint: str) -> np.random.SeedSequence:
    """The seed of one viewpoint's synthetic features: independent of which scans are loaded."""
    digest = hashlib.blake2b(f"{scan}/{viewpoint}".encode(), digest_size=8).digest()
    return np.random.SeedSequence([seed, int.from_bytes(digest, "little")])


def _synthetic(
    world: World, feature_size: int | None, seed: int, progress: bool
) -> tuple[FeatureTable, FeatureLoadReport]:
    feature_size = DEFAULT_SYNTHETIC_SIZE if feature_size is None else feature_size
    if feature_size <= 0:
        raise DataError(f"synthetic features need a positive feature_size, got {feature_size}")
    present = world.viewpoint_mask
    rows = _row_layout(present)
    table = np.zeros((int(present.sum()) + 1, NUM_VIEWS, feature_size), dtype=np.float32)
    with _progress(world, progress, "synthetic features") as bar:
        for s, v in np.argwhere(present):
            rng = np.random.default_rng(synthetic_seed(seed, world.scans[s], world.viewpoint_ids[s][v]))
            rng.random(out=table[rows[s, v]], dtype=np.float32)
            bar.update(1)
    return _result("synthetic", FeatureSource.SYNTHETIC, world, present, table, 0)
