"""Tests for egp_jax.evaluation.scoring: agreement with the official evaluation, and its rejections.

The reference below transcribes the official formulas in plain Python over networkx graphs
built straight from the connectivity JSON, as Matterport3DSimulator `tasks/R2R/utils.py`
(`load_nav_graphs`) and `tasks/R2R/eval.py` do, with nDTW / SDTW / CLS as in google-research
`r4r/dtw.py` and `r4r/cls.py` on the trajectory with consecutive repeats removed, and success
strict (< 3.0) as docs/design.md fixes it.
"""
import json
import math

import jax
import networkx as nx
import numpy as np
import pytest

from egp_jax.env.episodes import build_episodes, load_r2r_entries
from egp_jax.env.tokenizer import EOS, PAD, UNK, Vocabulary
from egp_jax.env.world import load_world
from egp_jax.errors import DataError, SubmissionError
from egp_jax.evaluation.metrics import SUMMARY_KEYS, batch_metrics
from egp_jax.evaluation.scoring import (
    read_submission,
    score_cli,
    score_submission,
    trajectory_ids,
    validate_submission,
    write_submission,
)

MARGIN = 3.0


# ----- the official evaluation, transcribed -------------------------------------------------

def official_graphs(connectivity_dir, scans):
    graphs = {}
    for scan in scans:
        data = json.loads((connectivity_dir / f"{scan}_connectivity.json").read_text())
        graph = nx.Graph()
        for i, item in enumerate(data):
            if not item["included"]:
                continue
            for j, conn in enumerate(item["unobstructed"]):
                if conn and data[j]["included"]:
                    a, b = item["pose"], data[j]["pose"]
                    weight = ((a[3] - b[3]) ** 2 + (a[7] - b[7]) ** 2 + (a[11] - b[11]) ** 2) ** 0.5
                    graph.add_edge(item["image_id"], data[j]["image_id"], weight=weight)
        graphs[scan] = graph
    return graphs


def official_score(graphs, entries, submission):
    distances = {scan: dict(nx.all_pairs_dijkstra_path_length(g)) for scan, g in graphs.items()}
    gt = {e["path_id"]: e for e in entries}
    rows = []
    for item in submission:
        e = gt[int(item["instr_id"].split("_")[0])]
        graph, d = graphs[e["scan"]], distances[e["scan"]]
        path = item["trajectory"]
        start, goal = e["path"][0], e["path"][-1]
        assert start == path[0][0]
        near_id = path[0][0]
        near_d = d[near_id][goal]
        for step in path:
            if d[step[0]][goal] < near_d:
                near_id, near_d = step[0], d[step[0]][goal]
        nav_error = d[path[-1][0]][goal]
        oracle_error = d[near_id][goal]
        length = 0.0
        for prev, curr in zip(path[:-1], path[1:]):
            if prev[0] != curr[0]:
                graph[prev[0]][curr[0]]  # the official KeyError for a missing edge
            length += d[prev[0]][curr[0]]
        shortest = d[start][goal]
        spl = shortest / max(length, shortest) if nav_error < MARGIN else 0.0
        prediction = [path[0][0]]
        for step in path[1:]:
            if step[0] != prediction[-1]:
                prediction.append(step[0])
        reference = e["path"]
        table = np.inf * np.ones((len(prediction) + 1, len(reference) + 1))
        table[0][0] = 0
        for i in range(1, len(prediction) + 1):
            for j in range(1, len(reference) + 1):
                best = min(table[i - 1][j], table[i][j - 1], table[i - 1][j - 1])
                table[i][j] = d[prediction[i - 1]][reference[j - 1]] + best
        ndtw = np.exp(-table[len(prediction)][len(reference)] / (MARGIN * len(reference)))

        def pl(nodes):
            return np.sum([graph.edges[edge].get("weight", 1.0) for edge in zip(nodes[:-1], nodes[1:])])

        coverage = np.mean([np.exp(-np.min([d[u][v] for v in prediction]) / MARGIN) for u in reference])
        expected = coverage * pl(reference)
        cls = coverage * expected / (expected + np.abs(expected - pl(prediction)))
        rows.append(dict(instr_id=item["instr_id"], trajectory_length=length, nav_error=nav_error,
                         oracle_error=oracle_error, success=nav_error < MARGIN,
                         oracle_success=oracle_error < MARGIN, spl=spl, ndtw=ndtw,
                         sdtw=ndtw * (nav_error < MARGIN), cls=cls))
    summary = {"num_episodes": len(rows)}
    for key, name in [("trajectory_length", "trajectory_length"), ("nav_error", "nav_error"),
                      ("oracle_error", "oracle_error"), ("success_rate", "success"),
                      ("oracle_success_rate", "oracle_success"), ("spl", "spl"), ("ndtw", "ndtw"),
                      ("sdtw", "sdtw"), ("cls", "cls")]:
        summary[key] = float(np.mean([float(r[name]) for r in rows]))
    return summary, {r["instr_id"]: r for r in rows}


