"""ComPoseConfig: every width and switch of the network, as a frozen dataclass of plain fields.

Defaults are the paper's depth-only network (Implementation Details) with the gaps filled as
docs/architecture.md recommends (§2 PointNet++, §4 attention, §5 relation encoding, §8 size, §14).
``rgbd_config()`` gives the RGB-D variant, ``tiny_config()`` the small widths the tests use and
``ablation_config(base, name)`` the rows of the paper's ablation tables.
"""

from __future__ import annotations

import dataclasses

from compose_jax.models._dinov2_config import DINOV2_NAMES
from compose_jax.models._matmul import MATMUL_DTYPES

COMPLETION_STRATEGIES = ("progressive", "static_query", "pointr", "adapointr", "partial_instance")
NOCS_HEADS = ("regression", "bins")
SIZE_SOURCES = ("completion", "nocs", "completion_scaled", "nocs_scaled", "trimmed_scaled")
# fields that only pick how outputs are read off the network, never what it trained: an export's
# config.json and a resumed run may change them (no loss sees the size; docs/evaluation.md)
READOUT_FIELDS = frozenset({"size_from"})
# dinov2_variant: a released model (dinov2.dinov2_config names) or "file" (the file's own config)
DINOV2_VARIANTS = (*DINOV2_NAMES, "file")
DINOV2_PATCH = 14

# PointNet++ MSG defaults (docs/architecture.md §2); AG-Pose's backbone has the same widths
# (Leeiieeo/AG-Pose: model/modules.py), so ComPoseConfig and AgPoseConfig share them
SA_CENTERS = (512, 256, 128, 64)
SA_RADII = ((0.01, 0.02), (0.02, 0.04), (0.04, 0.08), (0.08, 0.16))
SA_NSAMPLES = (16, 32)  # per scale, same at every level
SA_MLPS = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128, 256))
FP_MLPS = ((512, 512), (256, 256), (256, 256), (128, 128))

# the small widths of the fields both networks share (tiny_config, agpose_tiny_config)
_TINY_SHARED = dict(
    num_points=128,
    image_size=32,
    image_feature_dim=16,
    cnn_widths=(8, 16),
    sa_centers=(64, 32, 16, 8),
    sa_nsamples=(8, 16),
    sa_radii=((0.02, 0.04), (0.04, 0.08), (0.08, 0.16), (0.16, 0.32)),
    sa_mlps=((8, 8, 16), (16, 16, 32), (32, 32, 32), (32, 32, 32)),
    fp_mlps=((32, 32), (32, 32), (32, 32), (32, 32)),
)


