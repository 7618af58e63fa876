"""Attention functions, layers, PointNet++, image association and relation encoding."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from compose_jax import models
from compose_jax.models.attention import multi_head_attention, scaled_dot_product_attention


def _np_attention(q, k, v, mask=None):
    q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
    out = np.zeros(q.shape)
    for b in range(q.shape[0]):
        for h in range(q.shape[2]):
            logits = q[b, :, h] @ k[b, :, h].T / np.sqrt(q.shape[-1])
            if mask is not None:
                logits = np.where(np.asarray(mask[b])[None], logits, -np.inf)
            w = np.exp(logits - logits.max(-1, keepdims=True))
            out[b, :, h] = (w / w.sum(-1, keepdims=True)) @ v[b, :, h]
    return out


@pytest.mark.parametrize("impl", ["einsum", "jax", "auto"])
@pytest.mark.parametrize("masked", [False, True])
def test_scaled_dot_product_attention_matches_numpy(impl, masked):
    kq, kk, kv, km = jax.random.split(jax.random.key(0), 4)
    q = jax.random.normal(kq, (2, 5, 4, 8))
    k = jax.random.normal(kk, (2, 7, 4, 8))
    v = jax.random.normal(kv, (2, 7, 4, 8))
    mask = jax.random.bernoulli(km, 0.6, (2, 7)).at[:, 0].set(True) if masked else None
    out = scaled_dot_product_attention(q, k, v, key_mask=mask, implementation=impl)
    np.testing.assert_allclose(out, _np_attention(q, k, v, mask), atol=1e-5)


def test_attention_rejects_bad_shapes():
    x = jnp.zeros((2, 5, 4, 8))
    with pytest.raises(ValueError, match="q, k, v"):
        scaled_dot_product_attention(x[0], x, x)
    with pytest.raises(ValueError, match="key_mask"):
        scaled_dot_product_attention(x, x, x, key_mask=jnp.ones((2, 4), bool))
    with pytest.raises(ValueError, match="implementation"):
        scaled_dot_product_attention(x, x, x, implementation="flash")


def test_multi_head_attention_matches_per_head_numpy():
    keys = jax.random.split(jax.random.key(1), 10)
    c, ckv, h = 8, 6, 2
    p = {"wq": (c, c), "wk": (ckv, c), "wv": (ckv, c), "wo": (c, c)}
    params = {n: jax.random.normal(k, s) for (n, s), k in zip(p.items(), keys)}
    params.update(
        {b: jax.random.normal(k, (c,)) for b, k in zip(("bq", "bk", "bv", "bo"), keys[4:])}
    )
    xq = jax.random.normal(keys[8], (3, 2, 4, c))  # two leading batch dims
    xkv = jax.random.normal(keys[9], (3, 2, 5, ckv))
    out = multi_head_attention(xq, xkv, params, num_heads=h)
    P = {k: np.asarray(v, np.float64) for k, v in params.items()}
    xq_, xkv_ = (np.asarray(x, np.float64).reshape((6,) + x.shape[2:]) for x in (xq, xkv))
    q, k, v = (x @ P["w" + n] + P["b" + n] for x, n in ((xq_, "q"), (xkv_, "k"), (xkv_, "v")))
    split = lambda x: x.reshape(x.shape[:2] + (h, c // h))  # noqa: E731
    att = _np_attention(split(q), split(k), split(v)).reshape(6, 4, c)
    ref = (att @ P["wo"] + P["bo"]).reshape(3, 2, 4, c)
    np.testing.assert_allclose(out, ref, atol=1e-4)


def test_blocks_shapes_and_residual_structure():
    rngs = nnx.Rngs(0)
    x = jax.random.normal(jax.random.key(2), (2, 6, 16))
    mem = jax.random.normal(jax.random.key(3), (2, 9, 16))
    sa = models.SelfAttentionBlock(16, num_heads=4, rngs=rngs)
    ca = models.CrossAttentionBlock(16, num_heads=4, rngs=rngs)
    chex.assert_shape([sa(x), ca(x, mem)], [(2, 6, 16)] * 2)
    # SA is permutation-equivariant over tokens; CA's output depends on the memory
    perm = jnp.array([3, 1, 0, 5, 2, 4])
    np.testing.assert_allclose(sa(x[:, perm]), sa(x)[:, perm], atol=1e-5)
    assert not np.allclose(ca(x, mem), ca(x, mem * 2.0))
    pe = models.PositionEmbedding(16, hidden=8, xyz_scale=10.0, rngs=rngs)
    np.testing.assert_allclose(pe(x[..., :3] / 10.0), pe.mlp(x[..., :3]), atol=1e-6)


def test_pointnet2_shapes_and_bn_modes():
    cfg = models.tiny_config()
    net = models.PointNet2MSG(
        centers=cfg.sa_centers,
        radii=cfg.sa_radii,
        nsamples=cfg.sa_nsamples,
        sa_mlps=cfg.sa_mlps,
        fp_mlps=cfg.fp_mlps,
        rngs=nnx.Rngs(0),
    )
    xyz = 0.05 * jax.random.normal(jax.random.key(4), (2, 128, 3))
    f = nnx.jit(lambda n, x: n(x))(net, xyz)
    chex.assert_shape(f, (2, 128, cfg.fp_mlps[-1][-1]))
    assert float(f.min()) >= 0.0  # last layer is BN -> ReLU
    assert net.sa[0].out_channels == 2 * cfg.sa_mlps[0][-1]
    with pytest.raises(ValueError, match="xyz"):
        net(xyz[..., :2])


def test_gather_pixel_features_equals_bilinear_upsample_then_gather():
    fmap = jax.random.normal(jax.random.key(5), (2, 8, 8, 3))
    s = 32
    choose = jax.random.randint(jax.random.key(6), (2, 50), 0, s * s)
    out = models.gather_pixel_features(fmap, choose, image_size=s)
    up = jax.image.resize(fmap, (2, s, s, 3), "bilinear").reshape(2, s * s, 3)
    ref = jnp.take_along_axis(up, choose[..., None], axis=1)
    np.testing.assert_allclose(out, ref, atol=1e-5)


def test_relation_layer_uses_neighbours_and_stops_keypoint_gradient():
    cfg = models.tiny_config()
    layer = models.GeometricRelationLayer(cfg, 8, rngs=nnx.Rngs(0))
    keys = jax.random.split(jax.random.key(7), 4)
    kpt = 0.05 * jax.random.normal(keys[0], (2, 6, 3))
    fk = jax.random.normal(keys[1], (2, 6, cfg.feature_dim))
    pts = 0.05 * jax.random.normal(keys[2], (2, 40, 3))
    fp = jax.random.normal(keys[3], (2, 40, cfg.feature_dim))
    graphdef, state = nnx.split(layer)

    def run(state, k, point_features):
        return nnx.merge(graphdef, state, copy=True)(k, fk, pts, point_features)

    fwd = jax.jit(run)
    out = fwd(state, kpt, fp)
    chex.assert_shape(out, (2, 6, cfg.feature_dim))
    assert not np.allclose(fwd(state, kpt, fp * 2.0), out)  # neighbour features matter
    g = jax.jit(jax.grad(lambda k: run(state, k, fp).sum()))(kpt)
    np.testing.assert_array_equal(g, 0.0)  # keypoints are behind a stop-gradient
