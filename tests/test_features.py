"""Tests for egp_jax.env.features: every source, alignment to the World, errors and memory."""
import base64
import csv
import pathlib
import sys
import tracemalloc

import numpy as np
import pytest

try:
    import h5py
except ImportError:  # the optional hdf5 extra: its tests skip, saying why
    h5py = None

from egp_jax.env import features as F
from egp_jax.env.world import ScanGraph, World, load_world
from egp_jax.errors import DataError

SCANS_3 = ("GdvgFV5R1Z5", "YmJkqBEsHnH", "gZ6f7yhEvPG")


def chain_graph(scan: str, num: int) -> ScanGraph:
    """A path graph of `num` viewpoints one metre apart, ids `<scan>_vp<k>`."""
    return ScanGraph(
        scan=scan,
        viewpoint_ids=tuple(f"{scan}_vp{k:02d}" for k in range(num)),
        positions=np.stack([np.arange(num, dtype=float), np.zeros(num), np.zeros(num)], axis=1),
        heights=np.full(num, 1.5),
        edges=np.stack([np.arange(num - 1), np.arange(1, num)], axis=1).astype(np.int64),
    )


def small_world(*sizes_by_scan: tuple[str, int]) -> World:
    return World.from_graphs([chain_graph(s, n) for s, n in sizes_by_scan])


def all_records(world: World, feature_size: int, seed: int = 0):
    """(scans, viewpoints, features [R, 36, F]) for every viewpoint of `world`, world order."""
    scans = [s for s, ids in zip(world.scans, world.viewpoint_ids) for _ in ids]
    viewpoints = [v for ids in world.viewpoint_ids for v in ids]
    values = np.random.default_rng(seed).normal(size=(len(scans), 36, feature_size)).astype(np.float32)
    return scans, viewpoints, values


def lookup(table, world: World, scan: str, viewpoint: str) -> np.ndarray:
    s = world.scan_index(scan)
    return table.table[table.rows[s, world.viewpoint_index(s, viewpoint)]]


def write_npz(path, scans, viewpoints, values, compressed=False, **extra):
    save = np.savez_compressed if compressed else np.savez
    save(path, scan=np.array(scans), viewpoint=np.array(viewpoints), features=values, **extra)


needs_h5py = pytest.mark.skipif(
    h5py is None, reason="h5py is not installed, and the HDF5 reader is tested only on files h5py writes: "
    "pip install -e .[hdf5] (requirements.txt pins it for the tests)")


def write_h5(path, scans, viewpoints, values, **dataset_options):
    """The layout the HDF5 reader reads, written by h5py: one [36, F] dataset per viewpoint,
    named `<scan>_<viewpoint>` (`dataset_options`: h5py's, e.g. chunks and compression)."""
    with h5py.File(path, "w") as f:
        for s, v, x in zip(scans, viewpoints, values):
            f.create_dataset(f"{s}_{v}", data=x, **dataset_options)


WRITERS = {
    "tsv": (".tsv", F.write_tsv),
    "npz": (".npz", write_npz),
    "npz_compressed": (".npz", lambda p, s, v, x: write_npz(p, s, v, x, compressed=True)),
    "npz_fortran": (".npz", lambda p, s, v, x: write_npz(p, s, v, np.asfortranarray(x))),
    "h5": (".h5", write_h5),
    # float64 values in gzip-compressed chunks of six views: read as float32 (exact here).
    "h5_gzip_float64": (".h5", lambda p, s, v, x: write_h5(
        p, s, v, np.asarray(x, np.float64), chunks=(6, np.shape(x)[-1]), compression="gzip")),
}
# The writers as test parameters; the HDF5 ones skip, with the reason, where h5py is missing.
FORMATS = [pytest.param(name, marks=needs_h5py) if suffix == ".h5" else name
           for name, (suffix, _) in sorted(WRITERS.items())]


@pytest.mark.parametrize(
    "name, expected",
    [
        ("ResNet-152-imagenet.tsv", F.FeatureSource.TSV),
        (pathlib.Path("/data/feats.TSV"), F.FeatureSource.TSV),
        ("efficientnet_b4_3scans.npz", F.FeatureSource.NPZ),
        ("feats.h5", F.FeatureSource.HDF5),
        ("dir.with.dots/feats.hdf5", F.FeatureSource.HDF5),
        ("synthetic", F.FeatureSource.SYNTHETIC),
        ("Synthetic", F.FeatureSource.SYNTHETIC),
        ("none", F.FeatureSource.NONE),
        ("NONE", F.FeatureSource.NONE),
        (F.FeatureSource.NPZ, F.FeatureSource.NPZ),
    ],
)
def test_detect_source(name, expected):
    assert F.detect_source(name) is expected


