"""Umeyama: recovery, invariances, reflections, gradients at SVD singularities, degenerate input."""

import jax
import jax.numpy as jnp
import numpy as np
import ops_reference as ref
import pytest
from jax.test_util import check_grads

from compose_jax import ops

B, N = 4, 10

fit = jax.jit(ops.umeyama, static_argnames=("with_scale",))


def _similarity(seed, b=B):
    rng = np.random.default_rng(seed)
    rot = np.asarray(ops.random_rotation(jax.random.key(seed), (b,)), np.float64)
    u, _, vt = np.linalg.svd(rot)
    rot = u @ vt  # re-orthonormalised in float64
    return rot, rng.normal(size=(b, 3)), rng.uniform(0.2, 3.0, size=b)


def _apply(rot, t, s, src):
    return s[:, None, None] * np.einsum("bij,bnj->bni", rot, src) + t[:, None]


def test_recovers_known_similarity():
    rot, t, s = _similarity(0)
    src = np.random.default_rng(1).normal(size=(B, N, 3)) * 0.3
    dst = _apply(rot, t, s, src)
    got = fit(src.astype(np.float32), dst.astype(np.float32))
    np.testing.assert_allclose(got.rotation, rot, atol=1e-5)
    np.testing.assert_allclose(got.scale, s, rtol=1e-5)
    np.testing.assert_allclose(got.translation, t, atol=1e-5)
    rigid = fit(
        src.astype(np.float32), _apply(rot, t, np.ones(B), src).astype(np.float32), with_scale=False
    )
    np.testing.assert_allclose(rigid.rotation, rot, atol=1e-5)
    np.testing.assert_array_equal(rigid.scale, 1.0)


def test_matches_reference_with_noise_and_weights():
    rng = np.random.default_rng(2)
    src, dst = rng.normal(size=(B, N, 3)), rng.normal(size=(B, N, 3))  # a poor fit, flips likely
    w = rng.uniform(0.1, 1.0, size=(B, N))
    got = fit(src, dst, weights=w)
    for b in range(B):
        r, t, s = ref.umeyama(src[b], dst[b], w[b])
        np.testing.assert_allclose(got.rotation[b], r, atol=1e-4)
        np.testing.assert_allclose(got.translation[b], t, atol=1e-4)
        np.testing.assert_allclose(got.scale[b], s, rtol=1e-4)
    # A boolean mask as weights == the fit on the kept points only.
    mask = rng.random((B, N)) < 0.7
    mask[:, :4] = True
    masked = fit(src, dst, weights=mask)
    for b in range(B):
        sub = fit(src[b : b + 1, mask[b]], dst[b : b + 1, mask[b]])
        for a, c in zip(masked, sub):
            np.testing.assert_allclose(a[b], c[0], atol=1e-5)


def test_point_order_invariance_and_no_reflection():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(B, N, 3))
    dst = src * np.array([1.0, 1.0, -1.0]) + 0.01 * rng.normal(size=src.shape)  # mirrored
    got = fit(src, dst)
    perm = rng.permutation(N)
    permuted = fit(src[:, perm], dst[:, perm])
    for a, c in zip(got, permuted):
        np.testing.assert_allclose(a, c, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(np.asarray(got.rotation)), 1.0, atol=1e-5)
    for b in range(B):
        np.testing.assert_allclose(got.rotation[b], ref.umeyama(src[b], dst[b])[0], atol=1e-4)


