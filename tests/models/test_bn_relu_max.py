"""The fused last layer of a PointNet++ grouping MLP: BatchNorm -> ReLU -> max over neighbours
computed with the normalisation after the max (models/pointnet2.py:batch_norm_relu_max) equals
the unfused composition bitwise in value, and in gradient (float32 rounding; float64 finite
differences), in training and eval mode, with ties from padded ball-query slots."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from compose_jax.models.pointnet2 import (
    SharedMLP,
    _max_over_neighbors,
    batch_norm_relu,
    batch_norm_relu_max,
)

B, M, K, C = 2, 5, 6, 4


def _inputs(dtype=jnp.float32, seed=0, ties=True):
    ks = jax.random.split(jax.random.key(seed), 3)
    z = jax.random.normal(ks[0], (B, M, K, C), dtype) + 0.5
    if ties:  # slots 4, 5 repeat slot 0, as ball query pads a short neighbour list
        z = z.at[:, :, 4:].set(z[:, :, :1])
    scale = jnp.array([1.5, -0.7, 0.0, 0.3], dtype)  # both signs, and a zero
    bias = jnp.array([0.1, 0.2, -0.3, -2.0], dtype)  # the last channel mostly clipped by the ReLU
    return z, scale, bias


def _unfused(z, scale, bias, eps=1e-5):
    y, mean, var = batch_norm_relu(z.reshape(-1, z.shape[-1]), scale, bias, eps)
    return _max_over_neighbors(y.reshape(z.shape)), mean, var


def _numpy(z, scale, bias, eps=1e-5):
    z = np.asarray(z, np.float64)
    rows = z.reshape(-1, z.shape[-1])
    mean = rows.mean(0)
    var = (rows**2).mean(0) - mean**2
    y = np.maximum((z - mean) / np.sqrt(var + eps) * np.asarray(scale) + np.asarray(bias), 0)
    return y.max(axis=2)


def test_value_and_statistics_equal_the_unfused_composition_bitwise():
    z, scale, bias = _inputs()
    fused = jax.jit(batch_norm_relu_max, static_argnums=3)(z, scale, bias, 1e-5)
    ref = jax.jit(_unfused, static_argnums=3)(z, scale, bias, 1e-5)
    for a, b in zip(fused, ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_allclose(fused[0], _numpy(z, scale, bias), rtol=1e-5, atol=1e-6)
    # the negative-scale channel pools the smallest pre-activation, not the largest
    neg = np.asarray(fused[0])[..., 1]
    assert np.any(neg > 0)
    with pytest.raises(ValueError, match=r"\(B, M, K, C\)"):
        batch_norm_relu_max(z[0], scale, bias, 1e-5)


def test_gradient_equals_the_unfused_composition_with_ties():
    z, scale, bias = _inputs()
    ct = jax.random.normal(jax.random.key(7), (B, M, C))

    def loss(fn):
        return lambda z, s, b: jnp.sum(fn(z, s, b, 1e-5)[0] * ct)

    g_fused = jax.jit(jax.grad(loss(batch_norm_relu_max), argnums=(0, 1, 2)))(z, scale, bias)
    g_ref = jax.jit(jax.grad(loss(_unfused), argnums=(0, 1, 2)))(z, scale, bias)
    for a, b in zip(g_fused, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_float64_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        z, scale, bias = _inputs(jnp.float64, seed=1, ties=False)
        scale = scale.at[2].set(0.4)  # away from the kink of the zero scale
        jax.test_util.check_grads(
            lambda z, s, b: batch_norm_relu_max(z, s, b, 1e-5)[0],
            (z, scale, bias),
            order=1,
            modes=("rev",),
            eps=1e-6,
        )


@pytest.mark.parametrize("train", [True, False])
def test_shared_mlp_pooled_equals_max_of_the_unpooled_mlp(train):
    def make():
        mlp = SharedMLP(3, (8, 6), bn_momentum=0.9, rngs=nnx.Rngs(0))
        # a trained-looking BatchNorm: mixed-sign scales, moved running statistics
        for i, norm in enumerate(mlp.norms):
            w = norm.scale[...].shape[0]
            norm.scale[...] = jnp.linspace(-1.0, 1.2, w) + 0.05 * i
            norm.bias[...] = jnp.linspace(-0.3, 0.2, w)
            norm.mean[...] = jnp.linspace(-0.1, 0.1, w)
            norm.var[...] = jnp.linspace(0.5, 2.0, w)
        mlp.train() if train else mlp.eval()
        return mlp

    z = jax.random.normal(jax.random.key(3), (B, M, K, 8))
    z = z.at[:, :, 5].set(z[:, :, 0])
    fused_mlp, ref_mlp = make(), make()
    got = fused_mlp.pooled_after_first_product(z)
    want = jnp.max(ref_mlp.after_first_product(z), axis=2)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    for a, b in zip(fused_mlp.norms, ref_mlp.norms):  # the running statistics move alike
        np.testing.assert_array_equal(np.asarray(a.mean[...]), np.asarray(b.mean[...]))
        np.testing.assert_array_equal(np.asarray(a.var[...]), np.asarray(b.var[...]))
    with pytest.raises(ValueError, match=r"\(B, M, K, C\)"):
        fused_mlp.pooled_after_first_product(z[0])


def test_two_pass_variance_mlp_takes_the_unfused_path():
    mlp = SharedMLP(3, (8,), bn_momentum=0.9, fast_variance=False, rngs=nnx.Rngs(1))
    z = jax.random.normal(jax.random.key(4), (B, M, K, 8))
    ref = SharedMLP(3, (8,), bn_momentum=0.9, fast_variance=False, rngs=nnx.Rngs(1))
    want = jnp.max(jax.nn.relu(ref.norms[0](z.reshape(-1, 8))).reshape(B, M, K, 8), axis=2)
    np.testing.assert_array_equal(np.asarray(mlp.pooled_after_first_product(z)), np.asarray(want))