@pytest.mark.parametrize("name", ["feats.csv", "feats", "synthetic.txt", "nothing"])
def test_detect_source_rejects_unknown(name):
    with pytest.raises(DataError, match=r"\.npz.*synthetic"):
        F.detect_source(name)


def test_tsv_round_trip_aligned_to_world_order(tmp_path):
    world = small_world(("scanA", 3), ("scanB", 2))
    scans, viewpoints, values = all_records(world, feature_size=8)
    order = [4, 0, 3, 1, 2]  # file order differs from world order
    extra = np.full((1, 36, 8), 7.0, np.float32)  # a scan outside the world: skipped
    path = tmp_path / "feats.tsv"
    F.write_tsv(
        path, [scans[i] for i in order] + ["other"], [viewpoints[i] for i in order] + ["x"],
        np.concatenate([values[order], extra]),
    )
    table, report = F.load_features_with_report(path, world)
    assert table.table.shape == (6, 36, 8) and table.table.dtype == np.float32
    np.testing.assert_array_equal(table.table[F.ZERO_ROW], 0.0)
    np.testing.assert_array_equal(table.rows, [[1, 2, 3], [4, 5, 0]])  # world order; padding -> 0
    for scan, viewpoint, value in zip(scans, viewpoints, values):
        np.testing.assert_array_equal(lookup(table, world, scan, viewpoint), value)
    assert (report.feature_size, report.num_loaded, report.num_skipped, report.num_fallbacks) == (8, 5, 1, 0)
    assert report.kind is F.FeatureSource.TSV


def test_write_tsv_reads_back_as_the_original_code_does(tmp_path):
    """The original loader: csv.DictReader(fieldnames=...) + np.frombuffer(b64decode).reshape."""
    world = small_world(("scanA", 2))
    scans, viewpoints, values = all_records(world, feature_size=5)
    path = tmp_path / "feats.tsv"
    F.write_tsv(path, scans, viewpoints, values)
    with open(path, newline="") as f:
        records = list(csv.DictReader(f, delimiter="\t", fieldnames=list(F.TSV_FIELDNAMES)))
    assert [(r["scanId"], r["viewpointId"]) for r in records] == list(zip(scans, viewpoints))
    assert [(int(r["image_w"]), int(r["image_h"]), int(r["vfov"])) for r in records] == [(640, 480, 60)] * 2
    for r, value in zip(records, values):
        decoded = np.frombuffer(base64.b64decode(r["features"]), dtype=np.float32).reshape(36, 5)
        np.testing.assert_array_equal(decoded, value)


def test_reads_hand_written_tsv_with_unix_line_ends(tmp_path):
    world = small_world(("scanA", 2))
    value = np.arange(36 * 3, dtype="<f4").reshape(36, 3)
    encoded = base64.b64encode(value.tobytes()).decode()
    path = tmp_path / "feats.tsv"
    line = "scanA\t{}\t640\t480\t60\t" + encoded + "\n"
    path.write_text(line.format("scanA_vp01") + "\n" + line.format("scanA_vp00"))  # a blank line between
    table = F.load_features(path, world)
    np.testing.assert_array_equal(table.table[table.rows[0]], np.stack([value, value]))


def bad_size_tsv(tmp_path, bad_scan):
    """Three records, the third (line 3) holding 36 x 7 floats instead of 36 x 8."""
    path = tmp_path / "feats.tsv"
    F.write_tsv(path, ["scanA"] * 2, ["scanA_vp00", "scanA_vp01"], np.ones((2, 36, 8), np.float32))
    with open(path, "a", newline="") as f:
        encoded = base64.b64encode(np.ones((36, 7), "<f4").tobytes()).decode()
        csv.writer(f, delimiter="\t").writerow([bad_scan, "scanA_vp02", 640, 480, 60, encoded])
    return path


