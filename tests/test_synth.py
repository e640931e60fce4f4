"""Tests of the embedded benchmark generator (egp_jax.env.synth)."""
import base64
import csv
import hashlib
import json
import math
import os
import pathlib
import re
import signal
import subprocess
import sys

import networkx as nx
import numpy as np
import pytest

from egp_jax.env import episodes, synth
from egp_jax.env.dataset import DataConfig, load_dataset
from egp_jax.env import features as feature_io
from egp_jax.env.synth import dataset, houses, instructions, objects, paths
from egp_jax.env.synth import features as synth_features
from egp_jax.env.synth.houses import RoomType
from egp_jax.env.tokenizer import Vocabulary, tokenize
from egp_jax.env.world import load_world
from egp_jax.errors import DataError

SPLITS = ("train", "val_seen", "val_unseen", "test")
REPO = pathlib.Path(__file__).resolve().parents[1]


def _all_files(root: pathlib.Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("synth_a")
    synth.generate(out, seed=0, size="small", progress=False)
    return out


@pytest.fixture(scope="module")
def entries(data) -> dict[str, list[dict]]:
    return {s: episodes.load_r2r_entries(episodes.split_path(data, s)) for s in SPLITS}


@pytest.fixture(scope="module")
def world(data):
    return load_world(data / "connectivity")


@pytest.fixture(scope="module")
def buildings() -> list[dataset.Building]:
    """Buildings drawn straight from the generator, more than `small` holds, all floor counts."""
    return [dataset.make_building(7, i, f"scan{i:07d}", "train") for i in range(24)]


# --- determinism and files --------------------------------------------------------------------


def test_same_seed_gives_identical_bytes(data, tmp_path):
    synth.generate(tmp_path, seed=0, size="small", progress=False)
    first, again = _all_files(data), _all_files(tmp_path)
    assert sorted(first) == sorted(again)
    assert [name for name in first if first[name] != again[name]] == []


def test_different_seed_gives_different_worlds(data, tmp_path):
    synth.generate(tmp_path, seed=1, size="small", progress=False)
    scans_a = (data / "connectivity" / "scans.txt").read_text().split()
    scans_b = (tmp_path / "connectivity" / "scans.txt").read_text().split()
    assert set(scans_a).isdisjoint(scans_b)
    sizes_a = sorted(len(json.loads(p.read_text())) for p in (data / "connectivity").glob("*_connectivity.json"))
    sizes_b = sorted(len(json.loads(p.read_text())) for p in (tmp_path / "connectivity").glob("*_connectivity.json"))
    assert sizes_a != sizes_b


def test_feature_size_and_tsv_change_only_the_features(data, world, tmp_path):
    synth.generate(tmp_path, seed=0, size="small", feature_size=8, write_tsv=True, progress=False)
    first, other = _all_files(data), _all_files(tmp_path)
    for name in first:
        if name.startswith(("connectivity/", "R2R/", "vocab/")):
            assert first[name] == other[name], name
    npz = feature_io.load_features(tmp_path / dataset.FEATURES_NPZ, world)
    tsv = feature_io.load_features(tmp_path / dataset.FEATURES_TSV, world)
    assert npz.table.shape[1:] == (36, 8)
    np.testing.assert_array_equal(npz.rows, tsv.rows)
    np.testing.assert_array_equal(npz.table, tsv.table)
    # The original R2R code's reader: csv.DictReader with these field names, base64 float32.
    with open(tmp_path / dataset.FEATURES_TSV, newline="") as f:
        first_row = next(csv.DictReader(f, delimiter="\t", fieldnames=list(feature_io.TSV_FIELDNAMES)))
    vector = np.frombuffer(base64.b64decode(first_row["features"]), dtype=np.float32).reshape(36, 8)
    assert int(first_row["image_w"]) == 640 and int(first_row["vfov"]) == 60
    s = world.scan_index(first_row["scanId"])
    v = world.viewpoint_index(s, first_row["viewpointId"])
    np.testing.assert_array_equal(vector, npz.table[npz.rows[s, v]])


def test_unknown_size_lists_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="small, default, large"):
        synth.generate(tmp_path, size="huge", progress=False)


