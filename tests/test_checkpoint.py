"""Checkpoints: exact typed round trips, bounded retention, damaged steps reported and skipped."""
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from egp_jax.config import OptimConfig
from egp_jax.training import checkpoint
from egp_jax.training.checkpoint import CheckpointStore, CheckpointWarning
from egp_jax.training.state import TrainState, make_optimizer


def _state(seed: int) -> TrainState:
    """A TrainState with the leaf kinds a real one has: float/int arrays, a typed key, optax
    NamedTuples with non-trivial Adam moments."""
    rng = np.random.default_rng(seed)
    params = {
        "encoder": {"kernel": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32),
                    "bias": jnp.asarray(rng.normal(size=(4,)), jnp.float32)},
        "embed": jnp.asarray(rng.normal(size=(5, 2)), jnp.bfloat16),
        "scale": jnp.float32(rng.normal()),
    }
    opt = make_optimizer(OptimConfig(learning_rate=1e-2, grad_clip_norm=1.0))
    opt_state = opt.init(params)
    for _ in range(2):
        grads = jax.tree.map(lambda p: jnp.ones_like(p) * 0.5, params)
        updates, opt_state = opt.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
    return TrainState(step=jnp.int32(seed), params=params, opt_state=opt_state,
                      key=jax.random.fold_in(jax.random.key(7), seed))


def _assert_identical(a, b):
    """Same pytree structure, node types, dtypes, shapes and bits."""
    assert jax.tree.structure(a) == jax.tree.structure(b)
    assert type(a) is type(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert type(x) is type(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture
def store(tmp_path):
    s = CheckpointStore(tmp_path / "ckpt", max_to_keep=3)
    yield s
    s.close()


def test_round_trip_is_exact_and_typed(store):
    original = _state(1)
    store.save(1, original, {"score": 0.5})
    restored = store.restore(1, _state(99))  # the target's values must not leak into the result
    _assert_identical(restored.tree, original)
    assert restored.step == 1 and restored.info == {"score": 0.5}
    assert isinstance(restored.tree, TrainState)
    clip_state, adam_state = restored.tree.opt_state[0], restored.tree.opt_state[1][0]
    assert type(clip_state) is type(original.opt_state[0])
    assert isinstance(adam_state, optax.ScaleByAdamState) and int(adam_state.count) == 2
    assert jnp.issubdtype(restored.tree.key.dtype, jax.dtypes.prng_key)
    # The restored key draws what the saved one draws.
    np.testing.assert_array_equal(jax.random.normal(restored.tree.key, (3,)), jax.random.normal(original.key, (3,)))


def test_retention_is_bounded(tmp_path):
    s = CheckpointStore(tmp_path / "ckpt", max_to_keep=2)
    for step in (1, 2, 3, 4):
        s.save(step, _state(step))
    assert s.steps() == [3, 4]
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir() if p.name.isdigit()) == ["3", "4"]
    s.close()


def _data_files(step_dir: pathlib.Path) -> list[pathlib.Path]:
    files = [p for p in step_dir.rglob("*") if p.is_file() and p.parent.name == "d"]
    assert files, f"no array data files under {step_dir}"
    return sorted(files, key=lambda p: -p.stat().st_size)


def _truncate(step_dir):
    f = _data_files(step_dir)[0]
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def _delete_data(step_dir):
    _data_files(step_dir)[0].unlink()


def _flip_byte(step_dir):
    f = _data_files(step_dir)[0]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))


def _drop_record(step_dir):
    (step_dir / checkpoint.INTEGRITY_FILE).unlink()


def _garble_record(step_dir):
    (step_dir / checkpoint.INTEGRITY_FILE).write_text('{"files": ')


def _delete_metadata(step_dir):
    next(p for p in step_dir.rglob("_METADATA")).unlink()


DAMAGE = [
    ("truncated_data", _truncate, "truncated"),
    ("deleted_data", _delete_data, "missing"),
    ("flipped_byte", _flip_byte, "checksum"),
    ("no_integrity_record", _drop_record, "did not finish"),
    ("garbled_integrity_record", _garble_record, "unreadable"),
    ("deleted_metadata", _delete_metadata, "missing"),
]


@pytest.mark.parametrize("damage, expected", [(d, e) for _, d, e in DAMAGE], ids=[n for n, _, _ in DAMAGE])
def test_damaged_latest_is_reported_and_skipped(store, damage, expected):
    good, bad = _state(1), _state(2)
    store.save(1, good)
    store.save(2, bad)
    damage(store.step_dir(2))
    with pytest.warns(CheckpointWarning) as caught:
        restored = store.restore_newest(_state(0))
    message = " ".join(str(w.message) for w in caught)
    assert str(store.step_dir(2)) in message and expected in message
    assert restored.step == 1
    _assert_identical(restored.tree, good)
    with pytest.raises(ValueError, match="damaged or incomplete"):
        store.restore(2, _state(0))


def test_nothing_intact_restores_none(store):
    store.save(1, _state(1))
    _truncate(store.step_dir(1))
    with pytest.warns(CheckpointWarning, match=str(store.step_dir(1))):
        assert store.restore_newest(_state(0)) is None


def test_saving_over_a_damaged_step_replaces_it(store):
    store.save(1, _state(1))
    _drop_record(store.step_dir(1))
    with pytest.warns(CheckpointWarning, match="replacing a damaged checkpoint"):
        store.save(1, _state(3))
    assert checkpoint.verify(store.step_dir(1))[0] is None
    _assert_identical(store.restore(1, _state(0)).tree, _state(3))


def test_run_checkpoints_layout(tmp_path):
    assert not checkpoint.has_checkpoints(tmp_path)
    with checkpoint.RunCheckpoints(tmp_path, max_to_keep=2) as ckpts:
        ckpts.latest.save(5, _state(5))
        ckpts.best.save(5, _state(5), {"score": 0.25})
        ckpts.best.save(7, _state(7), {"score": 0.5})
        assert ckpts.best.steps() == [7]  # one best kept
    assert checkpoint.has_checkpoints(tmp_path)
    assert (tmp_path / checkpoint.LATEST_DIR / "5" / checkpoint.INTEGRITY_FILE).is_file()
    assert checkpoint.verify(tmp_path / checkpoint.BEST_DIR / "7") == (None, {"score": 0.5})