def _near_degenerate_sets(n_sets, n=8, seed=4):
    """Repeated singular values, planar and collinear-plus-noise sets, noise-free or noisy fits."""
    rng = np.random.default_rng(seed)
    octa = np.concatenate([np.eye(3), -np.eye(3), np.zeros((2, 3))])  # covariance ~ I/3
    ang = np.arange(n) * 2 * np.pi / n
    ring = np.stack([np.cos(ang), 0.1 * np.sign(np.sin(3 * ang)), np.sin(ang)], -1)  # bottle-ish
    srcs = []
    for i in range(n_sets):
        kind = i % 4
        if kind == 0:
            srcs.append(octa * rng.uniform(0.5, 2))
        elif kind == 1:
            srcs.append(ring)
        elif kind == 2:
            srcs.append(rng.normal(size=(n, 3)) * np.array([1.0, 1.0, 0.0]))  # planar
        else:
            line = rng.normal(size=(n, 1)) * rng.normal(size=(1, 3))
            srcs.append(line + 1e-4 * rng.normal(size=(n, 3)))  # collinear plus noise
    src = np.stack(srcs)
    rot, t, s = _similarity(seed + 1, b=n_sets)
    dst = _apply(rot, t, s, src)
    noisy = rng.random(n_sets) < 0.5
    dst = dst + noisy[:, None, None] * 1e-3 * rng.normal(size=dst.shape)
    return src.astype(np.float32), dst.astype(np.float32)


def _loss(src, dst, weights=None):
    out = ops.umeyama(src, dst, weights=weights)
    g = jnp.arange(9.0).reshape(3, 3) / 9.0
    return jnp.sum(out.rotation * g) + jnp.sum(out.scale) + jnp.sum(out.translation)


def test_finite_gradients_on_1000_near_degenerate_sets():
    src, dst = _near_degenerate_sets(1000)
    # One call: the batch axis is the 1,000 sets, the loss sums independent per-set terms.
    gs, gd = jax.jit(jax.grad(_loss, argnums=(0, 1)))(src, dst)
    assert np.isfinite(gs).all() and np.isfinite(gd).all()
    out = fit(src, dst)
    np.testing.assert_allclose(np.linalg.det(np.asarray(out.rotation)), 1.0, atol=1e-4)


