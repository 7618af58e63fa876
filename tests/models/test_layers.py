"""Attention functions, layers, PointNet++, image association and relation encoding."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from compose_jax import models
from compose_jax.models.attention import (
    blockwise_attention,
    multi_head_attention,
    scaled_dot_product_attention,
)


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


@pytest.mark.parametrize("impl", ["einsum", "jax", "auto", "blockwise"])
@pytest.mark.parametrize("masked", [False, True])
def test_scaled_dot_product_attention_matches_numpy(impl, masked):
    kq, kk, kv, km = jax.random.split(jax.random.key(0), 4)
    q = jax.random.normal(kq, (2, 5, 4, 8))
    k = jax.random.normal(kk, (2, 7, 4, 8))
    v = jax.random.normal(kv, (2, 7, 4, 8))
    mask = jax.random.bernoulli(km, 0.6, (2, 7)).at[:, 0].set(True) if masked else None
    out = scaled_dot_product_attention(q, k, v, key_mask=mask, implementation=impl)
    np.testing.assert_allclose(out, _np_attention(q, k, v, mask), atol=1e-5)


# (T, S, key_block, query_block, entries): one block; several key blocks with an online
# softmax and padding of S; several query blocks with padding of T; 1 head per loop iteration.
BLOCK_CASES = [(6, 9, 1024, None, 2**20), (5, 11, 4, 2, 8), (7, 8, 3, 3, 9)]


@pytest.mark.parametrize("t,s,kb,qb,entries", BLOCK_CASES)
@pytest.mark.parametrize("masked", [False, True])
def test_blockwise_attention_equals_einsum_in_value_and_float64_gradient(
    t, s, kb, qb, entries, masked
):
    with jax.enable_x64(True):
        ks = jax.random.split(jax.random.key(3), 5)
        q = jax.random.normal(ks[0], (2, t, 2, 4), jnp.float64)
        k = jax.random.normal(ks[1], (2, s, 2, 4), jnp.float64)
        v = jax.random.normal(ks[2], (2, s, 2, 4), jnp.float64)
        mask = jax.random.bernoulli(ks[3], 0.6, (2, s)).at[:, 0].set(True) if masked else None
        ct = jax.random.normal(ks[4], (2, t, 2, 4), jnp.float64)

        def block(q, k, v):
            return blockwise_attention(
                q,
                k,
                v,
                key_mask=mask,
                key_block=kb,
                query_block=qb,
                forward_entries=entries,
                backward_entries=entries,
            )

        def plain(q, k, v):
            return scaled_dot_product_attention(q, k, v, key_mask=mask, implementation="einsum")

        np.testing.assert_allclose(block(q, k, v), plain(q, k, v), atol=1e-12)
        np.testing.assert_allclose(block(q, k, v), _np_attention(q, k, v, mask), atol=1e-12)
        g_block = jax.grad(lambda *a: jnp.sum(block(*a) * ct), argnums=(0, 1, 2))(q, k, v)
        g_plain = jax.grad(lambda *a: jnp.sum(plain(*a) * ct), argnums=(0, 1, 2))(q, k, v)
        for a, b in zip(g_block, g_plain):
            np.testing.assert_allclose(a, b, atol=1e-12)
        jax.test_util.check_grads(block, (q, k, v), order=1, modes=("rev",), eps=1e-6)


def test_blockwise_attention_is_jittable_and_rejects_bad_blocks():
    x = jax.random.normal(jax.random.key(0), (2, 33, 2, 8))
    out = jax.jit(lambda a: blockwise_attention(a, a, a, key_block=8, query_block=16))(x)
    np.testing.assert_allclose(out, _np_attention(x, x, x), atol=1e-5)
    with pytest.raises(ValueError, match="key_block"):
        blockwise_attention(x, x, x, key_block=0)
    with pytest.raises(ValueError, match="q, k, v"):
        blockwise_attention(x[0], x, x)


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
