"""Pictures: per-decision graph snapshots (hand-made and against a real rollout), PNG files, and
the caller's matplotlib (backend, settings) left as it was."""
import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from egp_jax import viz
from egp_jax.env import synth
from egp_jax.training import runs
from tests.test_evaluate import make_run

REPO = pathlib.Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
EPISODES = 3  # one batch shape for the rollout test and visualize_run: one compile


def test_snapshots_of_a_hand_made_episode():
    # Slots: 0 start; 1, 2 seen at decision 0; 3 seen at decision 1 (from 1); 4 seen at 2 (from 3);
    # slot 5 is padding. The agent jumps to 1, then to 3 (two hops: 1 -> 3 is direct, say), then STOPs.
    step_added = np.array([0, 0, 0, 1, 2, 0])
    node_mask = np.array([1, 1, 1, 1, 1, 0], bool)
    edge_src = np.array([0, 0, 1, 1, 3, 3, 0])
    edge_dst = np.array([1, 2, 0, 3, 1, 4, 0])
    edge_mask = np.array([1, 1, 1, 1, 1, 1, 0], bool)
    action = np.array([1, 3, 3, 3])
    stop = np.array([0, 0, 1, 0], bool)
    active = np.array([1, 1, 1, 0], bool)
    target = np.array([1, 3, 3, 0])
    route_hops = np.array([1, 2, 0, 0])
    action_mask = np.zeros((4, 6), bool)
    action_mask[0, [0, 1, 2]] = True
    action_mask[1, [1, 2, 3]] = True
    action_mask[2, [2, 3, 4]] = True
    logits = np.where(action_mask, np.log(np.array([1.0, 1.0, 2.0, 1.0, 1.0, 1.0]))[None, :], -1e9)
    snaps = viz.graph_snapshots(step_added, node_mask, edge_src, edge_dst, edge_mask, action, stop, active, target,
                                route_hops, logits, action_mask)
    assert [s.decision for s in snaps] == [0, 1, 2]
    assert [s.current for s in snaps] == [0, 1, 3]
    assert [np.flatnonzero(s.visited).tolist() for s in snaps] == [[0], [0, 1], [0, 1, 3]]
    assert [np.flatnonzero(s.node_mask).tolist() for s in snaps] == [[0, 1, 2], [0, 1, 2, 3], [0, 1, 2, 3, 4]]
    # Edges leave visited nodes and end at present ones.
    assert [np.flatnonzero(s.edge_mask).tolist() for s in snaps] == [[0, 1], [0, 1, 2, 3], [0, 1, 2, 3, 4, 5]]
    assert [(s.path_start, s.path_end) for s in snaps] == [(1, 2), (2, 4), (4, 4)]
    assert [s.stop for s in snaps] == [False, False, True]
    np.testing.assert_allclose(snaps[0].probabilities, [0.25, 0.25, 0.5, 0, 0, 0])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("data") / "synth_small"
    synth.generate(data_dir, size="small", progress=False)
    out = tmp_path_factory.mktemp("runs") / "tiny"
    make_run(data_dir, out)
    return out


def test_snapshots_match_the_rollout(run_dir):
    """At each decision the valid actions are the frontier plus the current node, and the last
    snapshot's nodes and visited set are the final graph's."""
    run = runs.load_run(run_dir, ["val_unseen"], checkpoint="latest", devices=1)
    batch = run.dataset.splits["val_unseen"].batch(np.arange(EPISODES))
    carry, rec = jax.device_get(viz.rollout_graphs(run.agent, run.config.rollout, run.train_state.params,
                                                   run.dataset.sim_params, batch, jax.random.key(0)))
    g = carry.graph
    for b in range(EPISODES):
        snaps = viz.graph_snapshots(g.step_added[b], g.node_mask[b], g.edge_src[b], g.edge_dst[b], g.edge_mask[b],
                                    rec.action[b], rec.stop[b], rec.active[b], rec.target[b], rec.route_hops[b],
                                    rec.logits[b], rec.action_mask[b])
        assert len(snaps) == int(rec.active[b].sum()) >= 1
        for s in snaps:
            frontier = s.node_mask & ~s.visited
            expected = frontier.copy()
            expected[s.current] = True
            np.testing.assert_array_equal(rec.action_mask[b, s.decision], expected)
            assert s.probabilities[rec.action_mask[b, s.decision]].sum() == pytest.approx(1.0, abs=1e-5)
        last = snaps[-1]
        # A node is visited when a decision starts there, so the last jump's end stays frontier.
        np.testing.assert_array_equal(g.visited[b], last.visited)
        np.testing.assert_array_equal(g.node_mask[b], last.node_mask)
        assert last.path_end == int(carry.trajectory.mask[b].sum())