@dataclasses.dataclass(frozen=True)
class ComPoseConfig:
    """Network configuration. Lengths in metres, counts per instance."""

    num_points: int = 1024  # N partial input points
    num_categories: int = 6
    feature_dim: int = 128  # D: 128 depth-only, 256 RGB-D
    # --- RGB-D branch -----------------------------------------------------------------------
    use_rgb: bool = False
    # key of image_encoder.IMAGE_ENCODERS: "small_cnn" (trained from scratch; "cnn" is its old
    # name) or "dinov2" (AG-Pose's frozen DINOv2 + a trainable 1x1 conv, docs/dinov2.md)
    image_encoder: str = "small_cnn"
    image_size: int = 224
    image_feature_dim: int = 128  # channels of the per-point image features
    cnn_widths: tuple[int, ...] = (32, 64, 128)  # small CNN, one stride-2 stage per entry
    # frozen DINOv2 (image_encoder="dinov2"): the weights (a model.safetensors file, a folder with
    # it and config.json, or an official dinov2_*_pretrain.pth; never a random init), which
    # released model they must be (DINOV2_VARIANTS; "file": whatever the file's config says), and
    # their sha256, which training records and the model builder checks when it is set
    dinov2_weights: str = ""
    dinov2_variant: str = "vits14"
    dinov2_sha256: str = ""
    # --- PointNet++ MSG (docs/architecture.md §2) ------------------------------------------------
    sa_centers: tuple[int, ...] = SA_CENTERS
    sa_radii: tuple[tuple[float, ...], ...] = SA_RADII
    sa_nsamples: tuple[int, ...] = SA_NSAMPLES
    sa_mlps: tuple[tuple[int, ...], ...] = SA_MLPS
    fp_mlps: tuple[tuple[int, ...], ...] = FP_MLPS
    fps_skip_small_norm: bool = False  # CUDA-kernel quirk (§2), off by default
    bn_momentum: float = 0.9  # Flax convention (PyTorch 0.1)
    # --- attention --------------------------------------------------------------------------
    num_heads: int = 4
    ffn_dim: int | None = None  # None -> D (AG-Pose ratio 1)
    pe_hidden: int = 128
    xyz_scale: float = 10.0  # metres -> decimetres at the input of every xyz MLP (layers.py)
    head_init_scale: float = 0.01  # initial output scale of the coordinate / NOCS heads
    num_encoder_layers: int = 2
    num_decoder_layers: int = 2
    attention_impl: str = "auto"  # attention.IMPLEMENTATIONS
    # "bfloat16": every dense product with bfloat16 operands and float32 accumulation (opt-in,
    # AMX / tensor cores; docs/performance.md has its speed and accuracy effect)
    matmul_dtype: str = "float32"
    # --- keypoint-based progressive completion ----------------------------------------------
    completion: str = "progressive"  # COMPLETION_STRATEGIES
    selection: bool = True  # score + top-k; False: C_kpt = concat(C_miss, C_vis)
    num_missing: int = 64
    num_visible: int = 32
    num_keypoints: int = 64
    points_per_keypoint: int = 16
    dense_completion: bool = True
    coarse_hidden: int = 512
    # std (m) of the initial C_miss around the centroid: distinct starting points, so the
    # Chamfer loss does not start from one collapsed cluster
    coarse_init_spread: float = 0.05
    score_hidden: int = 128
    # --- geometric relation encoding --------------------------------------------------------
    relation_encoding: bool = True
    relation_neighbors: tuple[int, ...] = (16, 32)  # one GRE layer per entry
    relation_consistency: bool = True  # L_geo on/off (loss side)
    # --- pose -------------------------------------------------------------------------------
    nocs_head: str = "regression"  # NOCS_HEADS
    nocs_bins: int = 64
    nocs_hidden: int = 256
    size_from: str = "nocs"  # SIZE_SOURCES; measured against the others: docs/evaluation.md

    def __post_init__(self):
        _check_choice("completion", self.completion, COMPLETION_STRATEGIES)
        _check_choice("nocs_head", self.nocs_head, NOCS_HEADS)
        _check_choice("size_from", self.size_from, SIZE_SOURCES)
        _check_choice("matmul_dtype", self.matmul_dtype, MATMUL_DTYPES)
        _check_backbone(self)
        if self.feature_dim % self.num_heads:
            raise ValueError(
                f"feature_dim={self.feature_dim} not divisible by num_heads={self.num_heads}"
            )
        n_cand = self.num_missing + self.num_visible
        if self.completion == "pointr" and (self.num_visible != 0 or self.selection):
            raise ValueError(
                "completion='pointr' has no visible candidates and no selection: set "
                f"num_visible=0, selection=False (got {self.num_visible}, {self.selection})"
            )
        if self.completion != "static_query":
            if self.selection and n_cand < self.num_keypoints:
                raise ValueError(
                    f"num_missing + num_visible = {n_cand} < num_keypoints={self.num_keypoints}"
                )
            if not self.selection and n_cand != self.num_keypoints:
                raise ValueError(
                    "without selection num_missing + num_visible must equal num_keypoints, got "
                    f"{n_cand} vs {self.num_keypoints}"
                )
        if self.num_visible > self.num_points:
            raise ValueError(f"num_visible={self.num_visible} > num_points={self.num_points}")

    @property
    def num_candidates(self) -> int:
        return self.num_missing + self.num_visible


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def _check_backbone(config) -> None:
    """The checks of the fields ``ComPoseConfig`` and ``AgPoseConfig`` share: the frozen DINOv2
    image branch, the PointNet++ levels (one entry per SA level, one radius per scale) and SA
    centres within the input points."""
    if config.use_rgb and config.image_encoder == "dinov2":
        _check_choice("dinov2_variant", config.dinov2_variant, DINOV2_VARIANTS)
        if config.image_size % DINOV2_PATCH:
            raise ValueError(
                f"image_encoder='dinov2' needs image_size a multiple of the patch size "
                f"{DINOV2_PATCH} (224 gives AG-Pose's 16 x 16 grid), got {config.image_size}"
            )
    n_levels = len(config.sa_centers)
    for name in ("sa_radii", "sa_mlps", "fp_mlps"):
        if len(getattr(config, name)) != n_levels:
            raise ValueError(
                f"{name} needs one entry per SA level ({n_levels}), got {getattr(config, name)!r}"
            )
    if any(len(r) != len(config.sa_nsamples) for r in config.sa_radii):
        raise ValueError(
            f"each sa_radii entry needs {len(config.sa_nsamples)} radii, got {config.sa_radii!r}"
        )
    if max(config.sa_centers) > config.num_points:
        raise ValueError(f"sa_centers {config.sa_centers} exceed num_points={config.num_points}")


