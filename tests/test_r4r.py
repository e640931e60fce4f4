"""Tests for egp_jax.env.r4r: the joining rule by hand, a networkx transcription, real counts."""
import json

import networkx as nx
import numpy as np
import pytest

from egp_jax.env.episodes import build_episodes, load_r2r_entries
from egp_jax.env.tokenizer import EOS, PAD, UNK, Vocabulary
from egp_jax.env.world import ScanGraph, World, load_world
from egp_jax.errors import DataError
from egp_jax.env.r4r import build_r4r, r4r_cli, r4r_counts


def _line_world(n=10, scans=("s",)):
    positions = np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=1)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    graphs = [ScanGraph(s, tuple(f"{s}{i}" for i in range(n)), positions, np.zeros(n), edges) for s in scans]
    return World.from_graphs(graphs)


def _entry(pid, scan, nodes, instructions=("a", "b", "c")):
    nodes = list(nodes)
    return {"path_id": pid, "scan": scan, "path": [f"{scan}{i}" for i in nodes], "heading": 0.1 * pid,
            "distance": float(abs(nodes[-1] - nodes[0])), "instructions": list(instructions)}


def test_joins_by_hand():
    """On a line 0..12 with unit edges, A = 0..4, B = 7..11, C = 12-11. Gaps (end of first to
    start of second): A->B 3.0 (joins: the rule is <= 3), B->C 1, C->C 1 (a self-pair joins);
    A->A 4, A->C 8, B->A 11, B->B 4, C->A 11, C->B 4 do not."""
    world = _line_world(13)
    entries = [_entry(10, "s", [0, 1, 2, 3, 4], ("x", "y")), _entry(20, "s", [7, 8, 9, 10, 11]),
               _entry(30, "s", [12, 11], ("z",))]
    out = build_r4r(entries, world)
    assert [(e["first_path_id"], e["second_path_id"]) for e in out] == [(10, 20), (20, 30), (30, 30)]
    assert [e["path_id"] for e in out] == [0, 1, 2]
    first = out[0]
    assert first["scan"] == "s"
    assert first["path"] == [f"s{i}" for i in range(12)]
    assert first["distance"] == pytest.approx(4.0 + 3.0 + 4.0)
    assert first["heading"] == pytest.approx(1.0)
    assert first["instructions"] == ["xa", "xb", "xc", "ya", "yb", "yc"]
    assert first["shortest_path"] == [f"s{i}" for i in range(12)]
    assert first["shortest_path_distance"] == pytest.approx(11.0)
    assert out[1]["path"] == ["s7", "s8", "s9", "s10", "s11", "s12", "s11"]
    assert out[1]["instructions"] == ["az", "bz", "cz"]
    assert out[1]["shortest_path"] == ["s7", "s8", "s9", "s10", "s11"]
    assert out[2]["path"] == ["s12", "s11", "s12", "s11"]
    assert out[2]["instructions"] == ["zz"]
    assert out[2]["distance"] == pytest.approx(3.0)
    assert r4r_counts(out) == {"paths": 3, "instructions": 10}


def test_threshold_and_scans():
    """A gap of 3.0001 m does not join; scans are grouped in order of first appearance."""
    positions = np.array([[0.0, 0, 0], [1.0, 0, 0], [4.0001, 0, 0], [5.0, 0, 0]])
    graph_t = ScanGraph("t", ("t0", "t1", "t2", "t3"), positions, np.zeros(4), np.array([[0, 1], [1, 2], [2, 3]]))
    graph_u = ScanGraph("u", ("u0", "u1"), positions[:2], np.zeros(2), np.array([[0, 1]]))
    world = World.from_graphs([graph_u, graph_t])
    entries = [_entry(1, "t", [0, 1]), _entry(3, "u", [0, 1]), _entry(2, "t", [2, 3]), _entry(4, "u", [1, 0])]
    out = build_r4r(entries, world)
    pairs = [(e["first_path_id"], e["second_path_id"]) for e in out]
    assert pairs == [(1, 1), (2, 2), (3, 3), (3, 4), (4, 3), (4, 4)]
    assert out[1]["path"] == ["t2", "t3", "t2", "t3"]
    assert out[3]["path"] == ["u0", "u1", "u0"]
    assert [e["scan"] for e in out] == ["t", "t", "u", "u", "u", "u"]


def test_output_loads_through_the_episode_reader(tmp_path):
    world = _line_world()
    entries = [_entry(10, "s", [0, 1, 2]), _entry(20, "s", [4, 5, 6]), _entry(30, "s", [7, 8, 9])]
    out = build_r4r(entries, world)
    assert build_r4r(entries, world) == out  # deterministic
    path = tmp_path / "R4R_x.json"
    path.write_text(json.dumps(out))
    episodes = build_episodes(load_r2r_entries(path), world, Vocabulary((PAD, UNK, EOS, "a")))
    assert len(episodes) == 9 * len(out) and len(set(episodes.instr_ids)) == len(episodes)
    assert episodes.has_reference.all()


