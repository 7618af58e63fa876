"""Keypoint-based progressive completion (paper §3.2) and its ablation variants.

progressive (default): C_miss = MLP(f_global) (N_miss points), C_vis = FPS(P, N_vis); a scoring MLP
rates the N_miss + N_vis candidates; the top N_kpt become C_kpt (``lax.top_k``: the selection is not
differentiable, so the score MLP learns from L_score only). Queries = repeat(f_global) + PE(C_kpt);
decoder layers CA(queries, F_P) -> SA -> FFN; P_kpt = C_kpt + MLP(F_kpt); dense
P_com = P_kpt + MLP([F_kpt, P_kpt]) (16 offsets per keypoint).

Score MLP input (the paper leaves it open): [candidate xyz (centred), f_global], both behind a
stop-gradient, sigmoid output in (0, 1) like its target exp(-d / 0.05). xyz alone (AdaPoinTr) cannot
tell whether a point lies on *this* object; the global feature gives the shape context. The
stop-gradient keeps L_score from moving anything but the score MLP.

Other strategies: ``static_query`` (learnable queries, no coarse keypoints; P_kpt regressed from the
centroid), ``pointr`` (C_kpt = C_miss, no selection), ``adapointr`` (as progressive; the loss side
drops the score supervision and the C_miss constraint), ``partial_instance`` (as progressive; the
loss side targets the observed points). ``selection=False`` uses C_kpt = [C_miss, C_vis].
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from compose_jax.models.layers import MLP, CrossAttentionBlock, PositionEmbedding
from compose_jax.ops import gather_points, sample_farthest_points


class Completion(NamedTuple):
    """Completion outputs in the centred frame (B batch, M = N_kpt)."""

    c_miss: jax.Array  # (B, N_miss, 3)
    c_vis: jax.Array  # (B, N_vis, 3)
    candidates: jax.Array  # (B, N_cand, 3)
    scores: jax.Array  # (B, N_cand) in (0, 1); (B, 0) without selection
    selected: jax.Array  # (B, M) int32 candidate index of each keypoint
    c_kpt: jax.Array  # (B, M, 3)
    f_kpt: jax.Array  # (B, M, D)
    p_kpt: jax.Array  # (B, M, 3)
    p_com: jax.Array  # (B, M * S, 3); P_kpt when dense completion is off


class KeypointCompletion(nnx.Module):
    """The completion module; ``config`` is a ``ComPoseConfig``."""

    def __init__(self, config, *, rngs: nnx.Rngs):
        d = config.feature_dim
        self.cfg = config
        self.static = config.completion == "static_query"
        self.use_selection = config.selection and not self.static
        if self.static:
            self.queries = nnx.Param(jax.random.normal(rngs.params(), (config.num_keypoints, d)))
        else:
            self.coarse = MLP(
                d,
                (config.coarse_hidden, 3 * config.num_missing),
                final_init_scale=config.head_init_scale,
                final_bias_std=config.coarse_init_spread,
                rngs=rngs,
            )
            self.query_pe = PositionEmbedding(
                d, hidden=config.pe_hidden, xyz_scale=config.xyz_scale, rngs=rngs
            )
        if self.use_selection:
            h = config.score_hidden
            self.score = MLP(d + 3, (h, h, 1), rngs=rngs)
        kw = dict(
            num_heads=config.num_heads,
            ffn_dim=config.ffn_dim,
            implementation=config.attention_impl,
            rngs=rngs,
        )
        self.decoder = nnx.List(
            [CrossAttentionBlock(d, **kw) for _ in range(config.num_decoder_layers)]
        )
        self.kpt_head = MLP(d, (d, 3), final_init_scale=config.head_init_scale, rngs=rngs)
        if config.dense_completion:
            self.dense_head = MLP(
                d + 3,
                (2 * d, d, 3 * config.points_per_keypoint),
                final_init_scale=config.head_init_scale,
                rngs=rngs,
            )

    def __call__(self, points: jax.Array, features: jax.Array, f_global: jax.Array) -> Completion:
        """points (B, N, 3) centred, features F_P (B, N, D), f_global (B, D) -> Completion."""
        cfg, b = self.cfg, points.shape[0]
        empty3 = jnp.zeros((b, 0, 3), points.dtype)
        scores = jnp.zeros((b, 0), points.dtype)
        m = cfg.num_keypoints
        if self.static:
            c_miss = c_vis = candidates = empty3
            c_kpt = jnp.zeros((b, m, 3), points.dtype)
            selected = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32), (b, m))
            queries = jnp.broadcast_to(self.queries[...], (b, m, cfg.feature_dim))
        else:
            with jax.named_scope("coarse"):
                c_miss = self.coarse(f_global).reshape(b, cfg.num_missing, 3)
                c_vis = empty3
                if cfg.num_visible:
                    _, c_vis = sample_farthest_points(points, cfg.num_visible)
                candidates = jnp.concatenate([c_miss, c_vis], axis=1)
                if self.use_selection:
                    scores = self.score_candidates(candidates, f_global)
                    _, selected = jax.lax.top_k(jax.lax.stop_gradient(scores), m)
                    c_kpt = gather_points(candidates, selected)
                else:
                    selected = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32), (b, m))
                    c_kpt = candidates
                queries = f_global[:, None, :] + self.query_pe(c_kpt)
        f_kpt = queries
        with jax.named_scope("decoder"):
            for layer in self.decoder:
                f_kpt = layer(f_kpt, features)
        with jax.named_scope("heads"):
            p_kpt = c_kpt + self.kpt_head(f_kpt)
            if cfg.dense_completion:
                offsets = self.dense_head(jnp.concatenate([f_kpt, cfg.xyz_scale * p_kpt], axis=-1))
                offsets = offsets.reshape(b, m, cfg.points_per_keypoint, 3)
                p_com = (p_kpt[:, :, None, :] + offsets).reshape(b, m * cfg.points_per_keypoint, 3)
            else:
                p_com = p_kpt
        return Completion(
            c_miss,
            c_vis,
            candidates,
            scores,
            selected.astype(jnp.int32),
            c_kpt,
            f_kpt,
            p_kpt,
            p_com,
        )

    def score_candidates(self, candidates: jax.Array, f_global: jax.Array) -> jax.Array:
        """candidates (B, N_cand, 3) centred, f_global (B, D) -> scores (B, N_cand) in (0, 1)."""
        ctx = jnp.broadcast_to(f_global[:, None, :], candidates.shape[:2] + (f_global.shape[-1],))
        x = jnp.concatenate([self.cfg.xyz_scale * candidates, ctx], axis=-1)
        x = jax.lax.stop_gradient(x)
        return jax.nn.sigmoid(self.score(x)[..., 0])