def rgbd_config(**overrides) -> ComPoseConfig:
    """The RGB-D network: D = 256, small CNN image encoder trained from scratch."""
    return ComPoseConfig(**{"use_rgb": True, "feature_dim": 256, **overrides})


def tiny_config(**overrides) -> ComPoseConfig:
    """Small widths for tests: N=128 points, D=32, fewer SA centres; same structure."""
    base = dict(
        _TINY_SHARED,
        feature_dim=32,
        pe_hidden=32,
        num_missing=32,
        num_visible=16,
        num_keypoints=32,
        points_per_keypoint=8,
        coarse_hidden=64,
        score_hidden=32,
        relation_neighbors=(8, 16),
        nocs_hidden=64,
        nocs_bins=16,
    )
    base.update(overrides)
    return ComPoseConfig(**base)


ABLATIONS = (
    "static_query",  # Tab. progressive, row 1
    "pointr",  # row 2: N_miss = N_kpt, N_vis = 0, no selection, no C_miss constraint
    "adapointr",  # row 3: selection without score supervision, no C_miss constraint
    "no_selection",  # row 5: progressive, N_miss = N_kpt, N_vis = 0
    "half_visible",  # row 6: progressive, no selection, N_miss = N_vis = N_kpt / 2
    "partial_instance",  # Tab. completion, row 1: reconstruct the observed points only
    "no_dense",  # Tab. completion, row 3
    "no_relation_encoding",  # Tab. geometric relation, row 1 (also no consistency)
    "no_consistency",  # Tab. geometric relation, row 2
)


def ablation_config(base: ComPoseConfig, name: str) -> ComPoseConfig:
    """The ``base`` configuration changed to one row of the paper's ablation tables."""
    _check_choice("name", name, ABLATIONS)
    k = base.num_keypoints
    rep = dataclasses.replace
    if name == "static_query":
        return rep(base, completion="static_query")
    if name == "pointr":
        return rep(base, completion="pointr", num_missing=k, num_visible=0, selection=False)
    if name == "adapointr":
        return rep(base, completion="adapointr")
    if name == "no_selection":
        return rep(base, num_missing=k, num_visible=0, selection=False)
    if name == "half_visible":
        return rep(base, num_missing=k // 2, num_visible=k - k // 2, selection=False)
    if name == "partial_instance":
        return rep(base, completion="partial_instance")
    if name == "no_dense":
        return rep(base, dense_completion=False)
    if name == "no_relation_encoding":
        return rep(base, relation_encoding=False, relation_consistency=False)
    return rep(base, relation_consistency=False)
