"""AG-Pose's network parts as NNX modules, in the row layout (B, K, C) of the project.

Each maps onto a module of ``Leeiieeo/AG-Pose: model/Net_modules.py`` (docs/agpose.md has the
table and the name mapping the loader uses). Built from the project's layers: ``MLP``,
``PositionEmbedding`` (with ``xyz_scale=1``: AG-Pose's xyz MLPs take metres),
``CrossAttentionBlock`` / ``SelfAttentionBlock`` (with PyTorch's LayerNorm epsilon 1e-5),
``SharedMLP`` (Conv1d -> BatchNorm -> ReLU stacks), ``NocsHead`` (the binned soft-argmax head)
and ``relation.mean_relative_embedding``.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
from flax import nnx

from compose_jax.models.compose import NocsHead
from compose_jax.models.layers import (
    MLP,
    CrossAttentionBlock,
    PositionEmbedding,
    SelfAttentionBlock,
)
from compose_jax.models.pointnet2 import SharedMLP
from compose_jax.models.relation import mean_relative_embedding
from compose_jax.ops import gather_points, knn_points, rotation_6d_to_matrix
from compose_jax.ops._validate import safe_norm

LN_EPS = 1e-5  # torch.nn.LayerNorm default
_HI = jax.lax.Precision.HIGHEST


def _xyz_mlp(dim: int, hidden: tuple[int, ...], rngs: nnx.Rngs) -> PositionEmbedding:
    return PositionEmbedding(dim, hidden=hidden, xyz_scale=1.0, rngs=rngs)


class KeypointDetector(nnx.Module):
    """IAKD: learnable queries refined by cross-attention blocks, cosine heat map over points."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        d = config.feature_dim
        init = nnx.initializers.xavier_normal()
        self.kpt_query = nnx.Param(init(rngs.params(), (config.kpt_num, d), jnp.float32))
        self.blocks = nnx.List(
            [
                CrossAttentionBlock(
                    d,
                    num_heads=config.num_head,
                    ffn_dim=config.ffn_dim,
                    with_self_attention=True,
                    implementation=config.attention_impl,
                    layer_norm_epsilon=LN_EPS,
                    rngs=rngs,
                )
                for _ in range(config.iakd_block_num)
            ]
        )
        self.temperature = float(config.heat_temperature)

    def __call__(self, features: jax.Array) -> jax.Array:
        """features (B, N, D) -> heat map (B, K, N), rows summing to 1 over the points."""
        b = features.shape[0]
        q = jnp.broadcast_to(self.kpt_query[...], (b, *self.kpt_query.shape))
        for block in self.blocks:
            q = block(q, features)
        dots = jnp.einsum("bkd,bnd->bkn", q, features, precision=_HI)
        norms = safe_norm(q)[:, :, None] * safe_norm(features)[:, None, :]
        return jax.nn.softmax(dots / (norms + 1e-7) / self.temperature, axis=-1)


def _cosine(a: jax.Array, b: jax.Array, eps: float = 1e-8) -> jax.Array:
    """torch.nn.functional.cosine_similarity over the last axis."""
    return jnp.sum(a * b, axis=-1) / jnp.maximum(safe_norm(a) * safe_norm(b), eps)


class GafaBlock(nnx.Module):
    """One GAFA block: cosine-weighted average of k neighbour values (temperature tau), then a
    global step fusing [features, their mean, absolute + mean relative keypoint embedding].

    Not the project's ``GeometricRelationLayer`` (ComPose's sum form with a cross-attention): the
    public GAFA has no attention projections and concatenates (docs/agpose.md, "GAFA")."""

    def __init__(self, config, k: int, *, rngs: nnx.Rngs):
        d, m = config.feature_dim, config.bn_momentum
        self.k, self.tau = int(k), float(config.gafa_tau)
        # two-pass BatchNorm variance, as PyTorch (SharedMLP fast_variance)
        self.fc_in = SharedMLP(
            d, (d,), bn_momentum=m, use_bias=True, fast_variance=False, rngs=rngs
        )
        self.fc_in_out = nnx.Linear(d, d, rngs=rngs)
        self.fc_delta = _xyz_mlp(d, (64, d), rngs)
        self.fc_delta_1 = MLP(2 * d, (d, d), rngs=rngs)
        self.fc_delta_l = _xyz_mlp(d, (64, d), rngs)
        self.fc_delta_abs = _xyz_mlp(d, (64, d), rngs)
        self.fuse_mlp = SharedMLP(
            3 * d, (d, d), bn_momentum=m, use_bias=True, fast_variance=False, rngs=rngs
        )
        self.out_mlp = MLP(d, (d, d), rngs=rngs)

    def __call__(self, x, kpt, points, point_features, knn_idx):
        """x (B, K, D), kpt (B, K, 3) (no gradient wanted: the caller stops it), points (B, N, 3),
        point_features (B, N, D), knn_idx (B, K, >= k) ascending neighbours -> (B, K, D)."""
        idx = knn_idx[..., : self.k]
        knn_xyz = gather_points(points, idx)  # (B, K, k, 3)
        knn_f = gather_points(point_features, idx)  # (B, K, k, D)
        q = self.fc_in_out(self.fc_in(x))
        pos = self.fc_delta(kpt[:, :, None, :] - knn_xyz)
        v = self.fc_delta_1(jnp.concatenate([knn_f, pos], axis=-1))
        w = jax.nn.softmax(_cosine(q[:, :, None, :], v) / self.tau, axis=-1)  # (B, K, k)
        y = jax.nn.relu(jnp.einsum("bkj,bkjd->bkd", w, v, precision=_HI) + x)
        pos_l = self.fc_delta_abs(kpt) + mean_relative_embedding(self.fc_delta_l, kpt)
        g = jnp.broadcast_to(jnp.mean(y, axis=1, keepdims=True), y.shape)
        u = jax.nn.relu(self.fuse_mlp(jnp.concatenate([y, g, pos_l], axis=-1)) + y)
        return jax.nn.relu(u + self.out_mlp(u))