def test_regenerating_removes_the_earlier_generations_stale_files_and_nothing_else(tmp_path):
    """Regenerated with another seed and no TSV, the folder loses exactly the earlier
    generation's files that the new one does not write; a file of the user's stays."""
    first = synth.generate(tmp_path, seed=1, size="small", write_tsv=True, progress=False)
    mine = tmp_path / "connectivity" / "notes.txt"
    mine.write_text("the user's own file")
    second = synth.generate(tmp_path, seed=0, size="small", progress=False)
    stale = set(first["files"]) - set(second["files"])
    assert dataset.FEATURES_TSV in stale and any(f.startswith("connectivity/") for f in stale)
    assert not any((tmp_path / f).exists() for f in stale)
    assert all((tmp_path / f).is_file() for f in second["files"])
    assert mine.read_text() == "the user's own file"
    assert not (tmp_path / dataset.INCOMPLETE_MARKER).exists()


def test_a_folder_of_someone_elses_files_is_refused_before_anything_is_written(tmp_path):
    real = tmp_path / "real"
    graph = real / "connectivity" / "17DRP5sb8fy_connectivity.json"
    graph.parent.mkdir(parents=True)
    graph.write_text("[]")
    (real / "R2R").mkdir()
    (real / "R2R" / "R2R_train.json").write_text("[]")
    before = {p: p.read_bytes() for p in real.rglob("*") if p.is_file()}
    with pytest.raises(DataError, match="did not write"):
        synth.generate(real, seed=0, size="small", progress=False)
    assert {p: p.read_bytes() for p in real.rglob("*") if p.is_file()} == before


def test_an_interrupted_generation_is_seen_by_the_loader_and_regenerated(tmp_path):
    """Killed while writing the features (SIGKILL at the npz's atomic rename), the folder keeps
    its in-progress marker: loading it is an error naming the cause, generating again finishes
    it, byte-identical to an uninterrupted generation."""
    out = tmp_path / "synth_small"
    code = ("from egp_jax.env import synth; import sys; "
            f"synth.generate({str(out)!r}, seed=0, size='small', progress=False)")
    env = dict(os.environ, EGP_FAULT_AT="write:synth_features.npz")
    killed = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, cwd=REPO)
    assert killed.returncode == -signal.SIGKILL, killed.stderr.decode()[-2000:]
    assert (out / dataset.INCOMPLETE_MARKER).is_file() and not (out / "manifest.json").exists()
    assert not (out / dataset.FEATURES_NPZ).exists()  # the atomic write left no half file
    cfg = DataConfig(data_dir=str(out), features="auto")
    with pytest.raises(DataError, match="interrupted"):
        load_dataset(cfg, ["train"])
    again = synth.generate(out, seed=0, size="small", progress=False)
    reference = synth.generate(tmp_path / "reference", seed=0, size="small", progress=False)
    assert again["files"] == reference["files"]


def test_manifest_counts_and_hashes(data, entries):
    manifest = json.loads((data / "manifest.json").read_text())
    preset = synth.SIZES["small"]
    assert manifest["seed"] == 0 and manifest["size"] == "small" and manifest["version"] == synth.GENERATOR_VERSION
    counts = manifest["counts"]
    assert counts["buildings"] == preset.train_buildings + preset.unseen_buildings + preset.test_buildings
    for split in SPLITS:
        assert counts[split]["paths"] == len(entries[split])
        assert counts[split]["instructions"] == sum(len(e["instructions"]) for e in entries[split])
    assert counts["train"]["paths"] == preset.train_buildings * preset.train_paths
    assert len(manifest["scans"]["train"]) == preset.train_buildings
    for name, info in manifest["files"].items():
        raw = (data / name).read_bytes()
        assert info["bytes"] == len(raw) and info["sha256"] == hashlib.sha256(raw).hexdigest()


