"""Chamfer distance, dense or blockwise, with memory bounded in the forward and backward pass."""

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


def _nearest(a, b, b_mask, block: int):
    """(B, P, 3), (B, Q, 3), (B, Q) bool -> (B, P) int32 index of the nearest valid b per a.

    A ``lax.scan`` over blocks of ``block`` rows of ``a``; each block is one argmin over
    (B, block, Q) squared distances written coordinate-wise, (dx^2 + dy^2) + dz^2, which XLA
    fuses into the reduction, so the distances are never stored (ties: lowest index). Peak memory
    is O(B * block) beyond the inputs even when the fusion does not happen, O(B * block * Q).
    """
    bsz, p, _ = a.shape
    n_blocks = -(-p // block)
    ap = jnp.pad(a, ((0, 0), (0, n_blocks * block - p), (0, 0)))
    blocks = jnp.moveaxis(ap.reshape(bsz, n_blocks, block, 3), 1, 0)
    inf = jnp.asarray(jnp.inf, a.dtype)
    bc = [b[:, None, :, c] for c in range(3)]

    def one_block(_, ab):
        diff = [ab[:, :, None, c] - bc[c] for c in range(3)]
        d = (diff[0] * diff[0] + diff[1] * diff[1]) + diff[2] * diff[2]
        d = jnp.where(b_mask[:, None, :], d, inf)
        return None, jnp.argmin(d, axis=2).astype(jnp.int32)

    if n_blocks == 1:
        nn = one_block(None, blocks[0])[1][None]
    else:
        _, nn = lax.scan(one_block, None, blocks)
    return jnp.moveaxis(nn, 0, 1).reshape(bsz, n_blocks * block)[:, :p]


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
    (``squared=False``, what the peers train with; docs/architecture.md §14.1).

    The nearest neighbours are found blockwise (``block_size`` x points against all of y at a
    time, exact coordinate differences fused into an argmin) and not differentiated; the distances are then recomputed exactly from the matched
    pairs, so the value and the gradient (the envelope theorem: d min = d of the argmin pair) cost
    O(N + M) memory beyond one block. B=1 with 65,536 points per side runs in well under 2 GB.

    Args:
      x: (B, N, 3) float, first clouds.
      y: (B, M, 3) float, second clouds.
      squared: static bool, squared (default) or plain Euclidean distances.
      x_mask: optional (B, N) bool, True for real points of x.
      y_mask: optional (B, M) bool, True for real points of y.
      block_size: static int, x points per block (the y -> x pass uses y blocks of as many
        pairs); ``N`` is the dense form. None picks the dense form when B*N*M <= 2**22 and
        otherwise the largest power of two keeping a block within 2**22 pairs.

    Returns:
      Chamfer(distance, x_to_y, y_to_x), each (B,). A direction whose source or target has no
      valid point contributes 0; this includes a side with no points at all (N = 0 or M = 0),
      which gives 0 for both directions (and a zero gradient).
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
    if n == 0 or m == 0:  # static: an empty side makes both directions 0 (nothing to search)
        zero = jnp.zeros((b,), dtype)
        return Chamfer(distance=zero, x_to_y=zero, y_to_x=zero)
    block = min(block, n)
    # The search compares exact coordinate differences (no |a|^2 + |b|^2 - 2ab expansion), so
    # it needs no re-centring; it is not differentiated (the distances are recomputed below).
    xs, ys = lax.stop_gradient(x), lax.stop_gradient(y)
    x_nn = _nearest(xs, ys, y_mask, block)
    # The y -> x pass uses blocks of y holding as many pairs as one x block.
    y_nn = _nearest(ys, xs, x_mask, m if block == n else max(1, min(m, block * m // n)))
    x_any, y_any = jnp.any(x_mask, axis=1), jnp.any(y_mask, axis=1)
    x_to_y = _directed(x, y, x_nn, x_mask, y_any, squared)
    y_to_x = _directed(y, x, y_nn, y_mask, x_any, squared)
    return Chamfer(distance=x_to_y + y_to_x, x_to_y=x_to_y, y_to_x=y_to_x)