# ----- random trajectories ------------------------------------------------------------------

def random_submission(rng, graphs, entries):
    """Valid trajectories: random walks with pauses, the reference, or routes to the goal."""
    out = []
    for e in entries:
        graph = graphs[e["scan"]]
        for k in range(len(e["instructions"])):
            kind = rng.integers(4)
            if kind == 0:
                viewpoints = list(e["path"])
            elif kind == 1:
                route = nx.shortest_path(graph, e["path"][0], e["path"][-1], weight="weight")
                viewpoints = route[: rng.integers(1, len(route) + 1)]
            else:
                viewpoints = [e["path"][0]]
            for _ in range(rng.integers(0, 8) if kind != 0 else rng.integers(0, 2)):
                if rng.random() < 0.2:
                    viewpoints.append(viewpoints[-1])  # turning in place repeats a viewpoint
                else:
                    viewpoints.append(str(rng.choice(sorted(graph[viewpoints[-1]]))))
            out.append({
                "instr_id": f"{e['path_id']}_{k}",
                "trajectory": [[v, float(rng.uniform(0, 6.28)), 0.0] for v in viewpoints],
            })
    order = rng.permutation(len(out))
    return [out[i] for i in order]


def assert_agree(summary, per_episode, expected_summary, expected_rows, tol):
    assert tuple(k for k in summary if k != "num_ignored") == SUMMARY_KEYS
    for key in SUMMARY_KEYS:
        assert summary[key] == pytest.approx(expected_summary[key], abs=tol), key
    assert len(per_episode) == len(expected_rows)
    for row in per_episode:
        ref = expected_rows[row["instr_id"]]
        for key in ("trajectory_length", "nav_error", "oracle_error", "spl", "ndtw", "sdtw", "cls"):
            assert row[key] == pytest.approx(ref[key], abs=tol), (row["instr_id"], key)
        assert row["success"] == ref["success"] and row["oracle_success"] == ref["oracle_success"]


# ----- small worlds written in the real file format ---------------------------------------

def write_connectivity(directory, scan, positions, edges, excluded=()):
    """Writes `<scan>_connectivity.json` with viewpoints `<scan>_<i>`."""
    n = len(positions)
    unobstructed = np.zeros((n, n), bool)
    for a, b in edges:
        unobstructed[a, b] = unobstructed[b, a] = True
    entries = []
    for i, (x, y, z) in enumerate(positions):
        pose = [1.0, 0, 0, float(x), 0, 1.0, 0, float(y), 0, 0, 1.0, float(z), 0, 0, 0, 1.0]
        entries.append({"image_id": f"{scan}_{i}", "pose": pose, "included": i not in excluded,
                        "visible": unobstructed[i].tolist(), "unobstructed": unobstructed[i].tolist(),
                        "height": 1.5})
    directory.mkdir(exist_ok=True)
    (directory / f"{scan}_connectivity.json").write_text(json.dumps(entries))