@pytest.mark.parametrize("bad_scan", ["scanA", "not_in_world"])
def test_tsv_wrong_sized_record_names_line_and_sizes(tmp_path, bad_scan):
    world = small_world(("scanA", 3))
    path = bad_size_tsv(tmp_path, bad_scan)
    with pytest.raises(DataError, match=rf"{path}, line 3 .*252 float32 values, expected 36 x 8 = 288"):
        F.load_features(path, world)


@pytest.mark.parametrize(
    "contents, feature_size, message",
    [
        ("one\ttwo\n", None, r"line 1: 2 tab-separated fields, expected 6"),
        ("scanA\tscanA_vp00\t640\t480\t60\t" + base64.b64encode(b"\0" * 40).decode() + "\n", None,
         r"line 1 .*10 float32 values are not 36 views"),
        ("scanA\tscanA_vp00\t640\t480\t60\t" + base64.b64encode(b"\0" * 36 * 4 * 2).decode() + "\n", 3,
         r"line 1 .*72 float32 values, expected 36 x 3 = 108"),
        ("", None, r"no feature records"),
    ],
)
def test_tsv_malformed(tmp_path, contents, feature_size, message):
    world = small_world(("scanA", 1))
    path = tmp_path / "bad.tsv"
    path.write_text(contents)
    with pytest.raises(DataError, match=message):
        F.load_features(path, world, required=np.zeros((1, 1), bool), feature_size=feature_size)


def test_tsv_duplicate_record(tmp_path):
    world = small_world(("scanA", 2))
    path = tmp_path / "dup.tsv"
    F.write_tsv(path, ["scanA"] * 3, ["scanA_vp00", "scanA_vp01", "scanA_vp00"], np.zeros((3, 36, 2)))
    with pytest.raises(DataError, match=r"line 3 .*duplicate record, already read on line 1"):
        F.load_features(path, world)


@pytest.mark.parametrize("fmt", FORMATS)
def test_missing_required_viewpoint(tmp_path, fmt):
    world = small_world(("scanA", 3), ("scanB", 2))
    scans, viewpoints, values = all_records(world, feature_size=4)
    keep = [0, 2, 3]  # scanA_vp01 and scanB_vp01 are absent
    suffix, write = WRITERS[fmt]
    path = tmp_path / f"feats{suffix}"
    write(path, [scans[i] for i in keep], [viewpoints[i] for i in keep], values[keep])
    message = rf"{path}: 2 required viewpoint\(s\) .* scan 'scanA' viewpoint 'scanA_vp01'"
    with pytest.raises(DataError, match=message):
        F.load_features(path, world)


@pytest.mark.parametrize("fmt", FORMATS)
def test_absent_not_required_viewpoints_share_the_zero_row(tmp_path, fmt):
    world = small_world(("scanA", 3), ("scanB", 2))
    scans, viewpoints, values = all_records(world, feature_size=4)
    keep = [0, 2, 3]
    suffix, write = WRITERS[fmt]
    path = tmp_path / f"feats{suffix}"
    write(path, [scans[i] for i in keep], [viewpoints[i] for i in keep], values[keep])
    required = world.viewpoint_mask.copy()
    required[0, 1] = required[1, 1] = False
    table, report = F.load_features_with_report(path, world, required=required)
    assert table.table.shape == (4, 36, 4)  # three loaded rows + the zero row, nothing else
    np.testing.assert_array_equal(table.rows, [[1, 0, 2], [3, 0, 0]])
    np.testing.assert_array_equal(table.table[0], 0.0)
    for i in keep:
        np.testing.assert_array_equal(lookup(table, world, scans[i], viewpoints[i]), values[i])
    assert report.fallback_viewpoints == (("scanA", "scanA_vp01"), ("scanB", "scanB_vp01"))
    assert (report.num_fallbacks, report.num_loaded) == (2, 3)


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_round_trips(tmp_path, fmt):
    world = small_world(("scanA", 3), ("scanB", 2))
    scans, viewpoints, values = all_records(world, feature_size=6)
    order = [3, 1, 4, 0, 2]
    suffix, write = WRITERS[fmt]
    path = tmp_path / f"feats{suffix}"
    write(path, [scans[i] for i in order] + ["zzz"], [viewpoints[i] for i in order] + ["v"],
          np.concatenate([values[order], np.ones((1, 36, 6), np.float32)]))
    table, report = F.load_features_with_report(path, world)
    np.testing.assert_array_equal(table.rows, [[1, 2, 3], [4, 5, 0]])
    np.testing.assert_array_equal(table.table, np.concatenate([np.zeros((1, 36, 6), np.float32), values]))
    assert (report.num_loaded, report.num_skipped, report.num_fallbacks) == (5, 1, 0)


