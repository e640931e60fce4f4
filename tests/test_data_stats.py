"""Tests of egp_jax.env.stats on a small generated directory and on the real R2R data."""
import json
import pathlib
import re

import numpy as np
import pytest

from egp_jax.env import stats as data_stats
from egp_jax.env import synth
from egp_jax.errors import DataError


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("synth_stats")
    synth.generate(out, seed=3, size="small", progress=False)
    return out


@pytest.fixture(scope="module")
def synth_stats(synth_dir) -> dict:
    return data_stats.compute_stats(synth_dir)


def _direct(synth_dir: pathlib.Path) -> dict:
    """The same statistics from the raw JSON, without egp_jax's readers."""
    per_scan, degrees, lengths, positions = [], [], [], {}
    for path in sorted((synth_dir / "connectivity").glob("*_connectivity.json")):
        raw = json.loads(path.read_text())
        inc = np.array([e["included"] for e in raw])
        unob = np.array([e["unobstructed"] for e in raw])[np.ix_(inc, inc)]
        xyz = np.array([e["pose"] for e in raw])[inc][:, [3, 7, 11]]
        per_scan.append(int(inc.sum()))
        degrees += unob.sum(axis=1).tolist()
        i, j = np.nonzero(np.triu(unob, 1))
        lengths += np.linalg.norm(xyz[i] - xyz[j], axis=1).tolist()
        scan = path.name[:11]
        for e, p in zip([e for e in raw if e["included"]], xyz):
            positions[(scan, e["image_id"])] = p
    splits = {}
    for split in ("train", "val_seen", "val_unseen", "test"):
        entries = json.loads((synth_dir / "R2R" / f"R2R_{split}.json").read_text())
        metres = [
            sum(np.linalg.norm(positions[(e["scan"], a)] - positions[(e["scan"], b)])
                for a, b in zip(e["path"], e["path"][1:]))
            for e in entries if len(e["path"]) > 1
        ]
        splits[split] = {
            "paths": len(entries),
            "instructions": sum(len(e["instructions"]) for e in entries),
            "viewpoints": [len(e["path"]) for e in entries if len(e["path"]) > 1],
            "metres": metres,
            "distance": [e["distance"] for e in entries if "distance" in e],
            # Every grammar word is letters or one punctuation mark, so a plain split matches R2R's.
            "tokens": [len(re.findall(r"[a-z]+|[.,]", t.lower())) for e in entries for t in e["instructions"]],
            "words": {w for e in entries for t in e["instructions"] for w in re.findall(r"[a-z]+|[.,]", t.lower())},
        }
    return {"per_scan": per_scan, "degrees": degrees, "lengths": lengths, "splits": splits}


def test_graph_statistics_match_direct_computation(synth_dir, synth_stats):
    direct = _direct(synth_dir)
    assert synth_stats["buildings"] == len(direct["per_scan"]) == 6
    assert synth_stats["viewpoints"]["total"] == sum(direct["per_scan"])
    assert synth_stats["viewpoints"]["min"] == min(direct["per_scan"])
    assert synth_stats["viewpoints"]["max"] == max(direct["per_scan"])
    assert synth_stats["viewpoints"]["mean"] == pytest.approx(np.mean(direct["per_scan"]))
    assert synth_stats["edges"] == len(direct["lengths"])
    assert synth_stats["degree"]["mean"] == pytest.approx(np.mean(direct["degrees"]))
    assert synth_stats["degree"]["max"] == max(direct["degrees"])
    assert synth_stats["edge_length_m"]["mean"] == pytest.approx(np.mean(direct["lengths"]))


@pytest.mark.parametrize("split", ["train", "val_seen", "val_unseen", "test"])
def test_split_statistics_match_direct_computation(synth_dir, synth_stats, split):
    direct = _direct(synth_dir)["splits"][split]
    got = synth_stats["splits"][split]
    assert got["paths"] == direct["paths"] and got["instructions"] == direct["instructions"]
    assert got["instruction_tokens"]["mean"] == pytest.approx(np.mean(direct["tokens"]))
    if split == "test":
        assert got["path_viewpoints"] is None and got["path_length_m"] is None
        return
    assert got["path_viewpoints"]["mean"] == pytest.approx(np.mean(direct["viewpoints"]))
    assert got["path_length_m"]["mean"] == pytest.approx(np.mean(direct["metres"]))
    # The R2R `distance` field holds the same length, rounded to centimetres.
    assert got["path_length_m"]["mean"] == pytest.approx(np.mean(direct["distance"]), abs=0.01)


def test_vocabulary_statistics(synth_dir, synth_stats):
    direct = _direct(synth_dir)["splits"]["train"]
    assert synth_stats["vocabulary"]["train_tokens"] == len(direct["words"])
    lines = (synth_dir / "vocab" / "train_vocab.txt").read_text().splitlines()
    assert synth_stats["vocabulary"]["vocab_file"] == len(lines)


def test_format_stats_side_by_side(synth_dir, synth_stats):
    table = data_stats.format_stats(synth_stats)
    assert synth_dir.name in table.splitlines()[0]
    assert f"{synth_stats['viewpoints']['total']:,}" in table
    other = dict(synth_stats, data_dir="/elsewhere/other", buildings=12345)
    both = data_stats.format_stats(synth_stats, other)
    header = both.splitlines()[0].split()
    assert header == ["statistic", synth_dir.name, "other"]
    row = next(line for line in both.splitlines() if line.startswith("buildings"))
    assert row.split()[-2:] == ["6", "12,345"]
    assert len(both.splitlines()) == len(table.splitlines())


def test_missing_connectivity_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="connectivity"):
        data_stats.compute_stats(tmp_path)


def test_real_data_statistics(shared_data):
    stats = data_stats.compute_stats(shared_data)
    # The counts in ../shared/data/README.md.
    assert stats["buildings"] == 90
    assert stats["viewpoints"]["total"] == 10_567
    assert stats["viewpoints"]["min"] == 8 and stats["viewpoints"]["max"] == 348
    assert stats["edges"] == 21_468
    assert stats["degree"]["max"] == 13
    expected = {"train": (4_675, 14_039, 61), "val_seen": (340, 1_021, 56), "val_unseen": (783, 2_349, 11),
                "test": (1_391, 4_173, 18)}
    for split, (num_paths, num_instructions, num_scans) in expected.items():
        got = stats["splits"][split]
        assert (got["paths"], got["instructions"], got["scans"]) == (num_paths, num_instructions, num_scans)
    assert stats["splits"]["test"]["path_length_m"] is None
    assert 9.0 < stats["splits"]["train"]["path_length_m"]["mean"] < 11.0
    assert stats["splits"]["train"]["path_viewpoints"]["min"] == 4
    assert stats["vocabulary"]["vocab_file"] == 991
    table = data_stats.format_stats(stats)
    assert "10,567" in table and "14,039" in table