def random_scan(rng, directory, scan, n):
    positions = rng.uniform(0.0, 8.0, (n, 3)) * np.array([1.0, 1.0, 0.3])
    order = rng.permutation(n)
    edges = {tuple(sorted((order[k], order[rng.integers(k)]))) for k in range(1, n)}
    edges |= {tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(n // 2)}
    write_connectivity(directory, scan, positions, sorted(edges))


def random_entries(rng, graphs, num_paths):
    entries = []
    scans = sorted(graphs)
    for pid in range(num_paths):
        scan = scans[pid % len(scans)]
        nodes = sorted(graphs[scan])
        a, b = rng.choice(len(nodes), 2, replace=False)
        path = nx.shortest_path(graphs[scan], nodes[a], nodes[b], weight="weight")
        entries.append({"path_id": 100 + pid, "scan": scan, "path": path, "heading": 0.5,
                        "distance": 1.0, "instructions": ["walk"] * int(rng.integers(1, 4))})
    return entries


def test_score_cli_matches_official_on_random_graphs(tmp_path):
    """Random graphs: distances against networkx Dijkstra, scores against the transcription."""
    rng = np.random.default_rng(0)
    conn = tmp_path / "connectivity"
    for s, n in enumerate([7, 12, 20]):
        random_scan(rng, conn, f"scan{s}", n)
    graphs = official_graphs(conn, [f"scan{s}" for s in range(3)])
    entries = random_entries(rng, graphs, 30)
    (tmp_path / "R2R_x.json").write_text(json.dumps(entries))
    submission = random_submission(rng, graphs, entries)
    write_submission(
        tmp_path / "traj.json",
        [x["instr_id"] for x in submission],
        [[step[0] for step in x["trajectory"]] for x in submission],
        [[step[1] for step in x["trajectory"]] for x in submission],
    )
    summary = score_cli(conn, tmp_path / "R2R_x.json", tmp_path / "traj.json", tmp_path / "per.json")
    per_episode = json.loads((tmp_path / "per.json").read_text())
    expected_summary, expected_rows = official_score(graphs, entries, submission)
    assert_agree(summary, per_episode, expected_summary, expected_rows, 1e-9)
    assert 0 < summary["success_rate"] < 1

    world = load_world(conn)
    for s, scan in enumerate(world.scans):
        lengths = dict(nx.all_pairs_dijkstra_path_length(graphs[scan]))
        for a, name_a in enumerate(world.viewpoint_ids[s]):
            for b, name_b in enumerate(world.viewpoint_ids[s]):
                assert world.distances[s, a, b] == pytest.approx(lengths[name_a][name_b], abs=1e-9)


@pytest.fixture
def small(tmp_path):
    """A line scan `a_0 - a_1 - a_2 - a_3` (1 m apart) and a second scan `b`."""
    conn = tmp_path / "connectivity"
    write_connectivity(conn, "a", [(i, 0, 0) for i in range(4)], [(0, 1), (1, 2), (2, 3)])
    write_connectivity(conn, "b", [(0, 0, 0), (0, 2, 0), (5, 5, 5)], [(0, 1)], excluded=(2,))
    world = load_world(conn)
    entries = [
        {"path_id": 1, "scan": "a", "path": ["a_0", "a_1", "a_2"], "heading": 0.0, "distance": 2.0,
         "instructions": ["x", "y"]},
        {"path_id": 2, "scan": "b", "path": ["b_1", "b_0"], "heading": 0.0, "distance": 2.0,
         "instructions": ["z"]},
    ]
    return world, entries


def _sub(*items):
    return [{"instr_id": i, "trajectory": [[v, 0.0, 0.0] for v in vs]} for i, vs in items]


def test_scores_a_valid_submission(small):
    world, entries = small
    submission = _sub(
        ("1_0", ["a_0", "a_0", "a_1", "a_2"]), ("1_1", ["a_0", "a_1", "a_2", "a_3"]), ("2_0", ["b_1"])
    )
    summary, per_episode = score_submission(world, entries, submission)
    assert [r["instr_id"] for r in per_episode] == ["1_0", "1_1", "2_0"]
    assert [r["nav_error"] for r in per_episode] == pytest.approx([0.0, 1.0, 2.0])
    assert [r["trajectory_length"] for r in per_episode] == pytest.approx([2.0, 3.0, 0.0])
    assert [r["num_hops"] for r in per_episode] == [2, 3, 0]
    assert summary["success_rate"] == pytest.approx(1.0)
    assert summary["spl"] == pytest.approx((1 + 2 / 3 + 1) / 3)
    # The same scores from an EpisodeSet.
    vocab = Vocabulary((PAD, UNK, EOS))
    again, _ = score_submission(world, build_episodes(entries, world, vocab), submission)
    assert again == summary


def test_scores_what_the_official_evaluation_scores(small):
    """R2R: only <path_id>_0..2 are scored; a fourth instruction is checked, ignored and counted,
    and need not be submitted. `all_instructions` scores (and needs) it too. R4R entries (with
    `first_path_id`) have every instruction scored."""
    world, entries = small
    entries = [dict(entries[0], instructions=["w", "x", "y", "z"]), entries[1]]
    base = [("1_0", ["a_0", "a_1", "a_2"]), ("1_1", ["a_0", "a_1", "a_2"]), ("1_2", ["a_0", "a_1", "a_2"]),
            ("2_0", ["b_1", "b_0"])]
    official, rows = score_submission(world, entries, _sub(*base, ("1_3", ["a_0"])))
    assert official["num_episodes"] == 4 and official["num_ignored"] == 1 and official["success_rate"] == 1.0
    assert "1_3" not in [r["instr_id"] for r in rows]
    assert score_submission(world, entries, _sub(*base))[0] == dict(official, num_ignored=0)
    every, _ = score_submission(world, entries, _sub(*base, ("1_3", ["a_0"])), all_instructions=True)
    assert every["num_episodes"] == 5 and every["num_ignored"] == 0 and every["nav_error"] == pytest.approx(2 / 5)
    with pytest.raises(SubmissionError, match="not provided for 1 of 5"):
        score_submission(world, entries, _sub(*base), all_instructions=True)
    with pytest.raises(SubmissionError, match="a_0.*a_3|no edge"):  # an ignored entry is still checked
        score_submission(world, entries, _sub(*base, ("1_3", ["a_0", "a_3"])))
    r4r = [dict(entries[0], first_path_id=7, second_path_id=8), entries[1]]
    summary, _ = score_submission(world, r4r, _sub(*base, ("1_3", ["a_0"])))
    assert summary["num_episodes"] == 5 and summary["num_ignored"] == 0


VALID = (("1_0", ["a_0"]), ("1_1", ["a_0"]), ("2_0", ["b_1"]))


def _with(*items):
    """The valid submission with some instr_ids' viewpoints replaced, or extra items."""
    changed = dict(items)
    extra = [(i, vs) for i, vs in items if i not in dict(VALID)]
    return _sub(*[(i, changed.get(i, vs)) for i, vs in VALID], *extra)


@pytest.mark.parametrize(
    "submission, message",
    [
        (_sub(VALID[0]), r"trajectories not provided for 2 of 3 instr_ids: '1_1', '2_0'"),
        (_sub(*VALID, VALID[0]), "appear more than once: '1_0'"),
        (_with(("3_0", ["a_0"])), "not episodes of this split: '3_0'"),
        (_with(("1_0", ["a_1", "a_2"])), "1_0: trajectory starts at 'a_1', not at the episode's start 'a_0'"),
        (_with(("1_0", ["a_0", "a_2"])), "moves from 'a_0' to 'a_2' .* no edge"),
        (_with(("2_0", ["b_1", "a_0"])), "step 1: viewpoint 'a_0' is not an included viewpoint of scan 'b'"),
        (_with(("2_0", ["b_1", "b_2"])), "viewpoint 'b_2' is not an included"),  # b_2 is not included
        (_with(("1_1", [])), "'trajectory' must be a non-empty list"),
        ([{"instr_id": "1_0", "trajectory": [["a_0", 0.0]]}], r"step 0 must be \[viewpoint_id, heading, elevation\]"),
        ([{"instr_id": "1_0", "trajectory": [["a_0", "north", 0.0]]}], "step 0 must be"),
        ([{"instr_id": 10, "trajectory": [["a_0", 0.0, 0.0]]}], "'instr_id' must be a string"),
        ([{"trajectory": [["a_0", 0.0, 0.0]]}], "entry 0: missing field 'instr_id'"),
        ([["1_0"]], "entry 0: expected an object"),
        ({"1_0": []}, "expected a JSON list"),
    ],
)
def test_rejects_invalid_submissions(small, submission, message):
    world, entries = small
    score_submission(world, entries, _sub(*VALID))
    with pytest.raises(SubmissionError, match=message) as err:
        score_submission(world, entries, submission, source="traj.json")
    assert str(err.value).startswith("traj.json")


def test_missing_list_is_capped(small):
    world, entries = small
    entries = entries + [dict(entries[0], path_id=10 + k) for k in range(12)]
    with pytest.raises(SubmissionError, match=r"for 27 of 27 instr_ids: .*\(17 more\)"):
        score_submission(world, entries, [])


@pytest.mark.parametrize("payload, message", [("[{", "malformed JSON"), ("[1]", "expected an object")])
def test_read_submission_rejects_bad_files(tmp_path, payload, message):
    path = tmp_path / "traj.json"
    path.write_text(payload)
    with pytest.raises(SubmissionError, match=message) as err:
        read_submission(path)
    assert str(path) in str(err.value)


def test_test_split_validates_but_cannot_be_scored(small):
    world, entries = small
    entries = [dict(e, path=e["path"][:1]) for e in entries]
    submission = _sub(("1_0", ["a_0", "a_1"]), ("1_1", ["a_0"]), ("2_0", ["b_1", "b_0"]))
    assert validate_submission(world, entries, submission) == {"1_0": [0, 1], "1_1": [0], "2_0": [1, 0]}
    with pytest.raises(DataError, match="no reference path"):
        score_submission(world, entries, submission)
    with pytest.raises(SubmissionError, match="not at the episode's start"):
        validate_submission(world, entries, _sub(("1_0", ["a_1"]), ("1_1", ["a_0"]), ("2_0", ["b_1"])))


def test_write_and_read_round_trip(small, tmp_path):
    world, _ = small
    ids = trajectory_ids(world, 0, np.array([0, 1, 1, 3]), np.array([True, True, False, True]))
    assert ids == ["a_0", "a_1", "a_3"]
    write_submission(tmp_path / "t.json", ["1_0"], [ids], [[0.1, 0.2, 0.3]], [[0.0, -0.5, 0.5]])
    assert read_submission(tmp_path / "t.json") == [
        {"instr_id": "1_0", "trajectory": [["a_0", 0.1, 0.0], ["a_1", 0.2, -0.5], ["a_3", 0.3, 0.5]]}
    ]
    with pytest.raises(ValueError, match="2 headings"):
        write_submission(tmp_path / "t.json", ["1_0"], [ids], [[0.1, 0.2]])


def test_official_equivalence_on_real_val_unseen(shared_data, tmp_path):
    """Random valid trajectories on real val_unseen: the scorer equals the official formulas."""
    split = shared_data / "R2R" / "R2R_val_unseen.json"
    entries = load_r2r_entries(split)
    scans = sorted({e["scan"] for e in entries})
    graphs = official_graphs(shared_data / "connectivity", scans)
    rng = np.random.default_rng(2349)
    submission = random_submission(rng, graphs, entries)
    (tmp_path / "traj.json").write_text(json.dumps(submission))
    summary = score_cli(shared_data / "connectivity", split, tmp_path / "traj.json", tmp_path / "per.json")
    per_episode = json.loads((tmp_path / "per.json").read_text())
    expected_summary, expected_rows = official_score(graphs, entries, submission)
    assert summary["num_episodes"] == 2349
    assert 0.2 < summary["success_rate"] < 0.8
    assert_agree(summary, per_episode, expected_summary, expected_rows, 1e-6)
    assert not any(math.isnan(r["cls"]) for r in per_episode)

    # The jitted float32 metrics give the same scores.
    world = load_world(shared_data / "connectivity", scans)
    episodes = build_episodes(entries, world, Vocabulary((PAD, UNK, EOS)))
    trajectories = validate_submission(world, episodes, submission)
    horizon = max(len(t) for t in trajectories.values())
    traj = np.zeros((len(episodes), horizon), np.int32)
    traj_mask = np.zeros((len(episodes), horizon), bool)
    for row, instr_id in enumerate(episodes.instr_ids):
        traj[row, : len(trajectories[instr_id])] = trajectories[instr_id]
        traj_mask[row, : len(trajectories[instr_id])] = True
    metrics = jax.jit(batch_metrics)(
        world.sim_params(), episodes.scan, traj, traj_mask, episodes.path, episodes.path_mask
    )
    assert [r["instr_id"] for r in per_episode] == list(episodes.instr_ids)
    for key in ("trajectory_length", "nav_error", "oracle_error", "success", "spl", "ndtw", "sdtw", "cls"):
        expected = np.array([float(r[key]) for r in per_episode])
        np.testing.assert_allclose(np.asarray(getattr(metrics, key), np.float64), expected, atol=1e-5, err_msg=key)
