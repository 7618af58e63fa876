"""The ComPose network (paper §3) as an NNX module.

points (B, N, 3) metres, camera frame -> mean-centred -> PointNet++ MSG (128-d per point)
[RGB-D: concat per-point image features (image_encoder.py: a small CNN, or the frozen DINOv2 of
dinov2_encoder.py), Linear to D] -> + PE(xyz) -> 2 SA blocks = F_P
-> keypoint-based progressive completion (completion.py) -> geometric relation encoding
(relation.py) -> NOCS MLP -> O_kpt -> differentiable Umeyama(O_kpt -> P_kpt) -> R, t, s, size.
Every position output is moved back by the centroid; rotation, scale, size and O_kpt are not.

Size (``size_from``, see ``size_from_outputs``): "nocs" (default) is s * (max - min) of O_kpt;
"completion" maps P_com into the canonical frame with the fitted pose, x = R^T (p - t) / s, and
returns s * (max - min) per axis (docs/architecture.md §8 options a and b). Measured on a trained
network, "nocs" gives the best boxes (docs/evaluation.md, "The size rule").
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from compose_jax.models import _matmul
from compose_jax.models import dinov2_encoder as _dinov2_encoder  # noqa: F401  (registers "dinov2")
from compose_jax.models.completion import KeypointCompletion
from compose_jax.models.config import SIZE_SOURCES, ComPoseConfig
from compose_jax.models.image_encoder import build_image_encoder, gather_pixel_features
from compose_jax.models.layers import MLP, PositionEmbedding, SelfAttentionBlock
from compose_jax.models.pointnet2 import PointNet2MSG
from compose_jax.models.relation import GeometricRelationEncoder
from compose_jax.ops import umeyama


class ComPoseOutput(NamedTuple):
    """Network outputs, positions in the camera frame (metres). M = N_kpt keypoints."""

    c_miss: jax.Array  # (B, N_miss, 3) coarse missing-region points; (B, 0, 3) for static_query
    c_vis: jax.Array  # (B, N_vis, 3) FPS points of the input
    candidates: jax.Array  # (B, N_cand, 3) = concat(c_miss, c_vis)
    scores: jax.Array  # (B, N_cand) candidate scores in (0, 1); (B, 0) without selection
    selected: jax.Array  # (B, M) int32 candidate index of each coarse keypoint
    c_kpt: jax.Array  # (B, M, 3) coarse keypoints (the centroid for static_query)
    p_kpt: jax.Array  # (B, M, 3) refined keypoints
    p_com: jax.Array  # (B, M * S, 3) dense completion (= p_kpt when dense completion is off)
    o_kpt: jax.Array  # (B, M, 3) predicted NOCS of the keypoints
    rotation: jax.Array  # (B, 3, 3)
    translation: jax.Array  # (B, 3)
    scale: (
        jax.Array
    )  # (B,) NOCS -> camera scale s of the Umeyama fit (= ||size|| once NOCS is learnt)
    size: jax.Array  # (B, 3) metric extents
    centroid: jax.Array  # (B, 3) mean of the input points


class NocsHead(nnx.Module):
    """MLP(D -> H -> H -> categories x 3 [x bins]) with the category's slice picked by index."""

    def __init__(self, config: ComPoseConfig, *, rngs: nnx.Rngs):
        self.bins = config.nocs_bins if config.nocs_head == "bins" else 1
        self.num_categories = config.num_categories
        h = config.nocs_hidden
        out = config.num_categories * 3 * self.bins
        scale = config.head_init_scale if self.bins == 1 else 1.0
        self.mlp = MLP(config.feature_dim, (h, h, out), final_init_scale=scale, rngs=rngs)

    def __call__(self, features: jax.Array, category: jax.Array) -> jax.Array:
        """features (B, M, D), category (B,) int32 -> NOCS (B, M, 3) float32.

        An id outside ``[0, num_categories)`` (only possible with traced ids; ``ComPose``
        rejects concrete ones) gives NaN in every NOCS coordinate of that example, never another
        category's slice (``take_along_axis`` alone would wrap -1 to the last category).
        """
        b, m, _ = features.shape
        k = self.num_categories
        valid = (category >= 0) & (category < k)
        idx = jnp.where(valid, category, 0)
        y = self.mlp(features).reshape(b, m, k, 3, self.bins)
        y = jnp.take_along_axis(y, idx[:, None, None, None, None], axis=2)[:, :, 0]
        if self.bins == 1:
            y = y[..., 0]
        else:
            # AG-Pose soft-argmax: bin centres uniform in [-0.5 + 1/(2n), 0.5 - 1/(2n)] (§5)
            centres = (jnp.arange(self.bins, dtype=y.dtype) + 0.5) / self.bins - 0.5
            y = jnp.sum(jax.nn.softmax(y, axis=-1) * centres, axis=-1)
        return jnp.where(valid[:, None, None], y, jnp.asarray(jnp.nan, y.dtype))


