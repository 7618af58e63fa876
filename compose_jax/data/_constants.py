"""Category tables, intrinsics and split ids shared by every data module (numpy only)."""

import numpy as np

from compose_jax.conventions import HOUSECAT_SYMMETRIC_IDS, NOCS_SYMMETRIC_IDS  # noqa: F401

CATEGORIES = ("bottle", "bowl", "camera", "can", "laptop", "mug")
"""NOCS category names; index = 0-based category id (NOCS files use id + 1)."""

SYMMETRIC_IDS = NOCS_SYMMETRIC_IDS
"""Categories symmetric about the canonical y axis in training: bottle, bowl, can."""

MUG_ID = 5

SHAPENET_SYNSETS = ("02876657", "02880940", "02942699", "02946921", "03642806", "03797390")
"""ShapeNetCore synsets of the six categories (mentian/object-deformnet: preprocess/shape_data.py)."""

CAMERA25_INTRINSICS = (577.5, 577.5, 319.5, 239.5)
"""(fx, fy, cx, cy) of CAMERA25 at 640x480 (Leeiieeo/AG-Pose: provider/nocs_dataset.py)."""

REAL275_INTRINSICS = (591.0125, 590.16775, 322.525, 244.11084)
"""(fx, fy, cx, cy) of REAL275 at 640x480 (same source)."""

NOCS_IMAGE_SIZE = (480, 640)
"""(H, W) of CAMERA25 / REAL275 frames."""

HOUSECAT_CATEGORIES = (
    "box",
    "bottle",
    "can",
    "cup",
    "remote",
    "teapot",
    "cutlery",
    "glass",
    "shoe",
    "tube",
)
HOUSECAT_IMAGE_SIZE = (852, 1096)


def categories_of(dataset: str) -> tuple[str, ...]:
    """The category names of a dataset by its config name (`config.data.dataset`): HouseCat6D's
    ten for "housecat6d", NOCS's six for procedural / camera25 / real275."""
    return HOUSECAT_CATEGORIES if dataset == "housecat6d" else CATEGORIES


SPLITS = {"train": 0, "val": 1, "test": 2, "clutter": 3}
"""Split name -> split id used in the per-sample random seeds ("clutter": the harder procedural
test split, drawn from the test split's shapes, ``clutter.CLUTTER_SPLIT``)."""

MIN_VALID_PIXELS = 16
"""Instances with this many or fewer valid (mask and depth > 0) pixels are skipped (arch. §9)."""

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)

# Mean normalised extents (x, y, z) of the category shape priors (docs/nocs_frame.md);
# the can row is not in the table: a typical can (height / diameter 1.6) is used instead.
PRIOR_EXTENTS = np.array(
    [
        [0.31, 0.91, 0.30],
        [0.69, 0.26, 0.67],
        [0.44, 0.51, 0.74],
        [0.49, 0.74, 0.49],
        [0.58, 0.44, 0.69],
        [0.69, 0.54, 0.48],
    ],
    np.float32,
)

# Metric bounding-box diagonal (metres) range per category used by the procedural scenes; chosen
# around the REAL275 / CAMERA25 object scales.
SCALE_RANGE = np.array(
    [[0.18, 0.34], [0.13, 0.26], [0.12, 0.22], [0.11, 0.20], [0.36, 0.55], [0.11, 0.18]],
    np.float64,
)

BATCH_KEYS = (
    "points",
    "category",
    "rotation",
    "translation",
    "size",
    "scale",
    "model_points",
    "model_obs",
    "handle_visible",
    "bbox",
)
RGB_KEYS = ("rgb", "choose")


def resolve_intrinsics(intrinsics, image_size):
    """Return (fx, fy, cx, cy) float64 for a name or a 4-tuple, rescaled to ``image_size``.

    Args:
      intrinsics: "camera25", "real275" or a sequence (fx, fy, cx, cy) already for image_size.
      image_size: (H, W) of the images; named intrinsics are defined at 640x480 and rescaled.
    """
    if isinstance(intrinsics, str):
        table = {"camera25": CAMERA25_INTRINSICS, "real275": REAL275_INTRINSICS}
        if intrinsics.lower() not in table:
            raise ValueError(
                f"intrinsics: expected 'camera25', 'real275' or 4 numbers, got {intrinsics!r}"
            )
        fx, fy, cx, cy = table[intrinsics.lower()]
        h, w = image_size
        sx, sy = w / NOCS_IMAGE_SIZE[1], h / NOCS_IMAGE_SIZE[0]
        return np.array([fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5])
    k = np.asarray(intrinsics, np.float64).reshape(-1)
    if k.shape != (4,):
        raise ValueError(f"intrinsics: expected (fx, fy, cx, cy), got shape {np.shape(intrinsics)}")
    return k