def test_names_look_like_matterport_ids(data, world):
    scans = (data / "connectivity" / "scans.txt").read_text().split()
    assert scans == sorted(scans) == list(world.scans)
    assert all(re.fullmatch(r"[0-9A-Za-z]{11}", s) for s in scans)
    for ids in world.viewpoint_ids:
        assert all(re.fullmatch(r"[0-9a-f]{32}", v) for v in ids)


def test_splits_use_their_own_buildings(data, entries):
    manifest = json.loads((data / "manifest.json").read_text())
    scans = {s: {e["scan"] for e in entries[s]} for s in SPLITS}
    assert scans["train"] == scans["val_seen"] == set(manifest["scans"]["train"])
    assert scans["val_unseen"] == set(manifest["scans"]["val_unseen"])
    assert scans["test"] == set(manifest["scans"]["test"])
    assert scans["train"].isdisjoint(scans["val_unseen"] | scans["test"])
    assert scans["val_unseen"].isdisjoint(scans["test"])
    train_pairs = {(e["scan"], frozenset((e["path"][0], e["path"][-1]))) for e in entries["train"]}
    seen_pairs = {(e["scan"], frozenset((e["path"][0], e["path"][-1]))) for e in entries["val_seen"]}
    assert train_pairs.isdisjoint(seen_pairs)
    ids = [e["path_id"] for s in SPLITS for e in entries[s]]
    assert len(ids) == len(set(ids))


def test_test_split_has_the_released_format(entries, shared_data):
    real = json.loads((shared_data / "R2R" / "R2R_test.json").read_text())
    assert all(set(e) == set(real[0]) for e in entries["test"])
    assert all(len(e["path"]) == 1 for e in entries["test"])
    real_train = json.loads((shared_data / "R2R" / "R2R_train.json").read_text())
    assert all(set(e) == set(real_train[0]) for e in entries["train"])


def test_every_split_passes_the_episode_reader(data, entries, world):
    vocab = Vocabulary.from_file(data / "vocab" / "train_vocab.txt")
    for split in SPLITS:
        episode_set = episodes.build_episodes(entries[split], world, vocab, source=split)
        assert len(episode_set) == 3 * len(entries[split])
        assert episode_set.has_reference.all() == (split != "test")


# --- graphs ----------------------------------------------------------------------------------


def test_connectivity_files_are_well_formed(data):
    num_excluded = 0
    for path in sorted((data / "connectivity").glob("*_connectivity.json")):
        raw = json.loads(path.read_text())
        n = len(raw)
        unob = np.array([e["unobstructed"] for e in raw])
        vis = np.array([e["visible"] for e in raw])
        assert unob.shape == vis.shape == (n, n)
        np.testing.assert_array_equal(unob, unob.T)
        assert not np.diag(unob).any() and not np.diag(vis).any()
        assert not (unob & ~vis).any(), "visible must contain unobstructed"
        pose = np.array([e["pose"] for e in raw]).reshape(n, 4, 4)
        np.testing.assert_array_equal(pose[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))
        rot = pose[:, :3, :3]
        np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.tile(np.eye(3), (n, 1, 1)), atol=1e-4)
        heights = np.array([e["height"] for e in raw])
        assert ((heights > 0.5) & (heights < 1.7)).all()
        num_excluded += sum(not e["included"] for e in raw)
    assert num_excluded >= 1


@pytest.mark.parametrize("index", range(24))
def test_graph_is_connected_symmetric_and_bounded(buildings, index):
    b = buildings[index]
    g = b.graph
    inc = np.flatnonzero(g.included)
    nxg = nx.Graph()
    nxg.add_nodes_from(inc.tolist())
    nxg.add_edges_from(g.edges().tolist())
    assert nx.is_connected(nxg)
    assert max(d for _, d in nxg.degree()) <= 13
    np.testing.assert_array_equal(g.unobstructed, g.unobstructed.T)
    assert not (g.unobstructed & ~g.visible).any()
    # Edges join the same room or rooms one door apart, never across a wall.
    for i, j in g.edges():
        rooms_i = set(b.plan.doors[g.door[i]].rooms) if g.door[i] >= 0 else {int(g.room[i])}
        rooms_j = set(b.plan.doors[g.door[j]].rooms) if g.door[j] >= 0 else {int(g.room[j])}
        joined = rooms_i & rooms_j or any(set(d.rooms) & rooms_i and set(d.rooms) & rooms_j for d in b.plan.doors)
        assert joined or g.flight[i] >= 0 or g.flight[j] >= 0
    assert 15 <= len(inc) <= 140


