"""Tests for egp_jax.planning.masking against plain numpy, including all-masked slices and NaN padding."""
from __future__ import annotations

import invariants
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egp_jax.planning.masking import LARGE_NEGATIVE, masked_log_softmax, masked_mean, masked_softmax


def numpy_softmax(x, mask, axis):
    x = np.where(mask, x, -np.inf)
    peak = np.max(x, axis=axis, keepdims=True)
    peak = np.where(np.isfinite(peak), peak, 0.0)
    e = np.where(mask, np.exp(x - peak), 0.0)
    total = e.sum(axis=axis, keepdims=True)
    return np.where(total > 0, e / np.where(total > 0, total, 1.0), 0.0)


CASES = [
    # logits, mask, axis
    ([[1.0, 2.0, 3.0], [0.5, -1.0, 4.0]], [[True, True, False], [True, True, True]], -1),
    ([[1.0, 2.0, 3.0], [0.5, -1.0, 4.0]], [[False, False, False], [True, False, True]], -1),
    ([[1.0, 2.0, 3.0], [0.5, -1.0, 4.0]], [[True, False, False], [True, False, True]], 0),
    ([[80.0, -80.0], [1e4, 1e4 - 1.0]], [[True, True], [True, True]], -1),  # needs the shift
    ([[0.0, 0.0]], [[False, False]], -1),  # everything masked
]


@pytest.mark.parametrize("logits, mask, axis", CASES)
def test_masked_softmax_matches_numpy(logits, mask, axis):
    logits, mask = np.asarray(logits, np.float32), np.asarray(mask)
    got = np.asarray(masked_softmax(jnp.asarray(logits), jnp.asarray(mask), axis=axis))
    np.testing.assert_allclose(got, numpy_softmax(logits, mask, axis), rtol=1e-6, atol=1e-7)
    assert np.all(got[~mask] == 0.0)
    sums = got.sum(axis=axis)
    np.testing.assert_allclose(sums, np.where(mask.any(axis=axis), 1.0, 0.0), rtol=1e-6)


@pytest.mark.parametrize("logits, mask, axis", CASES)
def test_masked_log_softmax_is_log_of_softmax(logits, mask, axis):
    logits, mask = np.asarray(logits, np.float32), np.asarray(mask)
    got = np.asarray(masked_log_softmax(jnp.asarray(logits), jnp.asarray(mask), axis=axis))
    want = numpy_softmax(logits, mask, axis)
    np.testing.assert_allclose(np.exp(got[mask]), want[mask], rtol=1e-5)
    assert np.all(got[~mask] == LARGE_NEGATIVE)


@pytest.mark.parametrize("poison", [np.nan, np.inf, -np.inf, 1e30])
def test_masked_entries_never_poison_values_or_gradients(poison):
    logits = jnp.asarray([[1.0, poison, 2.0], [poison, poison, poison]], jnp.float32)
    mask = jnp.asarray([[True, False, True], [False, False, False]])
    target = jnp.asarray([[0.3, 0.0, 0.7], [0.0, 0.0, 0.0]])
    clean = jnp.where(mask, logits, 0.0)

    def losses(x):
        return (
            -jnp.sum(target * masked_log_softmax(x, mask)),
            jnp.sum(masked_softmax(x, mask) * jnp.arange(3.0)[None, :]),
            masked_mean(x, mask),
        )

    for k in range(3):
        value_and_grad = jax.jit(jax.value_and_grad(lambda x: losses(x)[k]))
        value, grad = value_and_grad(logits)
        clean_value, clean_grad = value_and_grad(clean)
        invariants.assert_finite((value, grad))
        np.testing.assert_allclose(value, clean_value, rtol=1e-6)
        np.testing.assert_allclose(grad, clean_grad, rtol=1e-6, atol=1e-7)
        assert np.all(np.asarray(grad)[~np.asarray(mask)] == 0.0)


def test_all_masked_gradients_are_zero():
    x = jnp.asarray([3.0, -2.0, 7.0])
    mask = jnp.zeros(3, bool)
    for fn in (masked_softmax, masked_log_softmax):
        value, grad = jax.jit(jax.value_and_grad(lambda x: jnp.sum(fn(x, mask) * jnp.arange(1.0, 4.0))))(x)
        invariants.assert_finite((value, grad))
        np.testing.assert_array_equal(grad, 0.0)
    np.testing.assert_array_equal(masked_softmax(x, mask), 0.0)


@pytest.mark.parametrize(
    "values, mask, axis, expected",
    [
        ([[1.0, 2.0], [3.0, 5.0]], [[True, False], [True, True]], None, 3.0),
        ([[1.0, 2.0], [3.0, 5.0]], [[True, False], [True, True]], 1, [1.0, 4.0]),
        ([[1.0, 2.0], [3.0, 5.0]], [[False, False], [True, False]], 0, [3.0, 0.0]),  # empty column: 0
        ([[1.0, 2.0]], [[False, False]], None, 0.0),
    ],
)
def test_masked_mean(values, mask, axis, expected):
    got = masked_mean(jnp.asarray(values), jnp.asarray(mask), axis=axis)
    np.testing.assert_allclose(got, expected)


def test_broadcast_mask_and_jit_traces_once():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(4, 5)), jnp.float32)
    row_mask = jnp.asarray([True, False, True, True])[:, None]
    outs = invariants.assert_traces_once(
        lambda x, m: masked_softmax(x, m, axis=0), [(x, row_mask), (x * 2.0, ~row_mask)]
    )
    np.testing.assert_allclose(np.asarray(outs[0]).sum(axis=0), 1.0, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(outs[0])[1], 0.0)