@pytest.mark.parametrize(
    "arrays, message",
    [
        ({"scan": ["scanA"], "features": np.zeros((1, 36, 2))}, r"missing array\(s\) \['viewpoint'\]"),
        ({"scan": ["scanA"], "viewpoint": ["scanA_vp00"], "features": np.zeros((1, 35, 2))},
         r"features must be float \[1, 36, F\]"),
        ({"scan": ["scanA"] * 2, "viewpoint": ["a", "b"], "features": np.zeros((1, 36, 2))},
         r"features must be float \[2, 36, F\]"),
        ({"scan": ["scanA"], "viewpoint": ["scanA_vp00"], "features": np.zeros((1, 36, 2), np.int32)},
         r"features must be float"),
        ({"scan": ["scanA"], "viewpoint": ["a", "b"], "features": np.zeros((1, 36, 2))}, r"one shape \[R\]"),
        ({"scan": ["scanA"] * 2, "viewpoint": ["scanA_vp00"] * 2, "features": np.zeros((2, 36, 2))},
         r"'scanA_vp00' appears twice"),
    ],
)
def test_npz_validation(tmp_path, arrays, message):
    world = small_world(("scanA", 1))
    path = tmp_path / "bad.npz"
    np.savez(path, **{k: np.asarray(v) for k, v in arrays.items()})
    with pytest.raises(DataError, match=message):
        F.load_features(path, world)


@pytest.mark.parametrize(
    "suffix, write, message",
    [
        (".npz", write_npz, r"features have size 5, expected 3"),
        pytest.param(".h5", write_h5, r"dataset 'scanA_scanA_vp00' has shape \(36, 5\), expected \(36, 3\)",
                     marks=needs_h5py),
    ],
)
def test_feature_size_mismatch_for_npz_and_h5(tmp_path, suffix, write, message):
    path = tmp_path / f"feats{suffix}"
    write(path, ["scanA"], ["scanA_vp00"], np.zeros((1, 36, 5), np.float32))
    with pytest.raises(DataError, match=message):
        F.load_features(path, small_world(("scanA", 1)), feature_size=3)


def test_real_npz_three_scans(shared_data):
    path = shared_data / "features_3scans" / "efficientnet_b4_3scans.npz"
    world = load_world(shared_data / "connectivity", scans=SCANS_3)
    table, report = F.load_features_with_report(path, world)
    with np.load(path) as archive:
        scans, viewpoints, values = archive["scan"], archive["viewpoint"], archive["features"]
    assert world.num_viewpoints.sum() == len(scans) == 31
    assert table.table.shape == (32, 36, 1792) and report.feature_size == 1792
    assert (report.num_loaded, report.num_fallbacks, report.num_skipped) == (31, 0, 0)
    for scan, viewpoint, value in zip(scans, viewpoints, values):
        np.testing.assert_array_equal(lookup(table, world, str(scan), str(viewpoint)), value)
    np.testing.assert_array_equal(table.rows[world.viewpoint_mask], np.arange(1, 32))


def test_synthetic_is_deterministic_per_viewpoint():
    a = F.load_features("synthetic", small_world(("scanA", 3), ("scanB", 2)), feature_size=16)
    b = F.load_features("synthetic", small_world(("scanB", 2)), feature_size=16)
    c = F.load_features("synthetic", small_world(("scanC", 4), ("scanB", 2)), feature_size=16)
    np.testing.assert_array_equal(a.table[a.rows[1, :2]], b.table[b.rows[0, :2]])
    np.testing.assert_array_equal(a.table[a.rows[1, :2]], c.table[c.rows[1, :2]])
    assert not np.array_equal(a.table[a.rows[1, 0]], a.table[a.rows[1, 1]])
    other_seed = F.load_features("synthetic", small_world(("scanB", 2)), feature_size=16, seed=1)
    assert not np.array_equal(other_seed.table[1], b.table[1])
    np.testing.assert_array_equal(a.table[0], 0.0)
    assert a.table.dtype == np.float32 and a.table.min() >= 0.0 and a.table.max() < 1.0
    assert a.table[1:].std() > 0.2  # uniform [0, 1): std 0.29
    default = F.load_features("synthetic", small_world(("scanB", 1)))
    assert default.table.shape == (2, 36, F.DEFAULT_SYNTHETIC_SIZE)