class ComPose(nnx.Module):
    """ComPose: ``model(points, category, *, rgb=None, choose=None) -> ComPoseOutput``."""

    def __init__(self, config: ComPoseConfig, *, rngs: nnx.Rngs):
        self.config = config
        d = config.feature_dim
        self.backbone = PointNet2MSG.from_config(config, rngs=rngs)
        c_in = self.backbone.out_channels
        if config.use_rgb:
            self.image_encoder = build_image_encoder(config, rngs=rngs)
            c_in += config.image_feature_dim
        # Depth-only with D = 128 uses F_init = F_pn directly (docs/architecture.md §2).
        self.project = nnx.Linear(c_in, d, rngs=rngs) if c_in != d or config.use_rgb else None
        self.point_pe = PositionEmbedding(
            d, hidden=config.pe_hidden, xyz_scale=config.xyz_scale, rngs=rngs
        )
        self.encoder = nnx.List(
            [
                SelfAttentionBlock(
                    d,
                    num_heads=config.num_heads,
                    ffn_dim=config.ffn_dim,
                    implementation=config.attention_impl,
                    rngs=rngs,
                )
                for _ in range(config.num_encoder_layers)
            ]
        )
        self.completion = KeypointCompletion(config, rngs=rngs)
        self.relation = (
            GeometricRelationEncoder(config, rngs=rngs) if config.relation_encoding else None
        )
        self.nocs = NocsHead(config, rngs=rngs)

    def __call__(self, points, category, *, rgb=None, choose=None, image_features=None):
        """Runs the network.

        Args:
          points: (B, N, 3) float32 partial cloud, camera frame, metres.
          category: (B,) integer category ids in [0, num_categories). A float or bool dtype is
            a ValueError (also under jit); concrete ids (numpy or a committed jax array, i.e.
            called outside jit) outside the range are a ValueError naming the id and the range.
            Under jit the ids are traced and cannot be checked: an out-of-range id makes that
            example's ``o_kpt`` NaN, hence its rotation, translation, scale and size NaN (the
            other examples are unaffected), never a silently wrong category.
          rgb: (B, S, S, 3) float32 crop (RGB-D only).
          choose: (B, N) int32 flat pixel index of each point in the crop (RGB-D only).
          image_features: (B, N, C_img) float32 per-point image features from any encoder; used
            instead of ``rgb``/``choose`` when given (RGB-D only).

        Returns:
          ComPoseOutput.
        """
        cfg = self.config
        _check_inputs(cfg, points, category, rgb, choose, image_features)
        with _matmul.matmul_dtype(cfg.matmul_dtype):
            return self._forward(points, category, rgb, choose, image_features)

    def complete(self, points, *, rgb=None, choose=None, image_features=None):
        """The network's front alone (no NOCS, no pose): the completion of ``points``.

        The completion stage of the two-stage completion-then-pose pipeline (models/two_stage.py)
        runs this; ``__call__`` runs it and then the pose branch.

        The arguments (``points``, ``rgb``, ``choose``, ``image_features``) are those of
        ``__call__``.

        Returns:
          (centroid (B, 3), pc (B, N, 3) centred input, features F_P (B, N, D), Completion in the
          centred frame).
        """
        _check_inputs(self.config, points, None, rgb, choose, image_features)
        with _matmul.matmul_dtype(self.config.matmul_dtype):
            return self._complete(points, rgb, choose, image_features)

    def _complete(self, points, rgb, choose, image_features):
        cfg = self.config
        centroid = jnp.mean(points, axis=1)
        pc = points - centroid[:, None, :]
        feats = self.backbone(pc)
        if cfg.use_rgb:
            with jax.named_scope("image_branch"):
                if image_features is None:
                    fmap = self.image_encoder(rgb)
                    image_features = gather_pixel_features(fmap, choose, image_size=cfg.image_size)
                feats = jnp.concatenate([feats, image_features], axis=-1)
        with jax.named_scope("encoder"):
            if self.project is not None:
                feats = _matmul.linear(self.project, feats)
            with jax.named_scope("pe"):
                feats = feats + self.point_pe(pc)
            for block in self.encoder:
                feats = block(feats)
            f_global = jnp.max(feats, axis=1)
        with jax.named_scope("completion"):
            comp = self.completion(pc, feats, f_global)
        return centroid, pc, feats, comp

    def _forward(self, points, category, rgb, choose, image_features):
        cfg = self.config
        centroid, pc, feats, comp = self._complete(points, rgb, choose, image_features)
        f_geo = comp.f_kpt
        if self.relation is not None:
            with jax.named_scope("relation"):
                f_geo = self.relation(comp.p_kpt, comp.f_kpt, pc, feats)
        with jax.named_scope("nocs_head"):
            o_kpt = self.nocs(f_geo, category)
        with jax.named_scope("umeyama"):
            sim = umeyama(o_kpt, comp.p_kpt, with_scale=True)
        with jax.named_scope("size"):
            size = _size(cfg.size_from, sim, comp.p_com, o_kpt)
        c = centroid[:, None, :]
        return ComPoseOutput(
            c_miss=comp.c_miss + c,
            c_vis=comp.c_vis + c,
            candidates=comp.candidates + c,
            scores=comp.scores,
            selected=comp.selected,
            c_kpt=comp.c_kpt + c,
            p_kpt=comp.p_kpt + c,
            p_com=comp.p_com + c,
            o_kpt=o_kpt,
            rotation=sim.rotation,
            translation=sim.translation + centroid,
            scale=sim.scale,
            size=size,
            centroid=centroid,
        )


