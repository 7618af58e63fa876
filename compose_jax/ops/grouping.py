"""Neighbour search and grouping: ball query, exact kNN, gathers, 3-NN interpolation."""

import jax
import jax.numpy as jnp
from jax import lax

from compose_jax.ops._types import Neighbors
from compose_jax.ops._validate import (
    check_array,
    check_mask,
    check_points,
    check_positive_int,
    pairwise_sq_dists,
    safe_sqrt,
)


def gather_points(values: jax.Array, idx: jax.Array) -> jax.Array:
    """Per-example gather along the point axis.

    Args:
      values: (B, N, C) any dtype, per-point values (e.g. xyz with C=3, or features).
      idx: (B, ...) int, indices in [0, N) (negative indices are not allowed: no -1 sentinels).

    Returns:
      (B, ..., C) ``values[b, idx[b, ...]]``.
    """
    b, _, c = check_array("values", values, (None, None, None))
    if jnp.ndim(idx) < 1 or jnp.shape(idx)[0] != b:
        raise ValueError(f"idx must have shape (B={b}, ...), got shape {jnp.shape(idx)}")
    if not jnp.issubdtype(jnp.result_type(idx), jnp.integer):
        raise ValueError(f"idx must be an integer array, got dtype {jnp.result_type(idx)}")
    flat = jnp.reshape(idx, (b, -1, 1))
    out = jnp.take_along_axis(values, flat, axis=1, mode="clip")
    return jnp.reshape(out, (*jnp.shape(idx), c))


def group_relative(points: jax.Array, centers: jax.Array, idx: jax.Array) -> jax.Array:
    """Neighbour coordinates relative to their centre, as PointNet++ grouping feeds its MLPs.

    Args:
      points: (B, N, 3) float, the searched cloud.
      centers: (B, M, 3) float, the centres.
      idx: (B, M, K) int, neighbour indices into ``points`` (e.g. ``Neighbors.idx``).

    Returns:
      (B, M, K, 3) ``points[idx] - centers[:, :, None]`` (not divided by the radius).
    """
    b, _, _ = check_points("points", points)
    _, m, _ = check_points("centers", centers, batch=b)
    check_array("idx", idx, (b, m, None))
    return gather_points(points, idx) - centers[:, :, None, :]