def test_none_source_gives_no_table():
    world = small_world(("scanA", 2))
    table, report = F.load_features_with_report("none", world)
    assert table is None and report.kind is F.FeatureSource.NONE and report.feature_size == 0


def test_table_feeds_sim_params():
    world = small_world(("scanA", 3), ("scanB", 2))
    table = F.load_features("synthetic", world, feature_size=4)
    params = world.sim_params(table)
    assert params.feature_size == 4
    np.testing.assert_array_equal(np.asarray(params.features)[np.asarray(params.feature_rows)[1, 1]],
                                  table.table[table.rows[1, 1]])


@pytest.mark.parametrize(
    "required, message",
    [
        (np.ones((2, 2), bool), r"shape \(2, 3\)"),
        (np.ones((2, 3), np.int32), r"bool mask"),
        (np.ones((2, 3), bool), r"padding slot 2 of scan 'scanB'"),
    ],
)
def test_required_mask_validation(required, message):
    with pytest.raises(DataError, match=message):
        world = small_world(("scanA", 3), ("scanB", 2))
        F.load_features("synthetic", world, required=required, feature_size=2)


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match=r"absent\.tsv: feature file not found"):
        F.load_features(tmp_path / "absent.tsv", small_world(("scanA", 1)))


def test_hdf5_without_h5py_says_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "h5py", None)  # makes `import h5py` raise ImportError
    path = tmp_path / "feats.h5"
    path.write_bytes(b"")
    with pytest.raises(ImportError, match=r"pip install h5py"):
        F.load_features(path, small_world(("scanA", 1)))


@needs_h5py
def test_a_file_that_is_not_hdf5_names_the_file(tmp_path):
    path = tmp_path / "feats.h5"
    F.write_tsv(path, ["scanA"], ["scanA_vp00"], np.zeros((1, 36, 2)))  # a TSV under an HDF5 name
    with pytest.raises(DataError, match=rf"{path}: cannot open HDF5 file"):
        F.load_features(path, small_world(("scanA", 1)))


@needs_h5py
def test_hdf5_datasets_of_the_wrong_shape_are_named(tmp_path):
    world = small_world(("scanA", 2))
    path = tmp_path / "feats.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("scanA_scanA_vp00", data=np.zeros((36, 4), np.float32))
        f.create_dataset("scanA_scanA_vp01", data=np.zeros((36 * 4,), np.float32))  # flattened
    with pytest.raises(DataError, match=r"dataset 'scanA_scanA_vp01' has shape \(144,\), expected \(36, 4\)"):
        F.load_features(path, world)


def tsv_load_peak(tmp_path, num_viewpoints: int, drop: int) -> tuple[int, int]:
    """(peak bytes traced while loading, table bytes) for a TSV of one scan's viewpoints, F = 2048,
    the first `drop` of them absent and not required (so the table is squeezed after streaming)."""
    world = small_world(("scanA", num_viewpoints))
    scans, viewpoints, values = all_records(world, feature_size=2048)
    path = tmp_path / f"big{num_viewpoints}.tsv"
    F.write_tsv(path, scans[drop:], viewpoints[drop:], values[drop:])
    required = world.viewpoint_mask.copy()
    required[0, :drop] = False
    del values
    tracemalloc.start()
    try:
        table = F.load_features(path, world, required=required)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert table.table.shape == (num_viewpoints - drop + 1, 36, 2048)
    return peak, table.table.nbytes


@pytest.mark.parametrize("drop", [0, 4])
def test_tsv_streaming_peak_memory_is_one_table_plus_a_constant(tmp_path, drop):
    """Holding the file (or a second table) would make the overhead grow with the file; streaming
    keeps it at a few records' worth (csv's line and field buffers), whatever the file's size."""
    record = 36 * 2048 * 4
    peak_small, table_small = tsv_load_peak(tmp_path, 8, drop)
    peak_large, table_large = tsv_load_peak(tmp_path, 40, drop)
    assert (peak_large - table_large) - (peak_small - table_small) < record
    assert peak_large < 1.5 * table_large, (peak_large, table_large)