def _size(size_from, sim, p_com, o_kpt):
    """Metric (B, 3) extents of the model's `size_from` rule (see `size_from_outputs`)."""
    return size_from_outputs(size_from, sim.rotation, sim.translation, sim.scale, p_com, o_kpt)


def size_from_outputs(rule, rotation, translation, scale, p_com, o_kpt):
    """Metric (B, 3) box extents read off the network's outputs by one of `SIZE_SOURCES`.

    The size is not trained (no loss term sees it), so the rule can be changed on a trained
    network; scripts/size_variants.py scores every rule on one checkpoint.

    Args:
      rule: "completion": extents of R^T (P_com - t), the completed shape in the fitted object
        frame at metric scale; "nocs": s * extents(O_kpt); "completion_scaled" /
        "nocs_scaled": the same extents rescaled so that the box diagonal is the Umeyama scale s
        (the NOCS frame has a unit box diagonal, so s estimates ||size||): the shape gives the
        aspect ratios, the 64-point fit the magnitude; "trimmed_scaled": as completion_scaled
        with the 2nd-98th percentile range per axis, so that a few stray completion points do
        not stretch the box.
      rotation (B, 3, 3), translation (B, 3), scale (B,): the fitted similarity (NOCS -> camera).
      p_com (B, N, 3): the dense completion, in the same frame as `translation`.
      o_kpt (B, M, 3): the keypoints' predicted NOCS.
    """
    if rule in ("nocs", "nocs_scaled"):
        ext = jnp.max(o_kpt, axis=1) - jnp.min(o_kpt, axis=1)
        return scale[:, None] * (_unit_diagonal(ext) if rule == "nocs_scaled" else ext)
    # s * extents(R^T (p - t) / s) = extents(R^T (p - t)): no division by a possibly-zero scale
    rel = p_com - translation[:, None, :]
    canon = jnp.einsum("bij,bni->bnj", rotation, rel, precision="highest")
    if rule == "completion":
        return jnp.max(canon, axis=1) - jnp.min(canon, axis=1)
    if rule == "completion_scaled":
        ext = jnp.max(canon, axis=1) - jnp.min(canon, axis=1)
    elif rule == "trimmed_scaled":
        lo, hi = jnp.percentile(canon, jnp.array([2.0, 98.0]), axis=1)
        ext = hi - lo
    else:
        raise ValueError(f"rule: expected one of {SIZE_SOURCES}, got {rule!r}")
    return scale[:, None] * _unit_diagonal(ext)


