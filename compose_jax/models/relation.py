"""Geometric relation encoding (paper §3.3; AG-Pose's GAFA, architecture.md §5), in the paper's
sum form.

Per layer with K neighbours, for keypoint i (positions behind a stop-gradient, as AG-Pose detaches
them before the kNN and the embeddings):
  E_l_i   = MLP(P_kpt_i - knn_i)                                  (B, M, K, D)
  F^_i    = F_i + CA(LN F_i, MLP(F_knn_i + E_l_i)), then F^ + FFN(LN F^)   pre-LN, 4 heads
  E_g_i   = MLP(P_kpt_i - P_kpt)                                  (B, M, M, D)
  F_geo_i = F^_i + MLP(F^_i + mean_j F^_j + PE(P_kpt_i) + mean_j E_g_ij)
The neighbours and their features come from the partial cloud and F_P. The residual adds are the
peers' (the paper's equations omit them).
"""

from __future__ import annotations

import jax
from flax import nnx

from compose_jax.models.layers import MLP, CrossAttentionBlock, PositionEmbedding
from compose_jax.ops import gather_points, knn_points


class GeometricRelationLayer(nnx.Module):
    """One local + global relation step with ``num_neighbors`` nearest partial points."""

    def __init__(self, config, num_neighbors: int, *, rngs: nnx.Rngs):
        d, h = config.feature_dim, config.pe_hidden
        self.num_neighbors = num_neighbors
        xs = config.xyz_scale
        # AG-Pose's offset embeddings are 3 -> 64 -> D -> D MLPs (architecture.md §4)
        self.local_embed = PositionEmbedding(d, hidden=(h, d), xyz_scale=xs, rngs=rngs)
        self.value = MLP(d, (d, d), rngs=rngs)
        self.local_attn = CrossAttentionBlock(
            d,
            num_heads=config.num_heads,
            ffn_dim=config.ffn_dim,
            with_self_attention=False,
            implementation=config.attention_impl,
            rngs=rngs,
        )
        self.global_embed = PositionEmbedding(d, hidden=(h, d), xyz_scale=xs, rngs=rngs)
        self.abs_pe = PositionEmbedding(d, hidden=h, xyz_scale=xs, rngs=rngs)
        self.fuse = MLP(d, (d, d), rngs=rngs)

    def __call__(
        self,
        keypoints: jax.Array,
        keypoint_features: jax.Array,
        points: jax.Array,
        point_features: jax.Array,
    ) -> jax.Array:
        """keypoints (B, M, 3) centred, keypoint_features (B, M, D), points (B, N, 3) centred,
        point_features (B, N, D) -> (B, M, D) geometry-aware keypoint features."""
        kpt = jax.lax.stop_gradient(keypoints)
        with jax.named_scope("local"):
            nb = knn_points(kpt, points, k=self.num_neighbors)
            rel = kpt[:, :, None, :] - gather_points(points, nb.idx)  # (B, M, K, 3)
            memory = self.value(gather_points(point_features, nb.idx) + self.local_embed(rel))
            f_hat = self.local_attn(keypoint_features[:, :, None, :], memory)[:, :, 0, :]
        with jax.named_scope("global"):
            e_global = self.global_embed(kpt[:, :, None, :] - kpt[:, None, :, :]).mean(axis=2)
            fused = f_hat + f_hat.mean(axis=1, keepdims=True) + self.abs_pe(kpt) + e_global
            return f_hat + self.fuse(fused)


class GeometricRelationEncoder(nnx.Module):
    """A stack of relation layers, one per entry of ``config.relation_neighbors`` (16, 32)."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        self.layers = nnx.List(
            [GeometricRelationLayer(config, k, rngs=rngs) for k in config.relation_neighbors]
        )

    def __call__(self, keypoints, keypoint_features, points, point_features) -> jax.Array:
        """Shapes as ``GeometricRelationLayer``."""
        f = keypoint_features
        for layer in self.layers:
            f = layer(keypoints, f, points, point_features)
        return f
