"""The NOCS-family "3-D IoU" in its two definitions (nocs_eval.md §3.1, §3.2).

`legacy` is the published definition (hughw19/NOCS_CVPR2019: utils.py `compute_3d_iou_new`, kept
by SPD, Self-DPDN and AG-Pose): min and max are taken over the three coordinates of each corner
(`np.amax(bbox_3d, axis=0)` on a 3 x 8 array), so each box becomes an 8-dimensional interval.
`aabb` takes them over the eight corners per camera axis: the IoU of the camera-axis-aligned
boxes (AG-Pose's "CATRE" IoU, Leeiieeo/AG-Pose: utils/CATRE_evaluation_utils.py).
"""

from __future__ import annotations

import math

import numpy as np

IOU_MODES = ("legacy", "aabb")
NUM_SYMMETRY_STEPS = 20

# Corner sign order of the published `get_3d_bbox`; with the legacy IoU each corner is its own
# interval dimension, so this order is part of the definition.
CORNER_SIGNS = np.array(
    [
        [+1, +1, +1],
        [+1, +1, -1],
        [-1, +1, +1],
        [-1, +1, -1],
        [+1, -1, +1],
        [+1, -1, -1],
        [-1, -1, +1],
        [-1, -1, -1],
    ],
    dtype=np.float64,
)


def check_iou_mode(iou_mode: str) -> str:
    if iou_mode not in IOU_MODES:
        raise ValueError(f"iou_mode must be one of {IOU_MODES}, got {iou_mode!r}")
    return iou_mode


def y_rotations(num_steps: int = NUM_SYMMETRY_STEPS) -> np.ndarray:
    """(num_steps, 4, 4) float64 homogeneous rotations about y by 2*pi*i/num_steps, i = 0.."""
    out = np.zeros((num_steps, 4, 4))
    for i in range(num_steps):
        a = 2 * math.pi * i / float(num_steps)
        out[i] = [[np.cos(a), 0, np.sin(a), 0], [0, 1, 0, 0], [-np.sin(a), 0, np.cos(a), 0],
                  [0, 0, 0, 1]]  # fmt: skip
    return out


def box_corners_camera(rts: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Camera-frame corners `RT @ [±scales/2; 1]` in the published corner order.

    Args:
      rts: (..., 4, 4) float64 `[s R | t; 0 0 0 1]` transforms.
      scales: (..., 3) float64 box extents in the object frame (broadcast against `rts`).

    Returns:
      (..., 3, 8) float64 corners, one column per corner (the published 3 x 8 layout).
    """
    half = np.asarray(scales, dtype=np.float64)[..., None, :] / 2 * CORNER_SIGNS  # (..., 8, 3)
    homog = np.concatenate([np.swapaxes(half, -1, -2), np.ones(half.shape[:-2] + (1, 8))], -2)
    cam = np.asarray(rts, dtype=np.float64) @ homog  # (..., 4, 8)
    return cam[..., :3, :] / cam[..., 3:4, :]


def _intervals(corners: np.ndarray, iou_mode: str) -> tuple[np.ndarray, np.ndarray]:
    axis = -2 if iou_mode == "legacy" else -1  # legacy: over the 3 coordinates of each corner
    return corners.min(axis=axis), corners.max(axis=axis)


def _interval_iou(lo1, hi1, lo2, hi2) -> np.ndarray:
    overlap = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)
    inter = np.where(overlap.min(axis=-1) < 0, 0.0, np.prod(overlap, axis=-1))
    union = np.prod(hi1 - lo1, axis=-1) + np.prod(hi2 - lo2, axis=-1) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return inter / union


def iou_matrix(
    pred_rts: np.ndarray,
    pred_scales: np.ndarray,
    gt_rts: np.ndarray,
    gt_scales: np.ndarray,
    gt_symmetric: np.ndarray,
    *,
    iou_mode: str = "legacy",
) -> np.ndarray:
    """3-D IoU between every prediction and every ground truth of one class in one image.

    For a symmetric GT the prediction's RT is post-multiplied by 20 rotations about its own y
    axis and the result is `max(0, max_i IoU_i)` (§3.2); otherwise only the plain IoU is used.

    Args:
      pred_rts: (P, 4, 4) float prediction transforms.
      pred_scales: (P, 3) float prediction extents.
      gt_rts: (G, 4, 4) float ground-truth transforms.
      gt_scales: (G, 3) float ground-truth extents.
      gt_symmetric: (G,) bool, GT j is y-symmetric (symmetric class, or mug without handle).
      iou_mode: "legacy" (published, default) or "aabb" (camera-axis-aligned boxes).

    Returns:
      (P, G) float32 IoU, as the published code stores it.
    """
    check_iou_mode(iou_mode)
    num_pred, num_gt = len(pred_rts), len(gt_rts)
    if num_pred == 0 or num_gt == 0:
        return np.zeros((num_pred, num_gt), dtype=np.float32)
    rotated = np.asarray(pred_rts, np.float64)[:, None] @ y_rotations()  # (P, 20, 4, 4)
    pred_lo, pred_hi = _intervals(box_corners_camera(rotated, np.asarray(pred_scales)[:, None]),
                                  iou_mode)  # fmt: skip
    gt_lo, gt_hi = _intervals(box_corners_camera(gt_rts, gt_scales), iou_mode)  # (G, D)
    ious = _interval_iou(
        pred_lo[:, :, None], pred_hi[:, :, None], gt_lo[None, None], gt_hi[None, None]
    )  # (P, 20, G) fmt: skip
    symmetric_iou = np.maximum(0.0, ious.max(axis=1))
    out = np.where(np.asarray(gt_symmetric, bool)[None, :], symmetric_iou, ious[:, 0])
    return out.astype(np.float32)