def _unit_diagonal(ext):
    """ext / ||ext|| per row; a zero row (a collapsed shape) gives the cube's (1, 1, 1) / sqrt 3."""
    sq = jnp.sum(ext * ext, axis=-1, keepdims=True)
    ok = sq > 0
    # the norm of a zero vector has no gradient: take the root of a safe value, not jnp.where after
    return jnp.where(ok, ext / jnp.sqrt(jnp.where(ok, sq, 1.0)), 1.0 / np.sqrt(3.0))


def check_category_ids(category, num_categories: int, *, name: str = "category") -> None:
    """Raises ValueError unless ``category`` holds integer ids in ``[0, num_categories)``.

    The dtype is checked always (it is static); the values only when they are concrete (not a
    jax tracer), i.e. outside jit. Under jit see ``ComPose.__call__`` for what a bad id gives.
    """
    dtype = jnp.result_type(category)
    if not jnp.issubdtype(dtype, jnp.integer):
        raise ValueError(
            f"{name} must hold integer category ids in [0, {num_categories}), got dtype {dtype}"
        )
    if isinstance(category, jax.core.Tracer):
        return
    ids = np.asarray(category)
    bad = ids[(ids < 0) | (ids >= num_categories)]
    if bad.size:
        raise ValueError(
            f"{name} id {int(bad.flat[0])} is out of range: valid ids are 0..{num_categories - 1} "
            f"(got {np.unique(bad).tolist()})"
        )


def _check_inputs(cfg, points, category, rgb, choose, image_features):
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got {points.shape}")
    if points.shape[1] != cfg.num_points:
        raise ValueError(f"points has N={points.shape[1]}, config.num_points={cfg.num_points}")
    if category is not None:  # None: the completion alone (`ComPose.complete`)
        if category.shape != points.shape[:1]:
            raise ValueError(f"category must be (B,) = {points.shape[:1]}, got {category.shape}")
        check_category_ids(category, cfg.num_categories)
    if not cfg.use_rgb:
        if rgb is not None or image_features is not None:
            raise ValueError("rgb/image_features given to a depth-only model (use_rgb=False)")
        return
    if image_features is not None:
        if image_features.shape[:2] != points.shape[:2]:
            raise ValueError(
                f"image_features must be (B, N, C) with (B, N) = {points.shape[:2]}, got "
                f"{image_features.shape}"
            )
        if image_features.shape[-1] != cfg.image_feature_dim:
            raise ValueError(
                f"image_features has C={image_features.shape[-1]}, config.image_feature_dim="
                f"{cfg.image_feature_dim}"
            )
        return
    if rgb is None or choose is None:
        raise ValueError("an RGB-D model needs rgb and choose (or image_features)")
    s = cfg.image_size
    if rgb.shape != (points.shape[0], s, s, 3):
        raise ValueError(f"rgb must be (B, {s}, {s}, 3), got {rgb.shape}")
    if choose.shape != points.shape[:2]:
        raise ValueError(f"choose must be (B, N) = {points.shape[:2]}, got {choose.shape}")
