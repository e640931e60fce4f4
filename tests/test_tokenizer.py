"""Tests for egp_jax.env.tokenizer: the R2R baseline's tokenization, vocabulary files, encoding."""
import json

import numpy as np
import pytest

from egp_jax.env.tokenizer import EOS, MAX_TOKENS, PAD, UNK, Vocabulary, tokenize
from egp_jax.errors import DataError


@pytest.mark.parametrize(
    "text, expected",
    [
        ("Walk forward.", ["walk", "forward", "."]),
        ("Turn LEFT, then stop!", ["turn", "left", ",", "then", "stop", "!"]),
        ("Wait?! ", ["wait", "?", "!"]),
        ("go... now", ["go", "...", "now"]),  # all full stops stay one token
        ("go .. now", ["go", "..", "now"]),
        ("stop. . Go", ["stop", ". .", "go"]),  # the baseline keeps punctuation with an inner space
        ("it's the man-cave", ["it", "'", "s", "the", "man", "-", "cave"]),
        ('x,"y', ["x", ",", '"', "y"]),
        ("3rd floor", ["3rd", "floor"]),
        ("snake_case words", ["snake_case", "words"]),  # '_' is a word character for \W
        ("  \t  ", []),
        ("", []),
    ],
)
def test_tokenize(text, expected):
    assert tokenize(text) == expected


def _vocab(*words):
    return Vocabulary((PAD, UNK, EOS) + words)


def test_encode_known_and_unknown_words_are_counted():
    vocab = _vocab("walk", "to", "the", "door", ".")
    ids, num_unknown = vocab.encode("Walk to the red door.")
    assert ids.dtype == np.int32
    assert ids.tolist() == [3, 4, 5, 1, 6, 7, 2]
    assert num_unknown == 1
    ids, missing = vocab.encode_tokens(tokenize("Walk past the red sofa"))
    assert missing == ["past", "red", "sofa"]
    assert ids[-1] == vocab.eos_id


@pytest.mark.parametrize(
    "num_words, max_tokens, expected_len",
    [(0, MAX_TOKENS, 1), (79, MAX_TOKENS, 80), (80, MAX_TOKENS, 80), (200, MAX_TOKENS, 80), (5, 3, 3)],
)
def test_encode_truncates_before_eos(num_words, max_tokens, expected_len):
    vocab = _vocab("a", "b")
    text = " ".join(["a"] * num_words)
    ids, num_unknown = vocab.encode(text, max_tokens=max_tokens)
    assert len(ids) == expected_len
    assert ids[-1] == vocab.eos_id
    assert np.all(ids[:-1] == vocab.word_to_id["a"])
    assert num_unknown == 0


def test_unknown_words_beyond_truncation_are_not_counted():
    vocab = _vocab("a")
    text = " ".join(["a"] * 79 + ["zebra"] * 5)
    _, num_unknown = vocab.encode(text)
    assert num_unknown == 0
    _, num_unknown = vocab.encode("zebra " + text)
    assert num_unknown == 1


def test_build_orders_by_count_then_first_appearance():
    texts = ["b a c a", "c b a d", "e"]
    vocab = Vocabulary.build(texts, min_count=2)
    assert vocab.words == (PAD, UNK, EOS, "a", "b", "c")
    assert Vocabulary.build(texts, min_count=1).words[-2:] == ("d", "e")


def test_save_and_from_file_round_trip(tmp_path):
    vocab = _vocab("walk", ". .", "..")
    vocab.save(tmp_path / "vocab.txt")
    again = Vocabulary.from_file(tmp_path / "vocab.txt")
    assert again.words == vocab.words
    assert again.encode("walk . . walk ..")[0].tolist() == [3, 4, 3, 5, 2]


@pytest.mark.parametrize(
    "lines, message",
    [
        (["<UNK>", "<PAD>", "<EOS>", "a"], "at id 0"),
        (["<PAD>", "<UNK>", "a"], "special tokens"),
        (["<PAD>", "<UNK>", "<EOS>", "a", "a"], "twice"),
        (["<PAD>", "<UNK>", "", "<EOS>"], "line 3 is blank"),
    ],
)
def test_from_file_rejects_bad_vocabularies(tmp_path, lines, message):
    path = tmp_path / "vocab.txt"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=message) as err:
        Vocabulary.from_file(path)
    assert str(path) in str(err.value)


def test_from_file_missing(tmp_path):
    with pytest.raises(DataError, match="cannot read vocabulary"):
        Vocabulary.from_file(tmp_path / "absent.txt")


def test_decode_stops_at_eos():
    vocab = _vocab("walk", "left")
    assert vocab.decode([3, 4, 2, 3, 0]) == ["walk", "left"]


def test_real_vocabularies_are_rebuilt_exactly(shared_data):
    """The shipped vocab files equal `build` (min_count 5) on train and train+val, in order."""
    train = Vocabulary.from_file(shared_data / "vocab" / "train_vocab.txt")
    assert train.words[:3] == (PAD, UNK, EOS) and len(train) == 991
    splits = {
        s: json.loads((shared_data / "R2R" / f"R2R_{s}.json").read_text())
        for s in ("train", "val_seen", "val_unseen")
    }
    texts = [t for e in splits["train"] for t in e["instructions"]]
    assert Vocabulary.build(texts, min_count=5).words == train.words
    trainval = Vocabulary.from_file(shared_data / "vocab" / "trainval_vocab.txt")
    texts += [t for s in ("val_seen", "val_unseen") for e in splits[s] for t in e["instructions"]]
    assert Vocabulary.build(texts, min_count=5).words == trainval.words
