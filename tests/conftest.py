"""Shared test fixtures and settings.

Rank promotion raises so that silent broadcasting bugs fail loudly (as equinox's tests do).
The tests compile far more than they run (hundreds of small programs, each run a few times),
so XLA's backend optimisations are off (`JAX_DISABLE_MOST_OPTIMIZATIONS`: LLVM at -O0, about
1.5x less time per compile-bound test here); the HLO passes, and so what is computed, stay as in
training. Set `JAX_DISABLE_MOST_OPTIMIZATIONS=0` to test the optimised programs.
For the same reason the tests compile with XLA:CPU's classic elemental emitters instead of its
MLIR fusion emitters (`--xla_cpu_use_fusion_emitters=false`): the training rollout's gradient,
the suite's largest program, compiles in 22 s instead of 49 s on a 2-core Xeon (2026-12-17), and
the programs compute the same operations. `EGP_TEST_FUSION_EMITTERS=1` keeps the default emitters.

The persistent XLA compilation cache lives in one private folder per test session (made here
with `tempfile.mkdtemp`, removed when the session ends), never at a shared or predictable path
and never in the CLI's `~/.cache/egp_jax/xla`: the folder is exported as `EGP_COMPILATION_CACHE`,
which the CLI entry points (`xla_setup.enable_default_compilation_cache`), the tests'
subprocesses and pytest-xdist's workers inherit. Set `EGP_TEST_XLA_CACHE=<folder>` to keep a
cache across sessions (the folder is then yours: not removed), or `EGP_TEST_XLA_CACHE=` (empty)
to run without one.
"""
import os
import pathlib
import shutil
import tempfile

os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")  # before jax is imported; subprocesses inherit it
if os.environ.get("EGP_TEST_FUSION_EMITTERS") != "1" and "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_cpu_use_fusion_emitters=false".strip()

from egp_jax import xla_setup  # noqa: E402
from egp_jax.xla_setup import single_threaded_eigen  # noqa: E402

single_threaded_eigen()  # before the backend starts; the tests' subprocesses inherit it

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
# In case a plugin imported jax before this file set the variable.
jax.config.update("jax_disable_most_optimizations", os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] not in ("0", "false"))

# The session's compilation cache (see the module docstring). The first process to load this file
# (pytest itself, or xdist's controller) makes the folder and exports it through
# EGP_TEST_XLA_CACHE too, so that xdist's workers, which inherit the environment, share it
# instead of making their own; only the process that made it removes it.
_OWN_XLA_CACHE = "EGP_TEST_XLA_CACHE" not in os.environ
if _OWN_XLA_CACHE:
    os.environ["EGP_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="egp_jax_test_xla_")
os.environ["EGP_COMPILATION_CACHE"] = os.environ["EGP_TEST_XLA_CACHE"]  # empty: off
XLA_CACHE = xla_setup.enable_default_compilation_cache()  # the folder, or None when off


def pytest_unconfigure(config):
    if _OWN_XLA_CACHE:
        shutil.rmtree(os.environ["EGP_TEST_XLA_CACHE"], ignore_errors=True)


@pytest.fixture(scope="session")
def xla_cache() -> str | None:
    """The session's compilation cache folder (None when `EGP_TEST_XLA_CACHE` is empty: off)."""
    return XLA_CACHE


REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = pathlib.Path(os.environ.get("EGP_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """The real R2R data beside the project; tests that need it skip with a reason when absent."""
    if not (SHARED_DATA / "connectivity").is_dir():
        pytest.skip(f"real R2R data not found at {SHARED_DATA} (set EGP_SHARED_DATA)")
    return SHARED_DATA


# The suite runs in two xdist workers, one test file at a time each (`--dist loadfile`, see the
# Makefile). A few files hold most of its time (each traces and compiles whole rollouts), so
# they are handed out first and the many short files fill in after them: both workers then
# finish together. Measured with `pytest --durations=0` (2026-12-22, 2-core AMD EPYC, cold XLA
# cache; seconds per file, `make test`'s selection): only the order depends on this list, never
# what runs.
HEAVIEST_FIRST = (
    "test_rollout_drivers.py",  # ~170 s
    "test_faults.py",  # ~120 s (real kills of `egp train` subprocesses, each resumed)
    "test_distributed.py",  # ~110 s (two processes)
    "test_results.py",  # ~105 s
    "test_rollout.py",  # ~75 s
    "test_train.py",  # ~60 s
    "test_evaluate.py",  # ~50 s
    "test_parallel.py",  # ~40 s
    "test_tensorboard.py",  # ~25 s
    "test_bench.py",  # ~15 s
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
