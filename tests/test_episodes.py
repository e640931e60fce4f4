"""Tests for egp_jax.env.episodes: the R2R/R4R reader, EpisodeSet and EpisodeBatch rows."""
import json

import jax
import numpy as np
import pytest

from egp_jax.env.episodes import (
    EpisodeBatch,
    build_episodes,
    load_r2r_entries,
    load_split,
    split_path,
)
from egp_jax.env.tokenizer import EOS, PAD, UNK, Vocabulary
from egp_jax.env.world import ScanGraph, World, load_world
from egp_jax.errors import DataError


def _line_graph(scan, n):
    """Viewpoints `<scan>_0 .. <scan>_{n-1}` on the x axis, 1 m apart, joined in a line."""
    positions = np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=1)
    edges = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    return ScanGraph(scan, tuple(f"{scan}_{i}" for i in range(n)), positions, np.zeros(n), edges)


@pytest.fixture
def world():
    # Scans of different sizes, so that padding is exercised.
    return World.from_graphs([_line_graph("scanA", 5), _line_graph("scanB", 3)])


@pytest.fixture
def vocab():
    return Vocabulary((PAD, UNK, EOS, "walk", "stop", "."))


def _entries():
    return [
        {"path_id": 7, "scan": "scanA", "path": ["scanA_0", "scanA_1", "scanA_2"], "heading": 1.5,
         "distance": 2.0, "instructions": ["Walk.", "walk walk stop", "Hop zebra."]},
        {"path_id": 9, "scan": "scanB", "path": ["scanB_2", "scanB_1"], "heading": 0.25,
         "distance": 1.0, "instructions": ["stop"]},
        {"path_id": 11, "scan": "scanA", "path": ["scanA_4"], "heading": 3.0, "instructions": ["walk"]},
    ]


def _write(tmp_path, payload, name="R2R_x.json"):
    path = tmp_path / name
    path.write_text(payload if isinstance(payload, str) else json.dumps(payload))
    return path


def test_load_and_build(tmp_path, world, vocab):
    path = _write(tmp_path, _entries())
    entries = load_r2r_entries(path)
    episodes = build_episodes(entries, world, vocab, max_tokens=6, source=str(path))
    assert len(episodes) == 5
    assert episodes.instr_ids == ("7_0", "7_1", "7_2", "9_0", "11_0")
    assert episodes.scan.tolist() == [0, 0, 0, 1, 0]
    assert episodes.start.tolist() == [0, 0, 0, 2, 4]
    assert episodes.goal.tolist() == [2, 2, 2, 1, 4]
    assert episodes.max_path_len == 3
    np.testing.assert_array_equal(episodes.path[3], [2, 1, 1])  # padded with the last viewpoint
    np.testing.assert_array_equal(episodes.path_mask[3], [True, True, False])
    np.testing.assert_array_equal(episodes.path[4], [4, 4, 4])
    assert episodes.has_reference.tolist() == [True, True, True, True, False]
    np.testing.assert_allclose(episodes.heading, [1.5, 1.5, 1.5, 0.25, 3.0])
    np.testing.assert_array_equal(episodes.tokens[0], [3, 5, 2, 0, 0, 0])
    np.testing.assert_array_equal(episodes.token_mask[0], [1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(episodes.tokens[2], [1, 1, 5, 2, 0, 0])  # hop, zebra unknown
    assert episodes.unknown_words == {"hop": 1, "zebra": 1}
    assert episodes.num_unknown_tokens == 2
    assert episodes.num_truncated == 0
    assert episodes.instr_index()["9_0"] == 3


def test_truncation_is_counted(world, vocab):
    entries = [dict(_entries()[0], instructions=["walk " * 10])]
    episodes = build_episodes(entries, world, vocab, max_tokens=4)
    np.testing.assert_array_equal(episodes.tokens[0], [3, 3, 3, 2])
    assert episodes.num_truncated == 1


def test_batch_rows(world, vocab):
    episodes = build_episodes(_entries(), world, vocab, max_tokens=6, max_path_len=4)
    batch = episodes.batch([3, 0])
    assert isinstance(batch, EpisodeBatch)
    for leaf in jax.tree_util.tree_leaves(batch):
        assert isinstance(leaf, jax.Array) and leaf.shape[0] == 2
    assert batch.path.shape == (2, 4) and batch.tokens.shape == (2, 6)
    assert batch.index.tolist() == [3, 0]
    assert batch.scan.tolist() == [1, 0]
    assert batch.path.dtype == np.int32 and batch.heading.dtype == np.float32
    np.testing.assert_array_equal(batch.path[0], [2, 1, 1, 1])
    with pytest.raises(IndexError):
        episodes.batch([5])


@pytest.mark.parametrize(
    "payload, message",
    [
        ("[{", "malformed JSON"),
        ('{"path_id": 1}', "expected a JSON list"),
        ([5], "entry 0: expected an object"),
    ],
)
def test_load_rejects_bad_files(tmp_path, payload, message):
    path = _write(tmp_path, payload)
    with pytest.raises(DataError, match=message) as err:
        load_r2r_entries(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"scan": None}, "missing field 'scan'"),
        ({"path": None}, "missing field 'path'"),
        ({"instructions": None}, "missing field 'instructions'"),
        ({"heading": None}, "missing field 'heading'"),
        ({"path_id": None}, "missing field 'path_id'"),
        ({"path_id": "9"}, "'path_id' must be an integer"),
        ({"path_id": True}, "'path_id' must be an integer"),
        ({"scan": 3}, "'scan' must be a non-empty string"),
        ({"path": []}, "'path' must be a non-empty list"),
        ({"path": ["scanB_0", 1]}, "'path' must be a non-empty list"),
        ({"heading": "north"}, "'heading' must be a finite number"),
        ({"instructions": "walk"}, "'instructions' must be a non-empty list"),
        ({"distance": [1]}, "'distance' must be a finite number"),
        ({"path_id": 7}, "path_id 7 repeats entry 0"),
    ],
)
def test_load_rejects_bad_entries(tmp_path, change, message):
    entries = _entries()
    for key, value in change.items():
        if value is None:
            del entries[1][key]
        else:
            entries[1][key] = value
    path = _write(tmp_path, entries)
    with pytest.raises(DataError, match=message) as err:
        load_r2r_entries(path)
    assert f"{path}: entry 1" in str(err.value)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"scan": "scanZ"}, "scan 'scanZ' has no connectivity graph"),
        ({"path": ["scanB_0", "scanA_1"]}, "viewpoint 'scanA_1' is not an included viewpoint of scan 'scanB'"),
        ({"path": ["scanB_0", "scanB_2"]}, "steps 0 -> 1 .* are not adjacent"),
        ({"path": ["scanB_0", "scanB_0"]}, "are not adjacent"),
    ],
)
def test_build_rejects_paths_that_do_not_fit_the_world(world, vocab, change, message):
    entries = _entries()
    entries[1].update(change)
    with pytest.raises(DataError, match=message) as err:
        build_episodes(entries, world, vocab, source="R2R_x.json")
    assert "R2R_x.json: entry 1 (path_id 9)" in str(err.value)


