"""FPS, ball query, kNN, gathers and 3-NN interpolation against the numpy references."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import ops_reference as ref
import pytest
from jax.test_util import check_grads

from compose_jax import ops

B, N, M = 3, 40, 8


def _cloud(seed, b=B, n=N):
    return np.random.default_rng(seed).normal(size=(b, n, 3)).astype(np.float32)


def _mask(seed, b=B, n=N, keep=0.6):
    return np.random.default_rng(seed).random((b, n)) < keep


fps = jax.jit(
    ops.sample_farthest_points, static_argnums=1, static_argnames=("start_index", "skip_small_norm")
)
ball = jax.jit(ops.ball_query, static_argnames=("radius", "max_neighbors"))
knn = jax.jit(ops.knn_points, static_argnames=("k",))


# --- farthest point sampling -------------------------------------------------------------


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("start", [0, 5])
def test_fps_matches_reference(masked, start):
    pts = _cloud(0)
    mask = _mask(1) if masked else None
    idx, sampled = fps(pts, M, mask=mask, start_index=start)
    for b in range(B):
        want = ref.fps(pts[b], M, None if mask is None else mask[b], start)
        np.testing.assert_array_equal(idx[b], want)
    np.testing.assert_array_equal(sampled, np.take_along_axis(pts, np.asarray(idx)[..., None], 1))
    if masked:
        assert np.take_along_axis(mask, np.asarray(idx), 1).all()


def test_fps_fewer_valid_points_than_samples():
    pts = _cloud(2)
    mask = np.zeros((B, N), bool)
    mask[0, [3, 9, 17]] = True  # 3 valid < M
    mask[1, :] = True
    # mask[2] all False: no valid point
    idx = np.asarray(fps(pts, M, mask=mask)[0])
    assert sorted(idx[0, :3]) == [3, 9, 17] and idx[0, 0] == 3
    np.testing.assert_array_equal(idx[0, 3:], 3)  # later slots repeat sample 0
    assert len(set(idx[1])) == M
    np.testing.assert_array_equal(idx[2], 0)  # start_index everywhere
    # More samples than points: all N distinct first, then sample 0 repeated.
    idx_all = np.asarray(fps(pts[:1, :5], 7)[0][0])
    assert sorted(idx_all[:5]) == list(range(5)) and list(idx_all[5:]) == [0, 0]


def test_fps_skips_non_finite_points():
    # Regression: one NaN point made every later sample index 0 (NaN distances won the argmax).
    pts = _cloud(12)
    pts[0, 5] = np.nan
    pts[1, [0, 7]] = [np.inf, 0.0, 0.0]  # the start point itself is not finite
    idx = np.asarray(fps(pts, M)[0])
    assert 5 not in idx[0] and len(set(idx[0])) == M
    assert 0 not in idx[1] and 7 not in idx[1] and idx[1, 0] == 1  # lowest finite point first
    keep = np.ones((B, N), bool)
    keep[0, 5] = keep[1, [0, 7]] = False
    for b in range(2):
        np.testing.assert_array_equal(idx[b], np.asarray(fps(pts, M, mask=keep)[0][b]))


def test_fps_duplicates_and_small_norm_skip():
    pts = _cloud(3)
    pts[:, 1::2] = pts[:, 0::2]  # every point twice
    idx = np.asarray(fps(pts, M)[0])
    for b in range(B):
        np.testing.assert_array_equal(idx[b], ref.fps(pts[b], M))
        assert len(set(idx[b])) == M
    pts = _cloud(4)
    pts[:, :10] *= 1e-3  # ten points inside the kernel's |p|^2 <= 1e-3 ball
    idx = np.asarray(fps(pts, M, skip_small_norm=True)[0])
    assert idx[:, 0].tolist() == [0] * B  # the kernel always starts at 0
    assert (idx[:, 1:] >= 10).all()
    for b in range(B):
        np.testing.assert_array_equal(idx[b], ref.fps(pts[b], M, skip_small_norm=True))


def test_fps_ties_on_integer_grid():
    # Integer coordinates: squared distances are exact in float32, so argmax ties are real ties
    # and must resolve to the lowest index, as in the reference.
    g = np.random.default_rng(22).integers(-2, 3, size=(B, N, 3)).astype(np.float32)
    idx = np.asarray(fps(g, M)[0])
    for b in range(B):
        np.testing.assert_array_equal(idx[b], ref.fps(g[b], M))


# --- ball query ----------------------------------------------------------------------------


@pytest.mark.parametrize("masked", [False, True])
def test_ball_query_matches_reference(masked):
    pts, centers = _cloud(5), _cloud(6, n=M) * 0.5
    centers[0, 0] = 100.0  # a centre with no neighbour
    mask = _mask(7) if masked else None
    nb = ball(pts, centers, radius=1.0, max_neighbors=6, mask=mask)
    for b in range(B):
        idx, valid = ref.ball_query(pts[b], centers[b], 1.0, 6, None if mask is None else mask[b])
        np.testing.assert_array_equal(nb.idx[b], idx)
        np.testing.assert_array_equal(nb.mask[b], valid)
        np.testing.assert_allclose(
            nb.dists[b],
            ref.sq_dists(centers[b], pts[b])[np.arange(M)[:, None], idx],
            rtol=1e-5,
            atol=1e-6,
        )
    assert not np.asarray(nb.mask[0, 0]).any() and (np.asarray(nb.idx[0, 0]) == 0).all()
    assert np.asarray(nb.mask).any(-1).sum() > B * M // 2  # most centres do have hits


def test_ball_query_duplicates_in_index_order():
    pts = np.zeros((1, 6, 3), np.float32)
    pts[0, 3:] = 5.0
    nb = ball(pts, np.zeros((1, 1, 3), np.float32), radius=1.0, max_neighbors=6)
    np.testing.assert_array_equal(nb.idx[0, 0], [0, 1, 2, 0, 0, 0])
    np.testing.assert_array_equal(nb.mask[0, 0], [True] * 3 + [False] * 3)


@pytest.mark.parametrize("masked", [False, True])
def test_ball_query_hits_spanning_several_bit_words(masked):
    # N = 100 is 4 words of 32 bits (the last one partial); a large radius gives up to 100 hits,
    # so the first K = 45 hits cross word boundaries, and K > 32 needs more than one word.
    pts = _cloud(8, n=100)
    centers = _cloud(9, n=5) * 0.3
    mask = _mask(10, n=100) if masked else None
    nb = ball(pts, centers, radius=1.8, max_neighbors=45, mask=mask)
    for b in range(B):
        idx, valid = ref.ball_query(pts[b], centers[b], 1.8, 45, None if mask is None else mask[b])
        np.testing.assert_array_equal(nb.idx[b], idx)
        np.testing.assert_array_equal(nb.mask[b], valid)
    assert np.asarray(nb.mask).sum(-1).max() > 32


def test_ball_query_membership_is_exact_at_the_sphere():
    # Regression: the earlier |a|^2 + |b|^2 - 2ab expansion counted points just outside the
    # radius as hits (2 of 12,288 centres of an SA1-sized level; this seed has one such centre).
    # Membership is now the exact float32 (dx^2 + dy^2) + dz^2 < r^2 of a direct reference.
    rng = np.random.default_rng(10)
    pts = (rng.normal(size=(1, 4096, 3)) * [0.02, 0.03, 0.02]).astype(np.float32)
    centers = (pts[:, ::8] + rng.normal(size=(1, 512, 3)) * 0.003).astype(np.float32)
    nb = ball(pts, centers, radius=0.01, max_neighbors=16)
    d = pts[0, None, :, :] - centers[0, :, None, :]
    d2 = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]
    hits = d2 < np.float32(0.01) ** 2
    first16 = [np.flatnonzero(h)[:16] for h in hits]
    for c, want in enumerate(first16):
        np.testing.assert_array_equal(np.asarray(nb.idx[0, c, : len(want)]), want)
        assert int(np.asarray(nb.mask[0, c]).sum()) == len(want)


def test_ball_query_n_equals_m_on_integer_grid():
    g = np.random.default_rng(23).integers(-2, 3, size=(B, N, 3)).astype(np.float32)
    nb = ball(g, g, radius=1.5, max_neighbors=6)  # centres == points: every centre hits itself
    for b in range(B):
        idx, valid = ref.ball_query(g[b], g[b], 1.5, 6)
        np.testing.assert_array_equal(nb.idx[b], idx)
        np.testing.assert_array_equal(nb.mask[b], valid)
    assert np.asarray(nb.mask[..., 0]).all()


# --- kNN -----------------------------------------------------------------------------------


@pytest.mark.parametrize("masked", [False, True])
def test_knn_matches_reference(masked):
    q, pts = _cloud(8, n=M), _cloud(9)
    mask = _mask(10) if masked else None
    nb = knn(q, pts, k=5, mask=mask)
    for b in range(B):
        idx, d, valid = ref.knn(q[b], pts[b], 5, None if mask is None else mask[b])
        np.testing.assert_array_equal(nb.idx[b], idx)
        np.testing.assert_allclose(nb.dists[b], d, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(nb.mask[b], valid)
    assert (np.diff(np.asarray(nb.dists), axis=-1) >= 0).all()


def test_knn_ties_duplicates_and_n_equals_m():
    # Integer grid coordinates: squared distances are exact in float32, so ties are real ties.
    g = np.random.default_rng(11).integers(-2, 3, size=(B, N, 3)).astype(np.float32)
    nb = knn(g, g, k=5)  # queries == points, N == M, many duplicates
    for b in range(B):
        idx, d, _ = ref.knn(g[b], g[b], 5)
        np.testing.assert_array_equal(nb.idx[b], idx)
        np.testing.assert_array_equal(nb.dists[b], d)
    np.testing.assert_array_equal(nb.dists[..., 0], 0.0)


def test_knn_fewer_valid_than_k():
    pts = _cloud(12)
    mask = np.zeros((B, N), bool)
    mask[0, [4, 20]] = True
    nb = knn(_cloud(13, n=M), pts, k=5, mask=mask)
    np.testing.assert_array_equal(nb.mask[0], np.broadcast_to([1, 1, 0, 0, 0], (M, 5)).astype(bool))
    assert set(np.asarray(nb.idx[0]).ravel()) <= {4, 20}
    np.testing.assert_array_equal(nb.idx[0, :, 2:], np.asarray(nb.idx[0, :, :1]).repeat(3, 1))
    assert not np.asarray(nb.mask[1]).any() and (np.asarray(nb.idx[1]) == 0).all()


# --- gathers and interpolation ---------------------------------------------------------------


def test_gather_and_group_relative():
    pts = _cloud(14)
    idx = np.random.default_rng(15).integers(0, N, size=(B, M, 4))
    got = ops.gather_points(pts, idx)
    np.testing.assert_array_equal(got, pts[np.arange(B)[:, None, None], idx])
    centers = pts[:, :M]
    np.testing.assert_allclose(ops.group_relative(pts, centers, idx), got - centers[:, :, None])


interp = jax.jit(ops.three_nn_interpolate)


@pytest.mark.parametrize("masked", [False, True])
def test_three_nn_interpolate_matches_reference(masked):
    unknown, known = _cloud(16), _cloud(17, n=M)
    unknown[:, 0] = known[:, 2]  # a coincident point: weight ~1e8, finite
    feats = np.random.default_rng(18).normal(size=(B, M, 5)).astype(np.float32)
    mask = _mask(19, n=M) if masked else None
    if masked:
        mask[0] = False
        mask[0, 1] = True  # one valid known point: output is its feature
        mask[1] = False  # none valid: output 0
    got = np.asarray(interp(unknown, known, feats, known_mask=mask))
    for b in range(B):
        want = ref.three_nn_interpolate(
            unknown[b], known[b], feats[b], None if mask is None else mask[b]
        )
        np.testing.assert_allclose(got[b], want, rtol=1e-4, atol=1e-5)
    if masked:
        np.testing.assert_allclose(got[0], np.broadcast_to(feats[0, 1], (N, 5)), rtol=1e-6)
        np.testing.assert_array_equal(got[1], 0.0)
    grads = jax.grad(lambda u, k, f: interp(u, k, f).sum(), argnums=(0, 1, 2))(
        unknown, known, feats
    )
    assert all(np.isfinite(g).all() for g in grads)


def test_three_nn_interpolate_check_grads_float64():
    with jax.enable_x64(True):
        rng = np.random.default_rng(20)
        u, k, f = rng.normal(size=(2, 6, 3)), rng.normal(size=(2, 5, 3)), rng.normal(size=(2, 5, 2))
        fn = functools.partial(
            ops.three_nn_interpolate, known_mask=jnp.asarray(rng.random((2, 5)) < 0.8)
        )
        check_grads(
            jax.jit(fn), (u, k, f), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5, rtol=1e-5
        )


# --- errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda p: ops.sample_farthest_points(p[0], 4), "points must have shape"),
        (lambda p: ops.sample_farthest_points(p, 0), "num_samples"),
        (lambda p: ops.sample_farthest_points(p, 4, start_index=N), "start_index"),
        (lambda p: ops.sample_farthest_points(p[:, :0], 4), r"at least one point.*\(3, 0, 3\)"),
        (
            lambda p: ops.sample_farthest_points(p, 4, mask=np.ones((B, N))),
            "mask must be a boolean",
        ),
        (
            lambda p: ops.sample_farthest_points(p, 4, mask=np.ones((B, 3), bool)),
            "mask must have shape",
        ),
        (
            lambda p: ops.ball_query(p, p[:2], radius=1.0, max_neighbors=4),
            "centers must have shape",
        ),
        (lambda p: ops.ball_query(p, p, radius=0.0, max_neighbors=4), "radius"),
        (lambda p: ops.ball_query(p, p, radius=1.0, max_neighbors=0), "max_neighbors"),
        (lambda p: ops.knn_points(p, p, k=N + 1), "k must be at most"),
        (lambda p: ops.knn_points(p[..., :2], p, k=2), "queries must have shape"),
        (lambda p: ops.knn_points(p, p.astype(np.int32), k=2), "points must be a floating"),
        (lambda p: ops.gather_points(p, np.zeros((B + 1, 2), np.int32)), "idx must have shape"),
        (lambda p: ops.gather_points(p, np.zeros((B, 2))), "idx must be an integer"),
        (lambda p: ops.three_nn_interpolate(p, p, p[:, :5]), "known_features must have shape"),
    ],
)
def test_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call(_cloud(21))


def test_fps_one_nan_point_and_all_non_finite_clouds():
    # Regression (issue 12): "one NaN point makes FPS return index 0 in every slot". Non-finite
    # points are excluded like masked ones; this pins it for a single NaN, with the kernel's
    # small-norm skip, and for a cloud with no finite point at all (start_index everywhere).
    pts = _cloud(13)
    pts[0, 3, 1] = np.nan
    keep = np.ones((B, N), bool)
    keep[0, 3] = False
    for skip in (False, True):
        idx = np.asarray(fps(pts, M, skip_small_norm=skip)[0])
        assert len(set(idx[0])) == M and 3 not in idx[0]
        np.testing.assert_array_equal(
            idx, np.asarray(fps(pts, M, mask=keep, skip_small_norm=skip)[0])
        )
    pts[2] = np.nan
    idx, sampled = fps(pts, M, start_index=4)
    assert (np.asarray(idx[2]) == 4).all() and np.isnan(np.asarray(sampled[2])).all()


def test_fps_on_an_empty_cloud_says_so():
    with pytest.raises(ValueError, match=r"points must hold at least one point per cloud"):
        ops.sample_farthest_points(np.zeros((2, 0, 3), np.float32), 4)