def test_buildings_have_realistic_degree_floors_and_stairs(buildings):
    degrees = np.concatenate([
        b.graph.unobstructed[np.ix_(b.graph.included, b.graph.included)].sum(1) for b in buildings
    ])
    assert 3.0 < degrees.mean() < 5.0
    lengths = np.concatenate([
        np.linalg.norm(b.graph.positions[b.graph.edges()[:, 0]] - b.graph.positions[b.graph.edges()[:, 1]], axis=1)
        for b in buildings
    ])
    assert 1.8 < lengths.mean() < 2.8
    floors = {b.plan.num_floors for b in buildings}
    assert floors == {1, 2, 3}
    for b in buildings:
        g = b.graph
        on_flight = np.flatnonzero(g.flight >= 0)
        assert len(on_flight) == b.plan.num_floors - 1
        for v in on_flight:
            f = g.flight[v]
            assert b.plan.floor_z[f] + 1.0 < g.positions[v, 2] < b.plan.floor_z[f + 1] + 1.5 + 1.0
            # The flight joins a viewpoint of each floor.
            nbr_floors = {int(g.floor[u]) for u in np.flatnonzero(g.unobstructed[v])}
            assert {int(f), int(f) + 1} <= nbr_floors


def test_rooms_have_realistic_sizes_and_adjacency(buildings):
    for b in buildings:
        kinds = [r.kind for r in b.plan.rooms]
        assert RoomType.HALLWAY in kinds
        for r in b.plan.rooms:
            w, d = r.size
            # Hallways run the house's length; the open living areas may span its depth.
            big = (RoomType.LIVING_ROOM, RoomType.FAMILY_ROOM, RoomType.GAME_ROOM)
            longest = 15.0 if r.kind is RoomType.HALLWAY else 13.0 if r.kind in big else 9.0
            assert min(w, d) >= 1.2 and max(w, d) <= longest, (r.kind, w, d)
        for door in b.plan.doors:
            pair = {b.plan.rooms[door.rooms[0]].kind, b.plan.rooms[door.rooms[1]].kind}
            # Never a bathroom off the kitchen or dining room: type-dependent adjacency.
            assert not (RoomType.BATHROOM in pair and pair & {RoomType.KITCHEN, RoomType.DINING_ROOM})
            assert 0.7 <= door.hi - door.lo <= 3.3


def test_object_frequencies_depend_on_room_type(buildings):
    def share(room_kind: RoomType, name: str) -> float:
        rooms = [(b, i) for b in buildings for i, r in enumerate(b.plan.rooms) if r.kind is room_kind]
        idx = objects.OBJECT_INDEX[name]
        return np.mean([np.any(b.objects.kind[b.objects.in_room(i)] == idx) for b, i in rooms])

    assert share(RoomType.BEDROOM, "bed") > 0.9 and share(RoomType.KITCHEN, "bed") == 0.0
    assert share(RoomType.KITCHEN, "fridge") > 0.8 and share(RoomType.BEDROOM, "fridge") == 0.0
    assert share(RoomType.LIVING_ROOM, "sofa") > 0.8
    assert 0.1 < share(RoomType.BEDROOM, "painting") < 0.8 and 0.1 < share(RoomType.HALLWAY, "painting") < 0.8
    assert len(objects.OBJECT_KINDS) >= 30


@pytest.mark.parametrize("delta, expected", [((0.0, 1.0), 0.0), ((1.0, 0.0), 90.0), ((0.0, -1.0), 180.0),
                                             ((-1.0, 0.0), 270.0), ((1.0, 1.0), 45.0)])
