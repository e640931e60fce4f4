"""R2R instruction tokenizer and vocabulary (numpy, not jittable).

Tokenization follows the original R2R baseline (Matterport3DSimulator `tasks/R2R/utils.py`):
split on runs of non-word characters with the regex `(\\W+)`, keeping the separators, strip and
lower-case every piece, drop empty pieces, and break a piece made only of punctuation into single
characters unless it is all full stops (`..` stays one token). Quirks of that rule are kept on
purpose, because the shipped vocabularies were built with it: a piece such as `. .` (punctuation
with an inner space) is one token, and it is in `train_vocab.txt`.

Encoding differs from the baseline in two documented ways: words are not reversed (an encoder
can reverse them itself), and an instruction longer than `max_tokens - 1` words is truncated
*before* `<EOS>` is appended, so every encoding ends with `<EOS>` (the baseline cut `<EOS>` off).
"""
from __future__ import annotations

import collections
import dataclasses
import pathlib
import re
import string
from typing import Iterable

import numpy as np

from egp_jax import fileio
from egp_jax.errors import DataError

__all__ = ["EOS", "MAX_TOKENS", "PAD", "SPECIAL_TOKENS", "UNK", "tokenize", "Vocabulary"]

PAD = "<PAD>"
UNK = "<UNK>"
EOS = "<EOS>"
SPECIAL_TOKENS = (PAD, UNK, EOS)
MAX_TOKENS = 80  # the original code's instruction length, <EOS> included

_SPLIT_REGEX = re.compile(r"(\W+)")
_PUNCTUATION = frozenset(string.punctuation)


def tokenize(text: str) -> list[str]:
    """Splits an instruction into lower-case words and punctuation, as the R2R baseline does."""
    tokens: list[str] = []
    for piece in _SPLIT_REGEX.split(text.strip()):
        word = piece.strip().lower()
        if not word:
            continue
        if all(c in _PUNCTUATION for c in word) and not all(c == "." for c in word):
            tokens.extend(word)
        else:
            tokens.append(word)
    return tokens


@dataclasses.dataclass(frozen=True)
class Vocabulary:
    """A frozen word list; a word's id is its position (`<PAD>` must be 0).

    Build with `from_file` or `build`; every vocabulary holds `<PAD>`, `<UNK>` and `<EOS>`.
    """

    words: tuple[str, ...]
    word_to_id: dict[str, int] = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self):
        lookup: dict[str, int] = {}
        for i, word in enumerate(self.words):
            if word in lookup:
                raise DataError(f"vocabulary lists {word!r} twice (ids {lookup[word]} and {i})")
            lookup[word] = i
        missing = [t for t in SPECIAL_TOKENS if t not in lookup]
        if missing:
            raise DataError(f"vocabulary lacks the special tokens {missing}")
        if lookup[PAD] != 0:
            # EpisodeBatch pads tokens with 0, which must read as <PAD>.
            raise DataError(f"vocabulary must have {PAD} at id 0, found it at {lookup[PAD]}")
        object.__setattr__(self, "word_to_id", lookup)

    def __len__(self) -> int:
        return len(self.words)

    def __contains__(self, word: object) -> bool:
        return word in self.word_to_id

    @property
    def pad_id(self) -> int:
        return self.word_to_id[PAD]

    @property
    def unk_id(self) -> int:
        return self.word_to_id[UNK]

    @property
    def eos_id(self) -> int:
        return self.word_to_id[EOS]

    @classmethod
    def from_file(cls, path: str | pathlib.Path) -> "Vocabulary":
        """Reads a vocabulary file with one word per line; ids follow the file's order.

        Raises:
          DataError: an unreadable file, a blank line, a repeated word, missing special tokens.
        """
        path = pathlib.Path(path)
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as err:
            raise DataError(f"{path}: cannot read vocabulary: {err}") from err
        words = [line.strip() for line in lines]
        for number, word in enumerate(words, start=1):
            if not word:
                raise DataError(f"{path}: line {number} is blank")
        try:
            return cls(tuple(words))
        except DataError as err:
            raise DataError(f"{path}: {err}") from None

    @classmethod
    def build(cls, texts: Iterable[str], min_count: int = 5) -> "Vocabulary":
        """Builds the vocabulary of `texts` as the baseline's `build_vocab` does.

        The special tokens come first, then every word seen at least `min_count` times, most
        frequent first (ties in order of first appearance).
        """
        counts: collections.Counter[str] = collections.Counter()
        for text in texts:
            counts.update(tokenize(text))
        words = list(SPECIAL_TOKENS)
        words += [w for w, n in counts.most_common() if n >= min_count and w not in SPECIAL_TOKENS]
        return cls(tuple(words))

    def save(self, path: str | pathlib.Path) -> None:
        """Writes one word per line, the format `from_file` reads."""
        fileio.atomic_write_text(path, "".join(f"{w}\n" for w in self.words))

    def encode_tokens(self, tokens: list[str], max_tokens: int = MAX_TOKENS) -> tuple[np.ndarray, list[str]]:
        """Maps tokens to ids, truncated to `max_tokens - 1` words, then `<EOS>`.

        Returns:
          ids: [<= max_tokens] int32 ending with `<EOS>`.
          unknown: the kept words that are not in the vocabulary (each became `<UNK>`).
        """
        if max_tokens < 1:
            raise ValueError(f"max_tokens must leave room for {EOS}, got {max_tokens}")
        kept = tokens[: max_tokens - 1]
        ids = [self.word_to_id.get(w, self.unk_id) for w in kept]
        unknown = [w for w in kept if w not in self.word_to_id]
        ids.append(self.eos_id)
        return np.asarray(ids, dtype=np.int32), unknown

    def encode(self, text: str, max_tokens: int = MAX_TOKENS) -> tuple[np.ndarray, int]:
        """Tokenizes and encodes one instruction.

        Returns:
          ids: [<= max_tokens] int32, the last one `<EOS>`.
          num_unknown: how many kept words became `<UNK>`.
        """
        ids, unknown = self.encode_tokens(tokenize(text), max_tokens)
        return ids, len(unknown)

    def decode(self, ids: Iterable[int]) -> list[str]:
        """The words of `ids`, stopping at the first `<PAD>` or `<EOS>`."""
        words = []
        for i in ids:
            i = int(i)
            if i in (self.pad_id, self.eos_id):
                break
            words.append(self.words[i])
        return words