def _hit_words(points, centers, radius, mask):
    """(B, N, 3), (B, M, 3), radius, (B, N) bool -> (B, M, W) uint32 bit masks, W = ceil(N / 32).

    Bit i of word w is set when point 32 w + i is valid and ``d^2 < radius^2``, with ``d^2``
    computed exactly as (dx^2 + dy^2) + dz^2 of the coordinate differences (no matmul
    expansion, so membership matches a direct numpy reference bit for bit). XLA fuses the
    distance, the comparison and the packing into one pass that never materialises the (B, M, N)
    distances.
    """
    b, n, _ = points.shape
    w = -(-n // 32)
    pad = w * 32 - n
    p = jnp.pad(points, ((0, 0), (0, pad), (0, 0)))
    valid = jnp.pad(mask, ((0, 0), (0, pad)))
    diff = [p[:, None, :, i] - centers[:, :, None, i] for i in range(3)]
    d2 = diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]
    hit = (d2 < jnp.asarray(radius, d2.dtype) ** 2) & valid[:, None, :]
    bits = hit.reshape(*hit.shape[:2], w, 32).astype(jnp.uint32)
    return jnp.sum(bits << jnp.arange(32, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)


def _first_set_bits(words, k: int):
    """Positions of the first ``k`` set bits of each row of (B, M, W) uint32 words.

    Per-word popcounts and their running sum locate the word holding the j-th hit; a 5-step
    binary search on popcounts of that word's low bits finds the bit. Work is O(B M (W + k)).

    Returns:
      idx (B, M, k) int32 (garbage where invalid) and valid (B, M, k) bool (j < number of hits).
    """
    counts = lax.population_count(words).astype(jnp.int32)
    prefix = jnp.cumsum(counts, axis=-1)  # inclusive, (B, M, W)
    j = jnp.arange(k, dtype=jnp.int32)
    # word holding hit j (0-based): the number of words whose inclusive prefix is <= j
    word_idx = jnp.sum(prefix[..., None, :] <= j[:, None], axis=-1, dtype=jnp.int32)
    word_idx = jnp.minimum(word_idx, words.shape[-1] - 1)
    before = jnp.take_along_axis(prefix - counts, word_idx, axis=-1)
    word = jnp.take_along_axis(words, word_idx, axis=-1)
    rank = (j - before).astype(jnp.uint32)  # hit j is the rank-th set bit (0-based) of `word`
    pos = jnp.zeros_like(word)
    one = jnp.uint32(1)
    for step in (16, 8, 4, 2, 1):
        below = lax.population_count(word & ((one << (pos + step)) - one))
        pos = jnp.where(below <= rank, pos + step, pos)
    idx = word_idx * 32 + pos.astype(jnp.int32)
    return idx, j < prefix[..., -1:]


def ball_query(
    points: jax.Array,
    centers: jax.Array,
    *,
    radius: float,
    max_neighbors: int,
    mask: jax.Array | None = None,
) -> Neighbors:
    """The first ``max_neighbors`` points within ``radius`` of each centre, in index order.

    Matches the PointNet++ ``ball_query`` kernel: points with ``d^2 < radius^2`` are taken in index
    order (not nearest first); unfilled slots repeat the first hit; a centre with no hit gets index
    0 everywhere. Unlike the kernel, ``Neighbors.mask`` tells real hits from padding, so a centre
    with no neighbour has an all-False mask row.

    Args:
      points: (B, N, 3) float, the searched cloud.
      centers: (B, M, 3) float, the query centres.
      radius: float > 0 (a Python number or a traced scalar).
      max_neighbors: static int K >= 1.
      mask: optional (B, N) bool, True for real points of ``points``.

    Returns:
      Neighbors with idx (B, M, K) int32, dists (B, M, K) squared distances, mask (B, M, K) bool.
    """
    b, n, _ = check_points("points", points)
    check_points("centers", centers, batch=b)
    k = check_positive_int("max_neighbors", max_neighbors)
    if isinstance(radius, int | float) and not radius > 0:  # a traced radius is not checked
        raise ValueError(f"radius must be > 0, got {radius!r}")
    mask = check_mask("mask", mask, (b, n))
    # Membership as bit masks (32 points per uint32 word), then the first K set bits: 16x faster
    # on the project CPU than a running count + searchsorted over the (B, M, N) hit matrix.
    words = _hit_words(lax.stop_gradient(points), lax.stop_gradient(centers), radius, mask)
    idx, valid = _first_set_bits(words, k)
    first = jnp.where(valid[..., :1], idx[..., :1], 0)
    idx = jnp.where(valid, idx, first)
    dists = jnp.sum((gather_points(points, idx) - centers[:, :, None, :]) ** 2, axis=-1)
    return Neighbors(idx=idx, dists=dists, mask=valid)


# knn_points takes k argmin passes instead of lax.top_k up to this k: at B=24 the 3-NN of 1024
# points among 512 measured 1.2-2x faster and the 1-NN of 1024 among 1024 3-4x faster (top_k is
# a sort-like custom call on CPU), while top_k stays faster for the 16/32-NN of 64 among 1024.
_PASSES_MAX_K = 4


def _knn_by_min_passes(queries, points, k, mask):
    """(B, M, 3), (B, N, 3), static k, (B, N) bool -> (B, M, k) int32 indices in ascending
    (squared distance, index) order: k argmin passes over a distance computation that XLA fuses
    into each reduction (the (B, M, N) matrix is never stored), each pass excluding the earlier
    picks. ``argmin`` returns the first minimal index, so ties go to the lower index as with
    ``lax.top_k``. Slots past the number of valid points hold arbitrary indices (the caller
    replaces them)."""
    n = points.shape[1]
    iota = lax.broadcasted_iota(jnp.int32, (1, 1, n), 2)
    inf = jnp.asarray(jnp.inf, jnp.result_type(queries, points))
    picks = []
    q = [queries[:, :, None, c] for c in range(3)]
    p = [points[:, None, :, c] for c in range(3)]
    for _ in range(k):
        # coordinate-wise (structure of arrays) so that XLA fuses it into the argmin
        diff = [qc - pc for qc, pc in zip(q, p)]
        d2 = (diff[0] * diff[0] + diff[1] * diff[1]) + diff[2] * diff[2]
        d2 = jnp.where(mask[:, None, :], d2, inf)
        for prev in picks:
            d2 = jnp.where(iota == prev, inf, d2)
        picks.append(jnp.argmin(d2, axis=-1, keepdims=True).astype(jnp.int32))
    return jnp.concatenate(picks, axis=-1)


def knn_points(
    queries: jax.Array, points: jax.Array, *, k: int, mask: jax.Array | None = None
) -> Neighbors:
    """Exact k nearest neighbours, ascending squared distance (ties: lower index first).

    Args:
      queries: (B, M, 3) float, query points.
      points: (B, N, 3) float, the searched cloud.
      k: static int K >= 1, at most N.
      mask: optional (B, N) bool, True for real points of ``points``.

    Returns:
      Neighbors with idx (B, M, K) int32, dists (B, M, K) float squared distances and mask
      (B, M, K) bool. If a cloud has fewer than K valid points, the missing slots repeat the
      nearest neighbour with mask False (all slots index 0 and mask False if none is valid).
    """
    b, m, _ = check_points("queries", queries)
    _, n, _ = check_points("points", points, batch=b)
    k = check_positive_int("k", k, maximum=n)
    mask = check_mask("mask", mask, (b, n))
    if k <= _PASSES_MAX_K:
        idx = _knn_by_min_passes(queries, points, k, mask)
    else:
        d2 = pairwise_sq_dists(queries, points)
        neg = jnp.where(mask[:, None, :], -d2, -jnp.inf)
        # lax.top_k beat a stable sort (20x) and k rounds of argmin (4x) at B=24, N=1024, M=64,
        # K=16/32 on the project CPU, and returns the lower index first among ties. The barrier
        # keeps XLA from fusing the post-processing below into it, which rewrote the TopK into a
        # full sort and made the op ~15x slower on CPU.
        _, idx = lax.optimization_barrier(lax.top_k(neg, k))
    n_valid = jnp.sum(mask, axis=1)[:, None, None]
    valid = jnp.broadcast_to(jnp.arange(k)[None, None, :] < n_valid, (b, m, k))
    idx = jnp.where(valid, idx, jnp.where(valid[..., :1], idx[..., :1], 0)).astype(jnp.int32)
    diff = queries[:, :, None, :] - gather_points(points, idx)
    dists = jnp.sum(diff * diff, axis=-1)  # the same difference form as pairwise_sq_dists
    return Neighbors(idx=idx, dists=dists, mask=valid)


def three_nn_weights(
    unknown: jax.Array, known: jax.Array, *, known_mask: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Indices and inverse-distance weights of the (up to) 3 nearest known points.

    ``three_nn_interpolate(u, k, f) == sum_j w[..., j, None] * f[b, idx[..., j]]``; apart, the
    weights let a caller interpolate any linear function of the features (PointNet++ FP levels
    interpolate the product with their first layer, which is narrower).

    Args:
      unknown: (B, N, 3) float, where to interpolate.
      known: (B, M, 3) float, points carrying features.
      known_mask: optional (B, M) bool, True for real known points.

    Returns:
      idx (B, N, J) int32 and w (B, N, J) float with J = min(3, M); the weights of each row sum
      to 1 over its valid neighbours (all 0 when there is none).
    """
    b, _, _ = check_points("unknown", unknown)
    _, m, _ = check_points("known", known, batch=b)
    known_mask = check_mask("known_mask", known_mask, (b, m))
    nb = knn_points(unknown, known, k=min(3, m), mask=known_mask)
    dist = safe_sqrt(nb.dists)
    w = jnp.where(nb.mask, 1.0 / (dist + 1e-8), 0.0)
    w = w / jnp.maximum(jnp.sum(w, axis=-1, keepdims=True), jnp.finfo(w.dtype).tiny)
    return nb.idx, w


def interpolate_with(values: jax.Array, idx: jax.Array, w: jax.Array) -> jax.Array:
    """sum_j w[..., j] * values[b, idx[..., j]]: (B, M, C), (B, N, J) int, (B, N, J) -> (B, N, C).

    Written as J weighted row gathers added up, which XLA fuses into one pass without building
    the (B, N, J, C) gathered tensor.
    """
    out = w[..., 0, None] * gather_points(values, idx[..., 0])
    for j in range(1, idx.shape[-1]):
        out = out + w[..., j, None] * gather_points(values, idx[..., j])
    return out


def three_nn_interpolate(
    unknown: jax.Array,
    known: jax.Array,
    known_features: jax.Array,
    *,
    known_mask: jax.Array | None = None,
) -> jax.Array:
    """Inverse-distance interpolation from the 3 nearest known points (PointNet++ FP layers).

    Weights are ``w_i = 1 / (d_i + 1e-8)`` normalised over the (up to) 3 nearest valid known
    points, with ``d_i`` the Euclidean distance (docs/architecture.md §2). Gradients flow to the
    features and to both point sets; the distance uses a square root with a zero derivative at
    coincident points, so they stay finite there.

    Args:
      unknown: (B, N, 3) float, where to interpolate.
      known: (B, M, 3) float, points carrying features.
      known_features: (B, M, C) float, features of ``known``.
      known_mask: optional (B, M) bool, True for real known points. With fewer than 3 valid
        points, only the valid ones are used; with none the result is 0.

    Returns:
      (B, N, C) interpolated features.
    """
    b, _, _ = check_points("unknown", unknown)
    _, m, _ = check_points("known", known, batch=b)
    check_array("known_features", known_features, (b, m, None), floating=True)
    idx, w = three_nn_weights(unknown, known, known_mask=known_mask)
    return interpolate_with(known_features, idx, w)
