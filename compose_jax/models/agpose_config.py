"""AgPoseConfig: the widths and switches of the AG-Pose network (docs/agpose.md).

Field names follow the public YAML (``Leeiieeo/AG-Pose: config/REAL/camera_real.yaml``) where it
has one: ``kpt_num``, ``dim_ffn``, ``num_head``, ``bins_num``, ``pts_per_kpt``; the YAML's nested
``block_num`` / ``K`` become ``iakd_block_num``, ``gafa_K`` and ``nocs_block_num``. The fields the
rest of the project reads from any network config keep the project's names (``num_points``,
``num_categories`` = the YAML's ``cat_num``, ``use_rgb``, ``image_*``, ``dinov2_*``,
``bn_momentum``, ``attention_impl``), so data, training and inference code serve both networks.

The feature width D is not a free field: D = PointNet++ width (128) + image width (128 in RGB-D),
i.e. 256 with RGB as in the public code and 128 depth-only (the public code has no depth-only
model; this is the depth-only AG-Pose of the ComPose paper's comparison, docs/agpose.md).
"""

from __future__ import annotations

import dataclasses

from compose_jax.models.config import (
    _TINY_SHARED,
    FP_MLPS,
    SA_CENTERS,
    SA_MLPS,
    SA_NSAMPLES,
    SA_RADII,
    _check_backbone,
)

AGPOSE_ARCH = "agpose"


@dataclasses.dataclass(frozen=True)
class AgPoseConfig:
    """AG-Pose network configuration. Lengths in metres, counts per instance."""

    num_points: int = 1024
    num_categories: int = 6  # YAML cat_num
    # --- RGB-D branch (public: frozen DINOv2 ViT-S/14 + Conv1d(384, 128, 1)) ------------------
    use_rgb: bool = False
    image_encoder: str = "dinov2"  # image_encoder.IMAGE_ENCODERS key ("small_cnn" also works)
    image_size: int = 224
    image_feature_dim: int = 128
    cnn_widths: tuple[int, ...] = (32, 64, 128)
    dinov2_weights: str = ""
    dinov2_variant: str = "vits14"
    dinov2_sha256: str = ""
    # --- PointNet++ MSG (model/modules.py: identical to ComPose's backbone) --------------------
    sa_centers: tuple[int, ...] = SA_CENTERS
    sa_radii: tuple[tuple[float, ...], ...] = SA_RADII
    sa_nsamples: tuple[int, ...] = SA_NSAMPLES
    sa_mlps: tuple[tuple[int, ...], ...] = SA_MLPS
    fp_mlps: tuple[tuple[int, ...], ...] = FP_MLPS
    # the CUDA FPS kernel never picks a point with |p|^2 <= 1e-3 after the first: on, as the
    # public code runs it
    fps_skip_small_norm: bool = True
    bn_momentum: float = 0.9  # Flax convention (PyTorch 0.1)
    attention_impl: str = "auto"
    # --- IAKD ---------------------------------------------------------------------------------
    kpt_num: int = 96
    num_head: int = 4
    dim_ffn: int | None = None  # None -> D (the public 256 = D)
    iakd_block_num: int = 4
    heat_temperature: float = 0.1  # softmax(cos / 0.1) over the points
    # --- GAFA ---------------------------------------------------------------------------------
    gafa_K: tuple[int, ...] = (16, 32)  # one GAFA block per entry
    gafa_tau: float = 5.0
    # --- NOCS predictor -------------------------------------------------------------------------
    nocs_block_num: int = 2
    bins_num: int = 64
    nocs_hidden: int = 512
    # --- reconstructor --------------------------------------------------------------------------
    pts_per_kpt: int = 10
    # --- training-time in-network augmentation (utils/data_utils.py generate_augmentation) ----
    augment: bool = True
    aug_angle_deg: float = 20.0
    aug_shift: float = 0.02
    aug_scale: tuple[float, float] = (0.8, 1.2)

    def __post_init__(self):
        _check_backbone(self)  # the image branch and PointNet++ checks ComPoseConfig makes
        if self.feature_dim % self.num_head:
            raise ValueError(
                f"feature_dim={self.feature_dim} not divisible by num_head={self.num_head}"
            )
        for name in ("kpt_num", "bins_num", "pts_per_kpt", "iakd_block_num"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.gafa_K or max(self.gafa_K) > self.num_points:
            raise ValueError(f"gafa_K must be non-empty and <= num_points, got {self.gafa_K!r}")
        lo, hi = self.aug_scale
        if not 0 < lo <= hi:
            raise ValueError(f"aug_scale must be (low, high) with 0 < low <= high, got {lo, hi}")

    @property
    def arch(self) -> str:
        return AGPOSE_ARCH

    @property
    def feature_dim(self) -> int:
        """D = point feature width (+ image feature width with RGB)."""
        return self.fp_mlps[-1][-1] + (self.image_feature_dim if self.use_rgb else 0)

    @property
    def ffn_dim(self) -> int:
        return self.dim_ffn or self.feature_dim


def agpose_tiny_config(**overrides) -> AgPoseConfig:
    """Small widths for tests and smoke runs: N = 128, fewer SA centres, 16 keypoints."""
    base = dict(
        _TINY_SHARED,  # the shared fields' widths of tiny_config
        kpt_num=16,
        iakd_block_num=2,
        gafa_K=(8, 16),
        nocs_block_num=1,
        bins_num=16,
        nocs_hidden=64,
        pts_per_kpt=4,
    )
    base.update(overrides)
    return AgPoseConfig(**base)