def test_build_rejects_paths_longer_than_capacity(world, vocab):
    with pytest.raises(DataError, match="entry 0 .*3 viewpoints, above max_path_len=2"):
        build_episodes(_entries(), world, vocab, max_path_len=2)


@pytest.mark.parametrize("dataset", ["R2R", "R4R"])
def test_load_split(tmp_path, world, vocab, dataset):
    (tmp_path / dataset).mkdir()
    _write(tmp_path / dataset, _entries(), f"{dataset}_val.json")
    assert split_path(tmp_path, "val", dataset) == tmp_path / dataset / f"{dataset}_val.json"
    episodes = load_split(tmp_path, "val", world, vocab, dataset=dataset)
    assert len(episodes) == 5 and episodes.source.endswith(f"{dataset}_val.json")
    with pytest.raises(DataError, match="episode file not found"):
        load_split(tmp_path, "test", world, vocab, dataset=dataset)


def test_split_path_rejects_unknown_dataset(tmp_path):
    with pytest.raises(DataError, match="unknown dataset"):
        split_path(tmp_path, "val", "R3R")


# paths, instructions, scans (the data README)
SPLIT_COUNTS = {
    "train": (4675, 14039, 61),
    "val_seen": (340, 1021, 56),
    "val_unseen": (783, 2349, 11),
    "test": (1391, 4173, 18),
}


def test_real_splits_load(shared_data):
    """All four R2R splits load, with the counts of the data README."""
    world = load_world(shared_data / "connectivity")
    vocab = Vocabulary.from_file(shared_data / "vocab" / "train_vocab.txt")
    loaded = {}
    for split, (num_paths, num_instructions, num_scans) in SPLIT_COUNTS.items():
        episodes = loaded[split] = load_split(shared_data, split, world, vocab)
        assert len(episodes) == num_instructions, split
        assert len({i.split("_")[0] for i in episodes.instr_ids}) == num_paths
        assert len(set(episodes.scan.tolist())) == num_scans
        assert len(set(episodes.instr_ids)) == num_instructions
        # The official evaluation scores <path_id>_0..2: 1,020 of val_seen's 1,021 instructions.
        assert int(episodes.scored.sum()) == 3 * num_paths, split
        assert np.all(episodes.token_mask[:, 0]) and np.all(episodes.tokens[:, 0] != 0)
        lengths = episodes.token_mask.sum(axis=1)
        assert np.all(episodes.tokens[np.arange(len(episodes)), lengths - 1] == vocab.eos_id)
        if split == "test":
            assert not episodes.has_reference.any()
            np.testing.assert_array_equal(episodes.goal, episodes.start)
        else:
            assert episodes.has_reference.all()
            assert episodes.path_mask.sum(axis=1).min() >= 2
    # The vocabulary keeps the train words seen at least 5 times: rarer ones are unknown.
    unknown = loaded["train"].unknown_words
    assert 0 < max(unknown.values()) < 5 and not set(unknown) & set(vocab.words)
    assert loaded["val_unseen"].num_unknown_tokens == 625
