"""Exceptions raised by egp_jax's readers and validators.

Every error names the file (or source) and the problem, so a user can fix the input.
"""


class DataError(ValueError):
    """Malformed or inconsistent input data (a file, a split, a feature table)."""


class SubmissionError(DataError):
    """A trajectory (submission) file the official evaluation would reject."""
