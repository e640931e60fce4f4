"""Masked reductions that stay defined, and differentiable, when every entry is masked.

JAX evaluates both branches of `jnp.where`, and the gradient of the branch that was not taken is
multiplied by zero: `0 * inf` and `0 * nan` are `nan`. Every helper here therefore replaces masked
entries with a harmless value *before* `exp`, `log` or a division (the double-`where` pattern), so
values and gradients are finite whatever the masked entries hold (including `inf` and `nan`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["LARGE_NEGATIVE", "masked_log_softmax", "masked_mean", "masked_softmax"]

# Finite stand-in for "log 0": far below any real logit, yet `LARGE_NEGATIVE - LARGE_NEGATIVE`
# and `exp(LARGE_NEGATIVE)` stay finite in float32 (and bfloat16).
LARGE_NEGATIVE = -1.0e9


def _broadcast_mask(mask: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    return jnp.broadcast_to(jnp.asarray(mask, bool), shape)


def masked_softmax(logits: jax.Array, mask: jax.Array, axis: int = -1) -> jax.Array:
    """Softmax over the entries where `mask` is True; exactly 0 elsewhere.

    Args:
      logits: [..., n, ...] any float values on unmasked entries (masked ones are ignored, even
        if `inf` or `nan`).
      mask: broadcastable to `logits` (broadcast explicitly: add the size-1 axes yourself).
      axis: the axis normalised over.

    Returns:
      [same as logits] probabilities summing to 1 along `axis` where any entry is unmasked;
      all zeros along `axis` where every entry is masked. Gradients are finite in both cases.
    """
    mask = _broadcast_mask(mask, logits.shape)
    safe = jnp.where(mask, logits, 0.0)
    # The shift only serves numerical range; stop_gradient keeps the all-masked case clean.
    shift = jnp.max(jnp.where(mask, safe, -jnp.inf), axis=axis, keepdims=True)
    shift = jax.lax.stop_gradient(jnp.where(jnp.isfinite(shift), shift, 0.0))
    exponent = jnp.where(mask, safe - shift, 0.0)
    unnormalised = jnp.where(mask, jnp.exp(exponent), 0.0)
    total = jnp.sum(unnormalised, axis=axis, keepdims=True)
    return unnormalised / jnp.where(total > 0.0, total, 1.0)


def masked_log_softmax(
    logits: jax.Array, mask: jax.Array, axis: int = -1, fill_value: float = LARGE_NEGATIVE
) -> jax.Array:
    """Log-softmax over the entries where `mask` is True; `fill_value` elsewhere.

    With the default `fill_value`, `exp` of the result equals `masked_softmax` (to float
    precision), and a cross-entropy `-sum(target * result)` with zero targets on masked entries
    is finite.

    Args:
      logits: [..., n, ...] float.
      mask: broadcastable to `logits`.
      axis: the axis normalised over.
      fill_value: the value on masked entries (also every entry of an all-masked slice).

    Returns:
      [same as logits] log-probabilities; finite values and gradients.
    """
    mask = _broadcast_mask(mask, logits.shape)
    safe = jnp.where(mask, logits, 0.0)
    shift = jnp.max(jnp.where(mask, safe, -jnp.inf), axis=axis, keepdims=True)
    shift = jax.lax.stop_gradient(jnp.where(jnp.isfinite(shift), shift, 0.0))
    shifted = jnp.where(mask, safe - shift, 0.0)
    total = jnp.sum(jnp.where(mask, jnp.exp(shifted), 0.0), axis=axis, keepdims=True)
    log_total = jnp.log(jnp.where(total > 0.0, total, 1.0))
    return jnp.where(mask, shifted - log_total, fill_value)


def masked_mean(
    values: jax.Array, mask: jax.Array, axis: int | tuple[int, ...] | None = None, keepdims: bool = False
) -> jax.Array:
    """Mean of `values` over the entries where `mask` is True, divided by the mask's count.

    Args:
      values: [...] float.
      mask: broadcastable to `values`.
      axis: axes reduced (all by default).
      keepdims: keep the reduced axes with size 1.

    Returns:
      The masked mean; 0 where the mask selects nothing along `axis`. Finite gradients.
    """
    mask = _broadcast_mask(mask, values.shape)
    total = jnp.sum(jnp.where(mask, values, 0.0), axis=axis, keepdims=keepdims)
    count = jnp.sum(mask, axis=axis, keepdims=keepdims).astype(total.dtype)
    return total / jnp.where(count > 0, count, 1.0)