def test_visualize_run_writes_one_png_per_episode(run_dir, tmp_path):
    paths = viz.visualize_run(run_dir, split="val_unseen", num_episodes=EPISODES, out_dir=tmp_path, checkpoint="latest")
    assert len(paths) == EPISODES and len(set(paths)) == EPISODES
    for p in paths:
        data = pathlib.Path(p).read_bytes()
        assert data[:8] == PNG and len(data) > 20_000
        assert pathlib.Path(p).name.startswith("val_unseen_")


def test_learning_curves_png(tmp_path):
    events = [{"event": "train", "step": s, "loss": 2.0 / s} for s in (1, 2, 3, 4)]
    events += [{"event": "eval", "step": s, "eval": {"val_unseen": {"success_rate": 0.1 * s, "spl": 0.05 * s}}}
               for s in (2, 4)]
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps(e) + "\n" for e in events) + '{"event": "tra')  # a line cut by a kill
    out = viz.plot_learning_curves(path, tmp_path / "curves.png")
    data = out.read_bytes()
    assert data[:8] == PNG and len(data) > 10_000


# The caller's matplotlib set-up, chosen before the library is imported (as a notebook's inline
# backend is), must survive importing egp_jax.viz and drawing with it; a fresh process, so that
# the import itself is what is tested.
CALLER_BACKEND = textwrap.dedent("""
    import json, pathlib, sys
    import matplotlib
    matplotlib.use("svg")  # a backend the library does not use (it draws on Agg canvases)
    before = dict(matplotlib.rcParams)
    import numpy as np
    from egp_jax import viz
    out = pathlib.Path(sys.argv[1])
    (out / "metrics.jsonl").write_text(json.dumps({"event": "train", "step": 1, "loss": 1.0}) + "\\n")
    viz.plot_learning_curves(out / "metrics.jsonl", out / "curves.png")
    # One decision of a two-node graph: from slot 0 the agent jumps to slot 1 (one hop).
    mask = np.array([[True, True]])
    snaps = viz.graph_snapshots(
        np.array([0, 0]), np.array([True, True]), np.array([0]), np.array([1]), np.array([True]), np.array([1]),
        np.array([False]), np.array([True]), np.array([1]), np.array([1]), np.zeros((1, 2)), mask)
    positions = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    viz.draw_episode(snaps, np.array([0, 1]), np.array([0]), np.array([1]), positions, np.array([[1], [0]]),
                     mask.T, 2, np.array([0, 1]), np.array([0, 1]), "a hand-made episode", out / "episode.png")
    print(json.dumps({
        "backend": [matplotlib.get_backend(), matplotlib.rcParams["backend"]],
        "rc_changed": sorted(k for k, v in matplotlib.rcParams.items() if str(before.get(k)) != str(v)),
        "pyplot": "matplotlib.pyplot" in sys.modules,
        "files": sorted(p.name for p in out.iterdir()),
    }))
""")


def test_importing_and_drawing_leave_the_callers_matplotlib_alone(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    env.pop("MPLBACKEND", None)
    proc = subprocess.run([sys.executable, "-c", CALLER_BACKEND, str(tmp_path)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = json.loads(proc.stdout.splitlines()[-1])
    assert seen["backend"] == ["svg", "svg"]  # matplotlib.use("Agg") at import would make these "agg"
    assert seen["rc_changed"] == [] and seen["pyplot"] is False  # no pyplot state, no global setting
    # Written whole, under their names, with no temporary file left beside them.
    assert seen["files"] == ["curves.png", "episode.png", "metrics.jsonl"]
    for name in ("curves.png", "episode.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG
