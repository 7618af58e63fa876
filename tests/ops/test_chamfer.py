"""Chamfer distance: numpy reference, masks, blockwise == dense, gradients, memory bound."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import ops_reference as ref
import pytest
from jax.test_util import check_grads

from compose_jax import ops

B, N, M = 3, 30, 20

chamfer = jax.jit(ops.chamfer_distance, static_argnames=("squared", "block_size"))


def _clouds(seed, n=N, m=M):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(B, n, 3)).astype(np.float32), rng.normal(size=(B, m, 3)).astype(
        np.float32
    )


@pytest.mark.parametrize("squared", [True, False])
@pytest.mark.parametrize("masked", [False, True])
def test_matches_reference(squared, masked):
    x, y = _clouds(0)
    rng = np.random.default_rng(1)
    xm, ym = (rng.random((B, N)) < 0.7, rng.random((B, M)) < 0.7) if masked else (None, None)
    if masked:
        ym[2] = False  # an empty target: both directions of that example are 0
    got = chamfer(x, y, squared=squared, x_mask=xm, y_mask=ym)
    for b in range(B):
        want = ref.chamfer(
            x[b], y[b], squared, None if xm is None else xm[b], None if ym is None else ym[b]
        )
        np.testing.assert_allclose([got.x_to_y[b], got.y_to_x[b]], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.distance, got.x_to_y + got.y_to_x, rtol=1e-6)
    if masked:
        np.testing.assert_array_equal(got.distance[2], 0.0)
        assert (np.asarray(got.distance[:2]) > 0).all()


def test_identical_and_duplicate_clouds():
    x, _ = _clouds(2, n=M)
    y = np.concatenate([x, x], axis=1)  # every point twice, N != M
    got = chamfer(x, y)
    np.testing.assert_array_equal(got.distance, 0.0)
    got = chamfer(x, x, squared=False)  # N == M, identical
    np.testing.assert_array_equal(got.distance, 0.0)
    g = jax.grad(lambda a: ops.chamfer_distance(a, x, squared=False).distance.sum())(x)
    assert np.isfinite(g).all()  # sqrt at distance 0 has a 0, not infinite, derivative


def test_far_from_origin():
    # Clouds 100 units away: without re-centring, the matmul expansion's float32 rounding
    # (~|p|^2 * 1e-7 = 1e-3) picks wrong neighbours and the value drifts off the reference.
    x, y = _clouds(8)
    x, y = x * 0.05 + 100.0, y * 0.05 + 100.0
    got = chamfer(x, y)
    for b in range(B):
        want = ref.chamfer(x[b].astype(np.float64), y[b].astype(np.float64))
        np.testing.assert_allclose([got.x_to_y[b], got.y_to_x[b]], want, rtol=1e-4)


@pytest.mark.parametrize("block_size", [1, 7, N])
def test_blockwise_equals_dense(block_size):
    x, y = _clouds(3)
    xm = np.random.default_rng(4).random((B, N)) < 0.8
    dense = chamfer(x, y, x_mask=xm, block_size=N)
    blocked = chamfer(x, y, x_mask=xm, block_size=block_size)
    np.testing.assert_allclose(blocked.distance, dense.distance, rtol=1e-6)
    grad = jax.grad(
        lambda a, b, bs: ops.chamfer_distance(a, b, x_mask=xm, block_size=bs).distance.sum(),
        argnums=(0, 1),
    )
    for gd, gb in zip(grad(x, y, N), grad(x, y, block_size)):
        np.testing.assert_allclose(gb, gd, rtol=1e-5, atol=1e-6)


def test_gradient_matches_analytic():
    x, y = _clouds(5)
    gx, gy = jax.grad(lambda a, b: chamfer(a, b).distance.sum(), argnums=(0, 1))(x, y)
    for b in range(B):
        d = ref.sq_dists(x[b], y[b])
        nx, ny = d.argmin(1), d.argmin(0)
        want_x = 2 * (x[b] - y[b][nx]) / N
        want_y = 2 * (y[b] - x[b][ny]) / M
        np.add.at(want_x, ny, -2 * (y[b] - x[b][ny]) / M)
        np.add.at(want_y, nx, -2 * (x[b] - y[b][nx]) / N)
        np.testing.assert_allclose(gx[b], want_x, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(gy[b], want_y, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("squared", [True, False])
def test_check_grads_float64(squared):
    with jax.enable_x64(True):
        rng = np.random.default_rng(6)
        x, y = rng.normal(size=(2, 7, 3)), rng.normal(size=(2, 5, 3))
        fn = functools.partial(ops.chamfer_distance, squared=squared, block_size=3)
        check_grads(
            jax.jit(lambda a, b: fn(a, b).distance),
            (x, y),
            order=1,
            modes=("fwd", "rev"),
            eps=1e-6,
            atol=1e-6,
            rtol=1e-6,
        )


def test_65536_points_memory_bound():
    # Compile only (no run: the benchmark runs it): XLA's buffer assignment bounds the extra memory.
    x = jax.ShapeDtypeStruct((1, 65536, 3), jnp.float32)

    def value_and_grads(a, b):
        return jax.value_and_grad(
            lambda a, b: ops.chamfer_distance(a, b).distance.sum(), argnums=(0, 1)
        )(a, b)

    for fn in (lambda a, b: ops.chamfer_distance(a, b), value_and_grads):
        stats = jax.jit(fn).lower(x, x).compile().memory_analysis()
        assert stats.temp_size_in_bytes < 2**31, stats.temp_size_in_bytes
        dense_bytes = 65536 * 65536 * 4
        assert stats.temp_size_in_bytes < dense_bytes / 100


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(y=np.zeros((B + 1, M, 3), np.float32)), "y must have shape"),
        (dict(x=np.zeros((B, N, 2), np.float32)), "x must have shape"),
        (dict(x_mask=np.ones((B, M), bool)), "x_mask must have shape"),
        (dict(y_mask=np.ones((B, M), np.int32)), "y_mask must be a boolean"),
        (dict(block_size=0), "block_size"),
    ],
)
def test_errors(kwargs, match):
    x, y = _clouds(7)
    args = dict(x=x, y=y) | kwargs
    with pytest.raises(ValueError, match=match):
        ops.chamfer_distance(args.pop("x"), args.pop("y"), **args)


@pytest.mark.parametrize("n, m", [(0, M), (N, 0), (0, 0)])
@pytest.mark.parametrize("squared", [True, False])
def test_an_empty_side_gives_zero(n, m, squared):
    # Regression: a side with no points at all raised inside jax (ZeroDivisionError / argmin of
    # an empty sequence) although an empty side is documented to make the direction 0.
    x, y = _clouds(8, n=n, m=m)
    for fn in (ops.chamfer_distance, chamfer):
        out = fn(x, y, squared=squared)
        for value in out:
            np.testing.assert_array_equal(value, np.zeros(B, np.float32))
    gx, gy = jax.grad(lambda a, b: ops.chamfer_distance(a, b).distance.sum(), (0, 1))(x, y)
    assert gx.shape == x.shape and gy.shape == y.shape
    assert not np.any(gx) and not np.any(gy)
