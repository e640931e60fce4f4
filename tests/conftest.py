"""Shared test fixtures and settings.

Rank promotion raises so that silent broadcasting bugs fail loudly (as equinox's tests do).
"""
import os
import pathlib

from egp_jax.xla_setup import single_threaded_eigen

single_threaded_eigen()  # before the backend starts; the tests' subprocesses inherit it

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = pathlib.Path(os.environ.get("EGP_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """The real R2R data beside the project; tests that need it skip with a reason when absent."""
    if not (SHARED_DATA / "connectivity").is_dir():
        pytest.skip(f"real R2R data not found at {SHARED_DATA} (set EGP_SHARED_DATA)")
    return SHARED_DATA