class Gafa(nnx.Module):
    """GeometricAwareFeatureAggregator: one ``GafaBlock`` per entry of ``config.gafa_K``."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        self.blocks = nnx.List([GafaBlock(config, k, rngs=rngs) for k in config.gafa_K])
        self.max_k = max(config.gafa_K)

    def __call__(self, x, kpt, points, point_features):
        """Shapes as ``GafaBlock``; ``kpt`` is detached here (AG-Pose ``Net.py``); one kNN
        search (ascending distance, ties to the lower index) serves every block."""
        kpt = jax.lax.stop_gradient(kpt)
        idx = knn_points(kpt, jax.lax.stop_gradient(points), k=self.max_k).idx
        for block in self.blocks:
            x = block(x, kpt, points, point_features, idx)
        return x


class Reconstructor(nnx.Module):
    """pts_per_kpt offsets per keypoint from [mean(pos_enc + mlp(f)), mlp(f)]."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        d, self.per_kpt = config.feature_dim, config.pts_per_kpt
        self.pos_enc = _xyz_mlp(d, (64, 128), rngs)
        self.mlp = MLP(d, (d, d), rngs=rngs)
        self.shape_decoder = MLP(2 * d, (512, 512, 3 * self.per_kpt), rngs=rngs)

    def __call__(self, kpt: jax.Array, features: jax.Array) -> tuple[jax.Array, jax.Array]:
        """kpt (B, K, 3), features (B, K, D) -> (points (B, K*S, 3), offsets (B, K*S, 3)); rows
        j*S .. j*S+S-1 belong to keypoint j."""
        b, k, _ = kpt.shape
        f = self.mlp(features)
        g = jnp.mean(self.pos_enc(kpt) + f, axis=1, keepdims=True)
        h = jnp.concatenate([jnp.broadcast_to(g, f.shape), f], axis=-1)
        delta = self.shape_decoder(h).reshape(b, k * self.per_kpt, 3)
        return delta + jnp.repeat(kpt, self.per_kpt, axis=1), delta


class NocsPredictor(nnx.Module):
    """Conv-BN MLP (last BN without ReLU) -> self-attention blocks -> binned category head."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        d = config.feature_dim
        self.nocs_mlp = SharedMLP(
            d,
            (512, 512, d),
            bn_momentum=config.bn_momentum,
            use_bias=True,
            final_activation=False,
            fast_variance=False,
            rngs=rngs,
        )
        self.blocks = nnx.List(
            [
                SelfAttentionBlock(
                    d,
                    num_heads=config.num_head,
                    ffn_dim=config.ffn_dim,
                    implementation=config.attention_impl,
                    layer_norm_epsilon=LN_EPS,
                    rngs=rngs,
                )
                for _ in range(config.nocs_block_num)
            ]
        )
        head = types.SimpleNamespace(
            feature_dim=d,
            nocs_head="bins",
            nocs_bins=config.bins_num,
            num_categories=config.num_categories,
            nocs_hidden=config.nocs_hidden,
            head_init_scale=1.0,
        )
        self.head = NocsHead(head, rngs=rngs)

    def __call__(self, features: jax.Array, category: jax.Array) -> jax.Array:
        """features (B, K, D), category (B,) -> NOCS (B, K, 3) in [-0.5, 0.5]."""
        x = self.nocs_mlp(features)
        for block in self.blocks:
            x = block(x)
        return self.head(x, category)


class PoseSizeEstimator(nnx.Module):
    """MLPs on [xyz emb, features, NOCS emb] -> mean over keypoints -> R (6-D), t, s."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        d = config.feature_dim
        self.pts_mlp1 = MLP(3, (32, 64), final_activation=True, rngs=rngs)
        self.pts_mlp2 = MLP(3, (32, 64), final_activation=True, rngs=rngs)
        self.pose_mlp1 = MLP(64 + d + 64, (512, 256), final_activation=True, rngs=rngs)
        self.pose_mlp2 = MLP(512, (512, 512), final_activation=True, rngs=rngs)
        self.rotation_estimator = MLP(512, (512, 256, 6), rngs=rngs)
        self.translation_estimator = MLP(512, (512, 256, 3), rngs=rngs)
        self.size_estimator = MLP(512, (512, 256, 3), rngs=rngs)

    def __call__(self, kpt, nocs, features):
        """kpt (B, K, 3), nocs (B, K, 3), features (B, K, D) -> R (B, 3, 3), t (B, 3), s (B, 3)."""
        h = jnp.concatenate([self.pts_mlp1(kpt), features, self.pts_mlp2(nocs)], axis=-1)
        h = self.pose_mlp1(h)
        h = jnp.concatenate([h, jnp.broadcast_to(jnp.mean(h, axis=1, keepdims=True), h.shape)], -1)
        g = jnp.mean(self.pose_mlp2(h), axis=1)
        r = rotation_6d_to_matrix(self.rotation_estimator(g), convention="agpose")
        return r, self.translation_estimator(g), self.size_estimator(g)
