"""Exceptions raised by egp_jax's readers and validators.

Every error names the file (or source) and the problem, so a user can fix the input.
"""
from __future__ import annotations

import enum
import json
import pathlib
from typing import Any, TypeVar

__all__ = ["E", "ConfigError", "DataError", "parse_enum", "read_json", "RunFolderError", "SubmissionError"]

E = TypeVar("E", bound=enum.Enum)


class DataError(ValueError):
    """Malformed or inconsistent input data (a file, a split, a feature table)."""


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (it holds a run and neither resume nor restart
    was asked for; no checkpoint restores; the config differs from the run's)."""


class ConfigError(ValueError):
    """An invalid configuration value (the message names the field)."""


class SubmissionError(DataError):
    """A trajectory (submission) file the official evaluation would reject."""


def read_json(path: str | pathlib.Path, what: str, error: type[DataError] = DataError) -> Any:
    """Parses a JSON file, raising `error` naming the file for an unreadable file or bad JSON.

    Args:
      path: the file.
      what: what the file is, for the message ("episode file", "trajectory file").
      error: the exception class to raise.
    """
    path = pathlib.Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{path}: cannot read {what}: {err}") from err
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"{path}: malformed JSON: {err}") from err


def parse_enum(cls: type[E], name: str, what: str) -> E:
    """The member of `cls` whose value is `name`; a ValueError listing the valid values else."""
    try:
        return cls(name)
    except ValueError:
        raise ValueError(f"unknown {what} {name!r}; valid: {[m.value for m in cls]}") from None