def test_heading_convention(delta, expected):
    assert math.degrees(float(houses.heading_of(np.array(delta)))) == pytest.approx(expected)


def test_routes_match_networkx(buildings):
    b = buildings[3]
    g = b.graph
    routes = paths.shortest_routes(g)
    nxg = nx.Graph()
    for i, j in g.edges():
        nxg.add_edge(int(i), int(j), weight=float(np.linalg.norm(g.positions[i] - g.positions[j])))
    lengths = dict(nx.all_pairs_dijkstra_path_length(nxg))
    for i in list(nxg.nodes)[:10]:
        for j, d in lengths[i].items():
            assert routes.distance[i, j] == pytest.approx(d, abs=1e-9)
            p = routes.path(i, j)
            assert len(p) - 1 == routes.hops[i, j]
            walked = sum(np.linalg.norm(g.positions[a] - g.positions[c]) for a, c in zip(p[:-1], p[1:]))
            assert walked == pytest.approx(d, abs=1e-9)


# --- paths -----------------------------------------------------------------------------------


def test_paths_are_shortest_paths_of_r2r_size(entries, world):
    for split in ("train", "val_seen", "val_unseen"):
        assert entries[split]
        for e in entries[split]:
            s, path = episodes.resolve_path(e, world, split)  # raises unless consecutive are adjacent
            xyz = world.positions[s, path]
            walked = float(np.linalg.norm(np.diff(xyz, axis=0), axis=-1).sum())
            assert walked == pytest.approx(world.distances[s, path[0], path[-1]], abs=1e-6)
            assert 4 <= len(path) <= 7
            assert 5.0 <= walked <= 20.0
            assert e["distance"] == round(walked, 2)
            assert 0.0 <= e["heading"] < 2 * math.pi and e["heading"] == round(e["heading"], 3)
            assert len(e["instructions"]) == 3


# --- instructions ----------------------------------------------------------------------------


def test_instruction_words_stay_within_the_grammar(data, entries, buildings):
    grammar = instructions.vocabulary()
    texts = [t for s in SPLITS for e in entries[s] for t in e["instructions"]]
    rng = np.random.default_rng(0)
    for b in buildings[:8]:
        routes = paths.shortest_routes(b.graph)
        for sample in paths.sample_paths(rng, b.plan, b.graph, routes, 10, set()):
            texts += instructions.describe(rng, b.plan, b.graph, b.objects, list(sample.path), sample.heading)
    used = {w for t in texts for w in tokenize(t)}
    assert used <= grammar, sorted(used - grammar)
    vocab = (data / "vocab" / "train_vocab.txt").read_text().split("\n")[:-1]
    assert vocab[:3] == ["<PAD>", "<UNK>", "<EOS>"]
    assert set(vocab[3:]) <= grammar
    lengths = [len(tokenize(t)) for t in texts]
    assert 15 < np.mean(lengths) < 45


def test_instructions_vary_and_name_places(entries):
    rooms = {n for names in instructions.ROOM_NAMES.values() for n in names}
    texts = [e["instructions"] for e in entries["train"]]
    assert np.mean([len(set(t)) == 3 for t in texts]) > 0.8
    flat = [t.lower() for ts in texts for t in ts]
    assert np.mean([any(r in t for r in rooms) for t in flat]) > 0.9
    assert np.mean([("stop" in t or "wait" in t) for t in flat]) > 0.95
    for phrase in ("turn", "left", "right", "past"):
        assert any(phrase in t for t in flat), phrase


@pytest.mark.parametrize("degrees, expected", [
    (0.0, "straight"), (29.0, "straight"), (-45.0, "slight_left"), (45.0, "slight_right"),
    (90.0, "right"), (-90.0, "left"), (134.0, "right"), (-170.0, "around"), (180.0, "around"),
])
def test_turn_category(degrees, expected):
    assert instructions.turn_category(degrees) == expected


