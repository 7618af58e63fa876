"""AG-Pose (Lin et al., CVPR 2024, extended public code ``Leeiieeo/AG-Pose``) as an NNX module.

points (B, N, 3) camera frame -> mean-centred -> [training: in-network augmentation,
agpose_augment.py] -> PointNet++ MSG (128-d per point) [RGB-D: concat the per-point image
features: frozen DINOv2 + 1x1 conv gathered at ``choose``] = F (B, N, D)
-> IAKD: K = 96 queries, cross-attention blocks, cosine heat map H (B, K, N) over the points
-> keypoints H @ P, keypoint features H @ F -> GAFA (2 blocks, k = 16, 32)
-> reconstructor (10 points per keypoint, observed-part target), NOCS predictor (binned),
MLP pose / size estimator (6-D rotation, y axis first) -> outputs in the camera frame.

Public names: ``AgPoseConfig``, ``AgPose``, ``AgPoseOutput``, ``load_agpose`` (agpose_load.py).
docs/agpose.md maps every part onto the public code and lists the deviations.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from compose_jax.models import dinov2_encoder as _dinov2_encoder  # noqa: F401  (registers "dinov2")
from compose_jax.models.agpose_augment import (
    Augmentation,
    augment_points,
    check_augmentation,
    sample_augmentation,
    unaugment_points,
    unaugment_pose,
)
from compose_jax.models.agpose_config import AgPoseConfig, agpose_tiny_config
from compose_jax.models.agpose_modules import (
    Gafa,
    KeypointDetector,
    NocsPredictor,
    PoseSizeEstimator,
    Reconstructor,
)
from compose_jax.models.compose import _check_inputs
from compose_jax.models.image_encoder import build_image_encoder, gather_pixel_features
from compose_jax.models.pointnet2 import PointNet2MSG
from compose_jax.ops._validate import safe_norm

__all__ = [
    "AgPose",
    "AgPoseConfig",
    "AgPoseOutput",
    "Augmentation",
    "agpose_tiny_config",
    "load_agpose",
]

_HI = jax.lax.Precision.HIGHEST


class AgPoseOutput(NamedTuple):
    """AG-Pose outputs in the camera frame (metres); K keypoints, K * S reconstructed points.

    The properties give the names the project's validation and inference read from any network
    (``p_kpt``/``c_kpt``: the keypoints, ``p_com``: the reconstruction, ``o_kpt``: their NOCS).
    """

    rotation: jax.Array  # (B, 3, 3)
    translation: jax.Array  # (B, 3)
    size: jax.Array  # (B, 3) metric extents (raw regression, not constrained positive)
    scale: jax.Array  # (B,) ||size||, the NOCS -> camera scale of the result pickles
    keypoints: jax.Array  # (B, K, 3)
    keypoint_nocs: jax.Array  # (B, K, 3)
    heat_map: jax.Array  # (B, K, N), rows sum to 1
    reconstruction: jax.Array  # (B, K * S, 3) the observed part, reconstructed
    recon_delta: jax.Array  # (B, K * S, 3) offsets from the keypoints, network frame
    centroid: jax.Array  # (B, 3)

    @property
    def p_kpt(self) -> jax.Array:
        return self.keypoints

    @property
    def c_kpt(self) -> jax.Array:
        return self.keypoints

    @property
    def p_com(self) -> jax.Array:
        return self.reconstruction

    @property
    def o_kpt(self) -> jax.Array:
        return self.keypoint_nocs


class AgPose(nnx.Module):
    """``model(points, category, *, rgb=None, choose=None, image_features=None,
    augmentation=None, key=None) -> AgPoseOutput``; ``model.train()`` / ``model.eval()``."""

    def __init__(self, config: AgPoseConfig, *, rngs: nnx.Rngs):
        if not isinstance(config, AgPoseConfig):
            raise ValueError(f"config must be an AgPoseConfig, got {type(config).__name__}")
        self.config = config
        self.pts_extractor = PointNet2MSG.from_config(config, rngs=rngs)
        if config.use_rgb:
            self.image_encoder = build_image_encoder(config, rngs=rngs)
        self.iakd = KeypointDetector(config, rngs=rngs)
        self.gafa = Gafa(config, rngs=rngs)
        self.reconstructor = Reconstructor(config, rngs=rngs)
        self.nocs_predictor = NocsPredictor(config, rngs=rngs)
        self.estimator = PoseSizeEstimator(config, rngs=rngs)

    @property
    def training(self) -> bool:
        """Whether BatchNorm uses batch statistics (``model.train()``)."""
        return not self.nocs_predictor.nocs_mlp.norms[0].use_running_average

    def __call__(
        self,
        points,
        category,
        *,
        rgb=None,
        choose=None,
        image_features=None,
        augmentation: Augmentation | None = None,
        key: jax.Array | None = None,
    ) -> AgPoseOutput:
        """Runs the network.

        Args:
          points: (B, N, 3) float32 partial cloud, camera frame, metres.
          category: (B,) integer ids in [0, num_categories) (checked as ``ComPose`` does).
          rgb, choose: (B, S, S, 3) float32 crop and (B, N) int32 pixel index (RGB-D only).
          image_features: (B, N, image_feature_dim) per-point image features instead of
            rgb/choose (RGB-D only).
          augmentation: the in-network augmentation to apply (any mode); when None and the model
            is training with ``config.augment``, one is drawn from ``key``.
          key: PRNG key for that draw (required then; a ValueError otherwise).

        Returns:
          AgPoseOutput in the camera frame: in training (or with ``augmentation``) mapped back
          through the augmentation as the public training forward does; otherwise as its eval
          forward (positions + the centroid).
        """
        cfg = self.config
        _check_inputs(cfg, points, category, rgb, choose, image_features)
        b = points.shape[0]
        if augmentation is None and self.training and cfg.augment:
            if key is None:
                raise ValueError(
                    "AgPose in training mode with config.augment draws its in-network "
                    "augmentation: pass key= (or augmentation=, or set augment=False)"
                )
            augmentation = sample_augmentation(
                key,
                b,
                max_angle_deg=cfg.aug_angle_deg,
                max_shift=cfg.aug_shift,
                scale_range=tuple(cfg.aug_scale),
            )
        if augmentation is not None:
            augmentation = check_augmentation(Augmentation(*augmentation), b)
        image = self._image_features(rgb, choose, image_features) if cfg.use_rgb else None
        return self._forward(points, category, image, augmentation)

    def _image_features(self, rgb, choose, image_features):
        if image_features is not None:
            return image_features
        with jax.named_scope("image_branch"):
            fmap = self.image_encoder(rgb)
            return gather_pixel_features(fmap, choose, image_size=self.config.image_size)

    def _forward(self, points, category, image, aug):
        centroid = jnp.mean(points, axis=1)
        pts = points - centroid[:, None, :]
        if aug is not None:
            pts = augment_points(pts, aug)
        feats = self.pts_extractor(pts)
        if image is not None:
            feats = jnp.concatenate([feats, image], axis=-1)  # geometry first, then RGB
        with jax.named_scope("iakd"):
            heat = self.iakd(feats)
            kpt = jnp.einsum("bkn,bnc->bkc", heat, pts, precision=_HI)
            kpt_f = jnp.einsum("bkn,bnc->bkc", heat, feats, precision=_HI)
        with jax.named_scope("gafa"):
            kpt_f = self.gafa(kpt_f, kpt, pts, feats)
        with jax.named_scope("reconstructor"):
            recon, delta = self.reconstructor(kpt, kpt_f)
        with jax.named_scope("nocs"):
            nocs = self.nocs_predictor(kpt_f, category)
        with jax.named_scope("estimator"):
            r, t, s = self.estimator(kpt, jax.lax.stop_gradient(nocs), kpt_f)
        if aug is not None:
            kpt, recon = unaugment_points(kpt, aug), unaugment_points(recon, aug)
            r, t, s = unaugment_pose(r, t, s, aug)
        c = centroid[:, None, :]
        return AgPoseOutput(
            rotation=r,
            translation=t + centroid,
            size=s,
            scale=safe_norm(s),
            keypoints=kpt + c,
            keypoint_nocs=nocs,
            heat_map=heat,
            reconstruction=recon + c,
            recon_delta=delta,
            centroid=centroid,
        )


def load_agpose(source, *, config: AgPoseConfig | None = None) -> AgPose:
    """The AG-Pose network with public weights; see ``agpose_load.load_agpose``."""
    from compose_jax.models.agpose_load import load_agpose as _load

    return _load(source, config=config)