@pytest.mark.parametrize(
    "change, message",
    [({"path": ["s3"]}, "R4R needs reference paths"), ({"distance": None}, "R4R needs reference paths"),
     ({"path": ["s0", "s2"]}, "not adjacent"), ({"scan": "q"}, "no connectivity graph")],
)
def test_rejects_unusable_entries(change, message):
    entries = [_entry(10, "s", [0, 1, 2]), _entry(20, "s", [4, 5, 6])]
    for key, value in change.items():
        if value is None:
            del entries[1][key]
        else:
            entries[1][key] = value
    with pytest.raises(DataError, match=message) as err:
        build_r4r(entries, _line_world(), source="R2R_x.json")
    assert "R2R_x.json: entry 1 (path_id 20)" in str(err.value)


def _write_connectivity(directory, scan, positions, edges):
    n = len(positions)
    adjacency = np.zeros((n, n), bool)
    for a, b in edges:
        adjacency[a, b] = adjacency[b, a] = True
    entries = [{"image_id": f"{scan}{i}", "pose": [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1],
                "included": True, "visible": adjacency[i].tolist(), "unobstructed": adjacency[i].tolist(),
                "height": 1.5} for i, (x, y, z) in enumerate(positions)]
    directory.mkdir(exist_ok=True)
    (directory / f"{scan}_connectivity.json").write_text(json.dumps(entries))


def test_cli(tmp_path):
    positions = [(float(i), 0.0, 0.0) for i in range(11)]
    _write_connectivity(tmp_path / "conn", "s", positions, [(i, i + 1) for i in range(10)])
    (tmp_path / "R2R_x.json").write_text(json.dumps([_entry(1, "s", range(0, 5)), _entry(2, "s", range(6, 11))]))
    counts = r4r_cli(tmp_path / "conn", tmp_path / "R2R_x.json", tmp_path / "R4R_x.json")
    assert counts == {"paths": 1, "instructions": 9}
    assert json.loads((tmp_path / "R4R_x.json").read_text())[0]["path"] == [f"s{i}" for i in range(11)]


def _reference_r4r(connectivity_dir, entries):
    """google-research r4r_generate_data.py (distance threshold 3.0, no heading threshold),
    transcribed over networkx graphs read as its graph_utils.load does."""
    outputs = []
    scans = {}
    for value in entries:
        scans.setdefault(value["scan"], []).append(value)
    for scan, values in scans.items():
        lines = json.loads((connectivity_dir / f"{scan}_connectivity.json").read_text())
        mask = [x["included"] for x in lines]
        matrix = np.array([x["unobstructed"] for x in lines])[mask][:, mask]
        nodes = np.array([x["image_id"] for x in lines])[mask]
        pos3d = {x["image_id"]: np.array(x["pose"])[[3, 7, 11]] for x in lines}
        graph = nx.relabel_nodes(nx.from_numpy_array(matrix), dict(enumerate(nodes)))
        weight3d = {(u, v): np.linalg.norm(pos3d[u] - pos3d[v]) for u, v in graph.edges}
        nx.set_edge_attributes(graph, weight3d, "weight3d")
        cache = dict(nx.all_pairs_dijkstra(graph, weight="weight3d"))
        for first in values:
            for second in values:
                distance = cache[first["path"][-1]][0][second["path"][0]]
                if distance > 3.0:
                    continue
                outputs.append({
                    "path": (first["path"][:-1] + cache[first["path"][-1]][1][second["path"][0]]
                             + second["path"][1:]),
                    "distance": first["distance"] + distance + second["distance"],
                    "instructions": [x + y for x in first["instructions"] for y in second["instructions"]],
                    "heading": first["heading"], "path_id": len(outputs), "scan": scan,
                    "shortest_path_distance": cache[first["path"][0]][0][second["path"][-1]],
                    "first_path_id": first["path_id"], "second_path_id": second["path_id"],
                })
    return outputs


@pytest.mark.parametrize(
    "split, num_paths, num_instructions", [("val_seen", 115, 1035), ("val_unseen", 5026, 45234)]
)
def test_real_counts_and_reference_agreement(shared_data, split, num_paths, num_instructions):
    """Counts equal Jain et al. 2019 (val_seen 1,035, val_unseen 45,234 instructions); every
    entry equals the networkx transcription of the original generator."""
    r2r = load_r2r_entries(shared_data / "R2R" / f"R2R_{split}.json")
    world = load_world(shared_data / "connectivity", {e["scan"] for e in r2r})
    out = build_r4r(r2r, world)
    assert r4r_counts(out) == {"paths": num_paths, "instructions": num_instructions}
    reference = _reference_r4r(shared_data / "connectivity", r2r)
    assert len(reference) == len(out)
    for ours, theirs in zip(out, reference):
        for key in ("path", "instructions", "heading", "path_id", "scan", "first_path_id", "second_path_id"):
            assert ours[key] == theirs[key], key
        assert ours["distance"] == pytest.approx(theirs["distance"], abs=1e-9)
        assert ours["shortest_path_distance"] == pytest.approx(theirs["shortest_path_distance"], abs=1e-9)
    if split == "val_seen":
        episodes = build_episodes(out, world, Vocabulary((PAD, UNK, EOS)), max_path_len=40)
        assert len(episodes) == num_instructions