@pytest.mark.parametrize("offset_deg, expected", [
    (0.0, "straight"), (90.0, "left"), (-90.0, "right"), (180.0, "around"),
])
def test_first_turn_follows_the_start_heading(buildings, offset_deg, expected):
    # Facing 90 degrees clockwise of the first step, the walker must turn left to take it.
    b = buildings[0]
    routes = paths.shortest_routes(b.graph)
    sample = paths.sample_paths(np.random.default_rng(1), b.plan, b.graph, routes, 1, set())[0]
    first = b.graph.positions[sample.path[1]] - b.graph.positions[sample.path[0]]
    heading = float(houses.heading_of(first[:2])) + math.radians(offset_deg)
    actions = instructions.analyze_route(b.plan, b.graph, b.objects, list(sample.path), heading)
    assert actions[0].kind == "orient" and actions[0].turn == expected
    assert actions[-1].kind == "stop"


def test_unknown_style_is_an_error(buildings):
    b = buildings[0]
    with pytest.raises(ValueError, match="full, brief, tail"):
        instructions.realize(
            np.random.default_rng(0), b.plan, b.graph, b.objects, [instructions.Action("stop")], "poem"
        )


# --- features --------------------------------------------------------------------------------


def _one_room_scene(items: list[tuple[str, float, float, float]], wall_x: float | None = None, door: bool = False):
    """A 12 x 12 m room (optionally cut by a wall at x = wall_x, with or without a door gap),
    one viewpoint at (4, 6) with the camera 1.5 m up, and the given (object, x, y, z) items."""
    rooms = [houses.Room(RoomType.LIVING_ROOM, 0, (0.0, 0.0, 12.0 if wall_x is None else wall_x, 12.0))]
    walls = [(0, 0, 12, 0), (12, 0, 12, 12), (12, 12, 0, 12), (0, 12, 0, 0)]
    doors = []
    if wall_x is not None:
        rooms.append(houses.Room(RoomType.KITCHEN, 0, (wall_x, 0.0, 12.0, 12.0)))
        if door:
            walls += [(wall_x, 0, wall_x, 5.5), (wall_x, 6.5, wall_x, 12)]
            doors.append(houses.Door((0, 1), 0, True, wall_x, 5.5, 6.5, False))
        else:
            walls.append((wall_x, 0, wall_x, 12))
    plan = houses.FloorPlan((houses.FloorKind.HOME,), np.zeros(1), tuple(rooms), tuple(doors),
                            (np.asarray(walls, dtype=np.float64),), None)
    graph = houses.NavGraph(
        positions=np.array([[4.0, 6.0, 1.5]]), heights=np.array([1.5]), yaw=np.zeros(1), room=np.zeros(1, np.int64),
        floor=np.zeros(1, np.int64), door=np.full(1, -1), flight=np.full(1, -1), included=np.ones(1, bool),
        unobstructed=np.zeros((1, 1), bool), visible=np.zeros((1, 1), bool),
    )
    objs = objects.ObjectSet(
        kind=np.array([objects.OBJECT_INDEX[name] for name, *_ in items], dtype=np.int64),
        room=np.array([0 if x < (wall_x or 99) else 1 for _, x, _, _ in items], dtype=np.int64),
        floor=np.zeros(len(items), np.int64),
        position=np.array([xyz for _, *xyz in items], dtype=np.float64).reshape(-1, 3),
    )
    return plan, graph, objs


def _projection(feats: np.ndarray, name: str) -> np.ndarray:
    """[36] how much of object `name`'s embedding each view holds."""
    emb = synth_features.palette(feats.shape[-1]).obj[objects.OBJECT_INDEX[name]]
    return feats[0] @ emb / float(emb @ emb)


