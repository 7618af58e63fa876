"""Index reductions written as two plain reductions, which XLA's CPU backend runs several times
faster than its variadic (value, index) reduction: ``jnp.argmin`` over a fused distance
computation was 3.5x slower than ``min`` followed by ``min`` of the indices attaining it
(docs/performance.md, third round)."""

import jax
import jax.numpy as jnp
from jax import lax


def first_argmin(x: jax.Array, axis: int = -1, *, keepdims: bool = False) -> jax.Array:
    """int32 index of the first minimum of ``x`` along ``axis`` (``jnp.argmin``'s tie rule).

    Computed as ``min(x)`` and then the smallest index where ``x == min(x)``; both reductions
    take ``x`` as an expression XLA fuses, so a distance block that feeds it is never stored.
    Where the minimum is NaN (no entry equals it) the last index is returned (``jnp.argmin``
    would return the first NaN's); every caller here feeds finite or +inf values.
    """
    axis = axis % x.ndim
    n = x.shape[axis]
    low = jnp.min(x, axis=axis, keepdims=True)
    iota = lax.broadcasted_iota(jnp.int32, x.shape, axis)
    idx = jnp.min(jnp.where(x == low, iota, n - 1), axis=axis, keepdims=keepdims)
    return idx.astype(jnp.int32)