def test_repeated_singular_values_regression():
    """Exactly repeated singular values: plain SVD gradients are NaN, the custom JVP is right."""
    with jax.enable_x64(True):
        src = np.concatenate([np.eye(3), -np.eye(3)])[None]  # covariance I/3: sigma repeated
        dst = src.copy()

        def naive(dst):
            cov = jnp.einsum("bni,bnj->bij", dst, src)
            u, _, vt = jnp.linalg.svd(cov)
            return jnp.sum((u @ vt) * jnp.arange(9.0).reshape(3, 3))

        assert np.isnan(jax.grad(naive)(dst)).any()

        def fn(d):
            return jnp.sum(ops.umeyama(src, d).rotation * jnp.arange(9.0).reshape(3, 3))

        g = jax.grad(fn)(dst)
        assert np.isfinite(g).all()
        delta = np.random.default_rng(5).normal(size=dst.shape)
        fd = (fn(dst + 1e-6 * delta) - fn(dst - 1e-6 * delta)) / 2e-6
        np.testing.assert_allclose(np.sum(g * delta), fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("case", ["weighted_reflection", "planar"])
def test_check_grads_float64(case):
    with jax.enable_x64(True):
        rng = np.random.default_rng(6)
        src = rng.normal(size=(2, 6, 3))
        if case == "planar":
            src[..., 2] = 0.0
        # diag(..., -1): the best orthogonal map is a reflection, so the flip branch is exercised.
        dst = src @ np.diag([0.5, 1.5, -1.0]) + 0.1 * rng.normal(size=src.shape)
        w = rng.uniform(0.5, 1.0, size=(2, 6)) if case != "planar" else None
        fn = jax.jit(lambda a, b: ops.umeyama(a, b, weights=w))
        check_grads(fn, (src, dst), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5, rtol=1e-5)
        if case != "planar":
            check_grads(
                fn, (src, dst), order=2, modes=("fwd", "rev"), eps=1e-4, atol=1e-3, rtol=1e-3
            )


def test_degenerate_input_is_finite_and_documented():
    rng = np.random.default_rng(7)
    src, dst = (
        rng.normal(size=(3, 5, 3)).astype(np.float32),
        rng.normal(size=(3, 5, 3)).astype(np.float32),
    )
    w = np.ones((3, 5), np.float32)
    w[0] = 0.0  # no weight at all
    w[1, 2:] = 0.0  # two points
    line = np.linspace(-1, 1, 5)[:, None] * np.array([1.0, 2.0, 0.5])
    src[2], dst[2] = line, line @ np.asarray(ops.random_rotation(jax.random.key(0))).T
    out = fit(src, dst, weights=w)
    assert all(np.isfinite(a).all() for a in out)
    np.testing.assert_allclose(np.linalg.det(np.asarray(out.rotation)), 1.0, atol=1e-5)
    assert out.scale[0] == 0.0 and (np.asarray(out.translation[0]) == 0.0).all()
    # Collinear: the determined direction is still mapped right, the scale is exact.
    d_src, d_dst = line[-1] - line[0], dst[2, -1] - dst[2, 0]
    np.testing.assert_allclose(np.asarray(out.rotation[2]) @ d_src, d_dst, atol=1e-5)
    np.testing.assert_allclose(out.scale[2], 1.0, rtol=1e-5)
    grads = jax.grad(_loss, argnums=(0, 1))(src, dst, w)
    assert all(np.isfinite(g).all() for g in grads)


@pytest.mark.parametrize(
    "args, match",
    [
        ((np.zeros((2, 5, 3)), np.zeros((2, 4, 3))), "dst must have shape"),
        ((np.zeros((2, 5, 2)), np.zeros((2, 5, 2))), "src must have shape"),
        ((np.zeros((2, 5, 3)), np.zeros((2, 5, 3)), np.ones((2, 4))), "weights must have shape"),
    ],
)
def test_errors(args, match):
    with pytest.raises(ValueError, match=match):
        ops.umeyama(*args[:2], weights=args[2] if len(args) > 2 else None)


def test_concrete_negative_or_nan_weights_are_rejected():
    # Regression (issue 12): negative weights were accepted silently.
    src, dst = np.zeros((2, 5, 3), np.float32), np.zeros((2, 5, 3), np.float32)
    w = np.ones((2, 5), np.float32)
    w[1, 2] = -0.5
    for weights in (w, jnp.asarray(w)):
        with pytest.raises(ValueError, match=r"non-negative.*weights\[1, 2\] = -0.5"):
            ops.umeyama(src, dst, weights=weights)
    w[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"weights\[1, 2\] = nan"):
        ops.umeyama(src, dst, weights=w)
    ops.umeyama(src, dst, weights=np.ones((2, 5), bool))  # masks are fine


def test_traced_negative_weights_give_nan_for_their_example():
    rot, t, s = _similarity(3)
    src = np.random.default_rng(4).normal(size=(B, N, 3)) * 0.3
    dst = _apply(rot, t, s, src).astype(np.float32)
    src = src.astype(np.float32)
    w = np.ones((B, N), np.float32)
    good = fit(src, dst, weights=w)
    w[1, 0] = -1.0
    bad = fit(src, dst, weights=w)  # traced under jit: no check possible, NaN instead
    for got, want in zip(bad, good):
        got, want = np.asarray(got), np.asarray(want)
        assert np.isnan(got[1]).all()
        np.testing.assert_array_equal(np.delete(got, 1, axis=0), np.delete(want, 1, axis=0))


def test_nan_source_gives_nan_scale_not_zero():
    # A NaN source variance used to fail `var > eps` and report scale 0 (a plausible number).
    src = np.random.default_rng(5).normal(size=(2, N, 3)).astype(np.float32)
    src[0, 2, 0] = np.nan
    out = fit(src, src)
    assert np.isnan(np.asarray(out.scale[0])) and np.isfinite(np.asarray(out.scale[1]))