@pytest.mark.parametrize("heading_deg, z, view", [
    (0.0, 1.5, 12 + 0), (90.0, 1.5, 12 + 3), (210.0, 1.5, 12 + 7), (330.0, 1.5, 12 + 11),
    (90.0, 1.5 + 1.5 * math.tan(math.radians(30)), 24 + 3),
    (180.0, 1.5 - 1.5 * math.tan(math.radians(30)), 0 + 6),
])
def test_object_shows_in_the_view_facing_it(heading_deg, z, view):
    # Simulator order: index 12 * e + h; heading 0 faces +y and increases clockwise.
    x, y = 4.0 + 1.5 * math.sin(math.radians(heading_deg)), 6.0 + 1.5 * math.cos(math.radians(heading_deg))
    plan, graph, objs = _one_room_scene([("fridge", x, y, z)])
    feats = synth_features.view_features(np.random.default_rng(0), plan, graph, objs, 64)
    assert feats.shape == (1, 36, 64) and feats.dtype == np.float32
    proj = _projection(feats, "fridge")
    assert int(np.argmax(proj)) == view
    opposite = 12 * (view // 12) + (view % 12 + 6) % 12
    assert proj[view] > proj[opposite] + 0.3


@pytest.mark.parametrize("door, visible", [(False, False), (True, True)])
def test_walls_hide_objects_and_doors_show_them(door, visible):
    plan, graph, objs = _one_room_scene([("fridge", 7.0, 6.0, 1.5)], wall_x=6.0, door=door)
    feats = synth_features.view_features(np.random.default_rng(0), plan, graph, objs, 64)
    facing = _projection(feats, "fridge")[12 + 3]
    assert (facing > 0.15) == visible


def test_a_view_facing_a_fridge_differs_from_one_facing_a_wall():
    plan, graph, objs = _one_room_scene([("fridge", 4.0, 7.5, 1.5)], wall_x=6.0)
    feats = synth_features.view_features(np.random.default_rng(0), plan, graph, objs, 64)
    pal = synth_features.palette(64)
    fridge_view, wall_view = feats[0, 12 + 0], feats[0, 12 + 3]  # +y faces the fridge, +x the wall at 2 m
    assert fridge_view @ pal.obj[objects.OBJECT_INDEX["fridge"]] / 64 > 0.3
    assert wall_view @ pal.wall / 64 > fridge_view @ pal.wall / 64 + 0.1
    cos = fridge_view @ wall_view / np.linalg.norm(fridge_view) / np.linalg.norm(wall_view)
    assert cos < 0.9


def test_views_of_one_room_are_more_alike_than_views_of_different_rooms(buildings):
    b = buildings[1]
    g = b.graph
    feats = synth_features.view_features(np.random.default_rng(0), b.plan, g, b.objects, 64)
    mid = feats[:, 12:24]  # [V, 12, F] the level views
    unit = mid / np.linalg.norm(mid, axis=-1, keepdims=True)
    plain = np.flatnonzero((g.door < 0) & (g.flight < 0))
    same, different = [], []
    for i in plain:
        for j in plain:
            if i >= j or g.floor[i] != g.floor[j]:
                continue
            cos = (unit[i] * unit[j]).sum(-1).mean()  # same headings, averaged
            dist = np.linalg.norm(g.positions[i] - g.positions[j])
            if g.room[i] == g.room[j] and dist < 3.0:
                same.append(cos)
            elif b.plan.rooms[g.room[i]].kind is not b.plan.rooms[g.room[j]].kind:
                different.append(cos)
    assert len(same) > 5 and len(different) > 5
    assert np.mean(same) > np.mean(different) + 0.1


def test_features_file_covers_every_viewpoint(data, world):
    archive = np.load(data / dataset.FEATURES_NPZ)
    assert archive["scan"].dtype == np.dtype("<U11") and archive["viewpoint"].dtype == np.dtype("<U32")
    assert archive["features"].dtype == np.float32
    assert archive["features"].shape == (len(archive["scan"]), 36, synth_features.DEFAULT_FEATURE_SIZE)
    expected = {(p.name[:11], e["image_id"]) for p in (data / "connectivity").glob("*_connectivity.json")
                for e in json.loads(p.read_text())}
    rows = set(zip(archive["scan"].tolist(), archive["viewpoint"].tolist()))
    assert rows == expected and len(rows) == len(archive["scan"])
    table = feature_io.load_features(data / dataset.FEATURES_NPZ, world)
    assert np.isfinite(table.table).all() and table.table[1:].std() > 0.1
