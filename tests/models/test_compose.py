"""ComPose end to end on tiny configs: shapes, traces, parameter counts, gradients, equivariance."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rgbd_inputs
from flax import nnx

from compose_jax import models
from compose_jax.models.compose import _size
from compose_jax.ops import umeyama


def test_depth_forward_shapes_and_structure(eval_forward, tiny_split, tiny_batch, tiny_cfg):
    _, params, rest = tiny_split
    out, new_rest = eval_forward(params, rest, tiny_batch)
    chex.assert_trees_all_equal(new_rest, rest)  # eval mode leaves BatchNorm statistics
    b, m, c = 4, tiny_cfg.num_keypoints, tiny_cfg.num_candidates
    chex.assert_shape([out.c_miss, out.c_vis, out.candidates], [(b, 32, 3), (b, 16, 3), (b, c, 3)])
    chex.assert_shape([out.scores, out.selected], [(b, c), (b, m)])
    chex.assert_shape([out.c_kpt, out.p_kpt, out.o_kpt], [(b, m, 3)] * 3)
    chex.assert_shape(out.p_com, (b, m * tiny_cfg.points_per_keypoint, 3))
    chex.assert_shape(
        [out.rotation, out.translation, out.scale, out.size], [(b, 3, 3), (b, 3), (b,), (b, 3)]
    )
    chex.assert_tree_all_finite(out)
    r = np.asarray(out.rotation, np.float64)
    np.testing.assert_allclose(
        r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-5
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
    pts = np.asarray(tiny_batch["points"])
    # C_vis are input points (FPS), C_kpt the selected candidates, the top scores
    for i in range(b):
        d = np.linalg.norm(np.asarray(out.c_vis[i])[:, None] - pts[i][None], axis=-1).min(1)
        assert d.max() < 1e-5
        sel = np.asarray(out.selected[i])
        assert len(set(sel.tolist())) == m
        np.testing.assert_allclose(out.c_kpt[i], np.asarray(out.candidates[i])[sel], atol=1e-6)
        scores = np.asarray(out.scores[i])
        assert scores[sel].min() >= np.delete(scores, sel).max()
    assert float(out.scores.min()) > 0 and float(out.scores.max()) < 1
    np.testing.assert_allclose(out.centroid, pts.mean(1), atol=1e-6)


def test_forward_compiles_once_for_repeated_calls(eval_forward, tiny_split, tiny_batch):
    _, params, rest = tiny_split
    for shift in (0.0, 0.1, -0.2):
        batch = dict(tiny_batch, points=tiny_batch["points"] + shift)
        eval_forward(params, rest, batch)
    # a new shape must retrace, and the counter must catch it
    bigger = {k: jnp.concatenate([v, v]) for k, v in tiny_batch.items()}
    with pytest.raises(AssertionError):
        eval_forward(params, rest, bigger)


def test_translation_equivariance(eval_forward, tiny_split, tiny_batch):
    _, params, rest = tiny_split
    shift = jnp.asarray([0.3, -0.2, 0.5], jnp.float32)
    a = eval_forward(params, rest, tiny_batch)[0]
    b = eval_forward(params, rest, dict(tiny_batch, points=tiny_batch["points"] + shift))[0]
    for name in ("c_miss", "c_vis", "candidates", "c_kpt", "p_kpt", "p_com", "translation"):
        np.testing.assert_allclose(
            getattr(b, name), getattr(a, name) + shift, atol=2e-5, err_msg=name
        )
    for name in ("rotation", "scale", "o_kpt", "size", "scores"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), atol=2e-5, err_msg=name)
    np.testing.assert_array_equal(a.selected, b.selected)


def test_size_sources(eval_forward, tiny_split, tiny_batch):
    _, params, rest = tiny_split
    out = eval_forward(params, rest, tiny_batch)[0]
    r, t, s = (np.asarray(x, np.float64) for x in (out.rotation, out.translation, out.scale))
    o = np.asarray(out.o_kpt, np.float64)
    # the default rule: s x the extents of the keypoints' NOCS
    np.testing.assert_allclose(out.size, s[:, None] * (o.max(1) - o.min(1)), rtol=1e-4)
    canon = np.einsum("bij,bni->bnj", r, np.asarray(out.p_com, np.float64) - t[:, None])
    sim = umeyama(out.o_kpt, out.p_kpt)
    completion = _size("completion", sim, out.p_com, out.o_kpt)
    np.testing.assert_allclose(completion, canon.max(1) - canon.min(1), atol=1e-5)
    assert not np.allclose(completion, out.size, rtol=1e-2)


def test_rgbd_forward_and_pluggable_image_features(tiny_batch):
    cfg = models.tiny_config(use_rgb=True, feature_dim=64)
    graphdef, params, rest = models.split_model(models.create_model(cfg, 1))
    batch = rgbd_inputs(tiny_batch, cfg)

    @jax.jit
    def run(params, rest, batch):
        out = models.forward(graphdef, params, rest, batch, train=False)[0]
        model = nnx.merge(graphdef, params, rest, copy=True)
        model.eval()
        fmap = model.image_encoder(batch["rgb"])
        feats = models.gather_pixel_features(fmap, batch["choose"], image_size=cfg.image_size)
        direct = model(batch["points"], batch["category"], image_features=feats)
        return out, direct

    out, direct = run(params, rest, batch)
    other, _ = run(params, rest, dict(batch, rgb=-batch["rgb"]))
    chex.assert_shape(out.p_kpt, (4, cfg.num_keypoints, 3))
    chex.assert_tree_all_finite(out)
    chex.assert_trees_all_close(out, direct, atol=1e-5)  # the encoder seam
    assert not np.allclose(out.o_kpt, other.o_kpt, atol=1e-4)  # the image matters


def _count(config):
    abstract = nnx.eval_shape(lambda: models.ComPose(config, rngs=nnx.Rngs(0)))
    _, params, _ = nnx.split(abstract, nnx.Param, ...)
    per = {k: models.count_params(v) for k, v in nnx.to_pure_dict(params).items()}
    return sum(per.values()), per


def _pointnet2_params():
    """Analytic count of the §2 table: Linear(no bias) + BN(scale, bias) per layer."""

    def mlp(c_in, widths):
        total = 0
        for w in widths:
            total += c_in * w + 2 * w
            c_in = w
        return total

    sa = [((3, 16, 16, 32)), (67, 32, 32, 64), (131, 64, 64, 128), (259, 128, 128, 256)]
    total = sum(2 * mlp(c[0], c[1:]) for c in sa)
    fp = [(768, (512, 512)), (640, (256, 256)), (320, (256, 256)), (256, (128, 128))]
    return total + sum(mlp(c, w) for c, w in fp)


def _attention_block_params(d, ffn, cross):
    mha = 4 * (d * d + d)
    return mha * (2 if cross else 1) + 2 * d * ffn + ffn + d + 2 * d * (3 if cross else 2)


def test_parameter_counts_of_both_settings():
    depth, per_d = _count(models.ComPoseConfig())
    rgbd, per_r = _count(models.rgbd_config())
    print(f"\nComPose parameters: depth-only {depth:,} {per_d}\n  RGB-D {rgbd:,} {per_r}")
    # exact: PointNet++ is the AG-Pose table, the point encoder 2 pre-LN SA blocks of width D
    assert per_d["backbone"] == per_r["backbone"] == _pointnet2_params() == 1_307_808
    assert per_d["encoder"] == 2 * _attention_block_params(128, 128, cross=False)
    assert per_r["encoder"] == 2 * _attention_block_params(256, 256, cross=False)
    # ranges: the D-dependent parts are O(D^2) blocks (decoder 2 CA+SA blocks, 2 relation layers
    # of ~6 D^2 each, heads); at D = 128 they add 1-2 M to the 1.3 M backbone, at D = 256 about
    # four times that plus the 0.3 M CNN. AG-Pose-sized networks (several M) sit in these ranges.
    assert 2.0e6 < depth < 3.5e6
    assert 5.0e6 < rgbd < 8.0e6
    assert per_r["image_encoder"] > 0 and "image_encoder" not in per_d


def _leaf_paths(tree):
    return [(jax.tree_util.keystr(p), x) for p, x in jax.tree_util.tree_leaves_with_path(tree)]


# The key-projection bias adds q.b_k to every logit of a query: softmax is invariant to it, so
# its gradient is 0 analytically (only rounding noise remains).
SOFTMAX_INVARIANT = "'bk'"


def test_gradients_reach_every_parameter_and_score_mlp_learns_only_from_l_score(
    grad_fn, tiny_split, tiny_batch
):
    _, params, rest = tiny_split
    runs = [
        grad_fn(params, rest, tiny_batch, jnp.asarray(w, jnp.float32))[1]
        for w in ((1.0, 1.0), (1.0, 0.0), (0.0, 1.0))
    ]
    flat = [dict(_leaf_paths(g)) for g in runs]
    largest = max(np.abs(np.asarray(x)).max() for x in flat[0].values())
    n_score = 0
    for path in flat[0]:
        g_all, g_score, g_others = (np.abs(np.asarray(f[path])).max() for f in flat)
        if "'score'" in path:
            n_score += 1
            assert g_score > 0 and g_others == 0.0 and g_all > 0, path
        elif SOFTMAX_INVARIANT in path:
            assert g_all < 1e-4 * largest, path
        else:
            assert g_all > 1e-12 and g_score == 0.0, (path, g_all, g_score)
    assert n_score == 6  # 3 Linear layers x (kernel, bias)


def test_bad_inputs_raise_value_error(tiny_cfg):
    model = models.create_model(tiny_cfg, 0)
    pts = jnp.zeros((2, tiny_cfg.num_points, 3))
    with pytest.raises(ValueError, match="points"):
        model(jnp.zeros((2, 7, 3)), jnp.zeros((2,), jnp.int32))
    with pytest.raises(ValueError, match="category"):
        model(pts, jnp.zeros((3,), jnp.int32))
    with pytest.raises(ValueError, match="depth-only"):
        model(pts, jnp.zeros((2,), jnp.int32), rgb=jnp.zeros((2, 32, 32, 3)))
    with pytest.raises(ValueError, match="completion"):
        models.tiny_config(completion="nope")
    with pytest.raises(ValueError, match="num_keypoints"):
        models.tiny_config(num_missing=4, num_visible=4)
    with pytest.raises(ValueError, match="config"):
        models.create_model({"feature_dim": 32})
