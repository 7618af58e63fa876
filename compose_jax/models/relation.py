"""Geometric relation encoding (paper §3.3; AG-Pose's GAFA, docs/architecture.md §5), in the paper's
sum form.

Per layer with K neighbours, for keypoint i (positions behind a stop-gradient, as AG-Pose detaches
them before the kNN and the embeddings):
  E_l_i   = MLP(P_kpt_i - knn_i)                                  (B, M, K, D)
  F^_i    = F_i + CA(LN F_i, MLP(F_knn_i + E_l_i)), then F^ + FFN(LN F^)   pre-LN, 4 heads
  E_g_i   = MLP(P_kpt_i - P_kpt)                                  (B, M, M, D)
  F_geo_i = F^_i + MLP(F^_i + mean_j F^_j + PE(P_kpt_i) + mean_j E_g_ij)
The neighbours and their features come from the partial cloud and F_P. The residual adds are the
peers' (the paper's equations omit them).

How it is computed (the same function, re-associated; docs/performance.md): every step that is
linear is moved to where it touches the fewest rows.
  - mean_j E_g_ij: the MLP's last layer is affine, so it is applied after the mean over j
    (M rows instead of M^2), and its first layer is W1 (s k_i - s k_j) = A_i - A_j with A = s k W1
    computed per keypoint;
  - the value MLP's first layer distributes over F_knn + E_l: F W is computed per point (N rows)
    and gathered, and E_l's last layer is folded into it (one matmul instead of two);
  - the value MLP's last layer is folded into the cross-attention's key and value projections;
  - the kNN is searched once with the largest K; the first K' of a sorted K-NN list are the
    K'-NN list (same order and ties), so each layer takes a prefix.
"""

from __future__ import annotations

import jax
from flax import nnx

from compose_jax.models._matmul import matmul
from compose_jax.models.attention import scaled_dot_product_attention
from compose_jax.models.layers import MLP, CrossAttentionBlock, PositionEmbedding
from compose_jax.ops import Neighbors, gather_points, knn_points


def _rows(x, w, b=None):
    """x (..., C) @ w (C, D) [+ b (D,)] (``_matmul.matmul``: 2-D rows, current matmul dtype)."""
    y = matmul(x, w)
    return y if b is None else y + b


def _kb(linear: nnx.Linear):
    return linear.kernel[...], linear.bias[...]


class GeometricRelationLayer(nnx.Module):
    """One local + global relation step with ``num_neighbors`` nearest partial points."""

    def __init__(self, config, num_neighbors: int, *, rngs: nnx.Rngs):
        d, h = config.feature_dim, config.pe_hidden
        self.num_neighbors = num_neighbors
        xs = config.xyz_scale
        # AG-Pose's offset embeddings are 3 -> 64 -> D -> D MLPs (docs/architecture.md §4)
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
        *,
        neighbors: Neighbors | None = None,
    ) -> jax.Array:
        """Geometry-aware keypoint features.

        Args:
          keypoints: (B, M, 3) float, centred.
          keypoint_features: (B, M, D) float.
          points: (B, N, 3) float, centred partial cloud.
          point_features: (B, N, D) float, F_P.
          neighbors: optional ``knn_points(keypoints, points, k >= num_neighbors)`` result (its
            first ``num_neighbors`` columns are used); searched here when None.

        Returns:
          (B, M, D) float.
        """
        kpt = jax.lax.stop_gradient(keypoints)
        k = self.num_neighbors
        with jax.named_scope("local"):
            if neighbors is None:
                neighbors = knn_points(kpt, points, k=k)
            idx = neighbors.idx[..., :k]
            f_hat = self._local(kpt, keypoint_features, points, point_features, idx)
        with jax.named_scope("global"):
            e_global = self._global_mean(kpt)
            fused = f_hat + f_hat.mean(axis=1, keepdims=True) + self.abs_pe(kpt) + e_global
            return f_hat + self.fuse(fused)

    def _local(self, kpt, f_kpt, points, point_features, idx):
        """F^ = F + CA(LN F, value(F_knn + E_l)), then + FFN (the fused form, module docstring)."""
        e1, e2, e3 = (_kb(layer) for layer in self.local_embed.mlp.layers)
        v1, v2 = (_kb(layer) for layer in self.value.layers)
        scale = self.local_embed.xyz_scale
        rel = kpt[:, :, None, :] - gather_points(points, idx)  # (B, M, K, 3)
        h = jax.nn.relu(_rows(scale * rel, *e1))
        h = jax.nn.relu(_rows(h, *e2))
        # value layer 1 on F_knn + E_l = gather(F W) + h (W3 W) + (b3 W + b)
        per_point = _rows(point_features, v1[0])  # (B, N, D)
        u = jax.nn.relu(
            gather_points(per_point, idx) + _rows(h, e3[0] @ v1[0], e3[1] @ v1[0] + v1[1])
        )
        block = self.local_attn
        attn = block.cross
        wk, wv = attn.wk[...], attn.wv[...]
        keys = _rows(u, v2[0] @ wk, v2[1] @ wk + attn.bk[...])  # (B, M, K, D)
        values = _rows(u, v2[0] @ wv, v2[1] @ wv + attn.bv[...])
        with jax.named_scope("attention"):
            b, m, kk, d = keys.shape
            nh = attn.num_heads
            q = _rows(block.norm_ca(f_kpt), attn.wq[...], attn.bq[...])  # (B, M, D)
            out = scaled_dot_product_attention(
                q.reshape(b * m, 1, nh, d // nh),
                keys.reshape(b * m, kk, nh, d // nh),
                values.reshape(b * m, kk, nh, d // nh),
                implementation=attn.implementation,
            )
            x = f_kpt + _rows(out.reshape(b, m, d), attn.wo[...], attn.bo[...])
        with jax.named_scope("ffn"):
            return x + block.ffn(x)

    def _global_mean(self, kpt):
        return mean_relative_embedding(self.global_embed, kpt)


def mean_relative_embedding(embed: PositionEmbedding, kpt: jax.Array) -> jax.Array:
    """mean_j embed(k_i - k_j) for a 3-layer ``PositionEmbedding``, with the first layer per
    keypoint and the last after the mean (module docstring). (B, M, 3) -> (B, M, D).

    Also AG-Pose's GAFA ``fc_delta_l`` term (models/agpose_modules.py)."""
    g1, g2, g3 = (_kb(layer) for layer in embed.mlp.layers)
    a = _rows(embed.xyz_scale * kpt, g1[0])  # (B, M, H)
    h = jax.nn.relu(a[:, :, None, :] - a[:, None, :, :] + g1[1])  # (B, M, M, H)
    h = jax.nn.relu(_rows(h, *g2))
    return _rows(h.mean(axis=2), *g3)


class GeometricRelationEncoder(nnx.Module):
    """A stack of relation layers, one per entry of ``config.relation_neighbors`` (16, 32)."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        self.layers = nnx.List(
            [GeometricRelationLayer(config, k, rngs=rngs) for k in config.relation_neighbors]
        )
        self.max_neighbors = max(config.relation_neighbors)

    def __call__(self, keypoints, keypoint_features, points, point_features) -> jax.Array:
        """Shapes as ``GeometricRelationLayer``; one kNN search serves every layer."""
        kpt = jax.lax.stop_gradient(keypoints)
        with jax.named_scope("local"):
            neighbors = knn_points(kpt, points, k=min(self.max_neighbors, points.shape[1]))
        f = keypoint_features
        for layer in self.layers:
            f = layer(keypoints, f, points, point_features, neighbors=neighbors)
        return f
