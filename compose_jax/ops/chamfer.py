"""Chamfer distance, dense or blockwise, with memory bounded in both passes."""

import jax
import jax.numpy as jnp
from jax import lax

from compose_jax.ops._types import Chamfer
from compose_jax.ops._validate import check_mask, check_points, check_positive_int, safe_sqrt

# Auto block size: at most this many (x, y) pairs per block, summed over the batch.
# 2**22 float32 entries is 16 MiB per distance block.
_AUTO_BLOCK_PAIRS = 2**22


def _auto_block(b: int, n: int, m: int) -> int:
    if b * n * m <= _AUTO_BLOCK_PAIRS:
        return n
    block = 1
    while block * 2 <= n and b * block * 2 * m <= _AUTO_BLOCK_PAIRS:
        block *= 2
    return block


def _nearest_indices(x, y, x_mask, y_mask, block: int):
    """Index of the nearest valid y for each x and of the nearest valid x for each y.

    Runs a ``lax.map`` over blocks of ``block`` x points; each block builds one (B, block, M)
    matrix by the |a|^2 + |b|^2 - 2ab expansion (a matmul), takes its row argmin and folds its
    column minimum into a running (B, M) minimum. Peak memory is O(B * block * M).
    """
    b, n, _ = x.shape
    m = y.shape[1]
    n_blocks = -(-n // block)
    pad = n_blocks * block - n
    big = jnp.asarray(jnp.inf, x.dtype)
    xp = jnp.pad(x, ((0, 0), (0, pad), (0, 0)))
    xm = jnp.pad(x_mask, ((0, 0), (0, pad)))
    y_sq = jnp.sum(y * y, axis=-1)  # (B, M)
    y_pen = jnp.where(y_mask, 0.0, big)  # invalid y is never nearest
    xs = (
        jnp.moveaxis(xp.reshape(b, n_blocks, block, 3), 1, 0),
        jnp.moveaxis(xm.reshape(b, n_blocks, block), 1, 0),
        jnp.arange(n_blocks, dtype=jnp.int32) * block,
    )

    def one_block(carry, blk):
        best, best_idx = carry
        xb, mb, offset = blk
        cross = jnp.einsum("bic,bjc->bij", xb, y, precision=lax.Precision.HIGHEST)
        d = jnp.sum(xb * xb, axis=-1)[:, :, None] + y_sq[:, None, :] - 2.0 * cross
        x_nn = jnp.argmin(d + y_pen[:, None, :], axis=2).astype(jnp.int32)
        d_col = jnp.where(mb[:, :, None], d, big)
        col_idx = jnp.argmin(d_col, axis=1).astype(jnp.int32)
        col_min = jnp.take_along_axis(d_col, col_idx[:, None, :], axis=1)[:, 0]
        better = col_min < best  # strict: earlier blocks win ties, like one global argmin
        best = jnp.where(better, col_min, best)
        best_idx = jnp.where(better, col_idx + offset, best_idx)
        return (best, best_idx), x_nn

    init = (jnp.full((b, m), big), jnp.zeros((b, m), jnp.int32))
    (_, y_nn), x_nn = lax.scan(one_block, init, xs)
    x_nn = jnp.moveaxis(x_nn, 0, 1).reshape(b, n_blocks * block)[:, :n]
    return x_nn, y_nn


def _directed(src, dst, nn_idx, src_mask, dst_any, squared: bool):
    """Mean over valid src of the distance to dst[nn_idx]; 0 where either side is empty."""
    nearest = jnp.take_along_axis(dst, nn_idx[..., None], axis=1)
    d = jnp.sum((src - nearest) ** 2, axis=-1)  # exact recompute: exact value and gradient
    if not squared:
        d = safe_sqrt(d)
    d = jnp.where(src_mask, d, 0.0)
    count = jnp.sum(src_mask, axis=1)
    mean = jnp.sum(d, axis=1) / jnp.maximum(count, 1).astype(d.dtype)
    return jnp.where(dst_any & (count > 0), mean, 0.0)


def chamfer_distance(
    x: jax.Array,
    y: jax.Array,
    *,
    squared: bool = True,
    x_mask: jax.Array | None = None,
    y_mask: jax.Array | None = None,
    block_size: int | None = None,
) -> Chamfer:
    """Per-example symmetric Chamfer distance, in both directions.

    ``x_to_y = mean_{valid x} min_{valid y} d(x, y)``, likewise ``y_to_x``, and
    ``distance = x_to_y + y_to_x`` (AG-Pose's 0.5/0.5 form is ``distance / 2``). ``d`` is the
    squared Euclidean distance (``squared=True``, the paper's equation) or the Euclidean distance
    (``squared=False``, what the peers train with; architecture.md §14.1).

    The nearest neighbours are found blockwise (``block_size`` x points against all of y at a
    time) and not differentiated; the distances are then recomputed exactly from the matched
    pairs, so the value and the gradient (the envelope theorem: d min = d of the argmin pair) cost
    O(N + M) memory beyond one block. B=1 with 65,536 points per side runs in well under 2 GB.

    Args:
      x: (B, N, 3) float, first clouds.
      y: (B, M, 3) float, second clouds.
      squared: static bool, squared (default) or plain Euclidean distances.
      x_mask: optional (B, N) bool, True for real points of x.
      y_mask: optional (B, M) bool, True for real points of y.
      block_size: static int, x points per block; None picks the dense form when B*N*M <= 2**22
        and otherwise the largest power of two keeping a block within 2**22 pairs.

    Returns:
      Chamfer(distance, x_to_y, y_to_x), each (B,). A direction whose source or target has no
      valid point contributes 0.
    """
    b, n, _ = check_points("x", x)
    _, m, _ = check_points("y", y, batch=b)
    x_mask = check_mask("x_mask", x_mask, (b, n))
    y_mask = check_mask("y_mask", y_mask, (b, m))
    dtype = jnp.result_type(x, y)
    x, y = x.astype(dtype), y.astype(dtype)
    block = (
        _auto_block(b, n, m) if block_size is None else check_positive_int("block_size", block_size)
    )
    block = min(block, n)
    x_nn, y_nn = _nearest_indices(lax.stop_gradient(x), lax.stop_gradient(y), x_mask, y_mask, block)
    x_any, y_any = jnp.any(x_mask, axis=1), jnp.any(y_mask, axis=1)
    x_to_y = _directed(x, y, x_nn, x_mask, y_any, squared)
    y_to_x = _directed(y, x, y_nn, y_mask, x_any, squared)
    return Chamfer(distance=x_to_y + y_to_x, x_to_y=x_to_y, y_to_x=y_to_x)
