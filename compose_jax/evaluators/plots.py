"""Pictures: AP-versus-threshold curves and a sheet of examples (matplotlib, Agg backend)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from compose_jax.evaluators._boxes import CORNER_SIGNS  # noqa: E402
from compose_jax.evaluators._metrics import NocsMetrics  # noqa: E402

_AXES = {"iou": ("3-D IoU threshold", 100.0), "rotation": ("rotation error (°)", 1.0),
         "translation": ("translation error (cm)", 1.0)}  # fmt: skip
# Edges between corners that differ in exactly one sign (the 12 box edges).
_EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8)
          if np.sum(CORNER_SIGNS[i] != CORNER_SIGNS[j]) == 1]  # fmt: skip


def plot_ap_curves(metrics: NocsMetrics, path: str | os.PathLike) -> str:
    """One PNG with AP versus IoU, rotation and translation thresholds, a line per class + mean.

    Requires `metrics.curves` (NocsEvaluator(curves=True), the default). Returns the path.
    """
    if not metrics.curves:
        raise ValueError("metrics has no curves; evaluate with curves=True")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, kind in zip(axes, ("iou", "rotation", "translation")):
        curve = metrics.curves[kind]
        label, factor = _AXES[kind]
        for name, ap in zip(metrics.class_names, curve.ap):
            ax.plot(curve.thresholds * factor, ap * 100, label=name, lw=1.2)
        ax.plot(curve.thresholds * factor, curve.mean * 100, "k--", lw=2, label="mean")
        ax.set(
            xlabel=label, ylabel="AP (%)", ylim=(-2, 102), title=f"{kind} ({metrics.iou_mode} IoU)"
        )
        ax.grid(alpha=0.3)
    axes[-1].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return os.fspath(path)


def box_corners(rotation: np.ndarray, translation: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(8, 3) camera-frame corners of a box. rotation (3, 3), translation (3,), size (3,) metres."""
    return (CORNER_SIGNS * np.asarray(size) / 2) @ np.asarray(rotation).T + np.asarray(translation)


def project(points: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(N, 2) pixel (u, v) of camera points (N, 3) with a 3 x 3 intrinsics matrix."""
    uvw = np.asarray(points) @ np.asarray(intrinsics).T
    return uvw[:, :2] / np.maximum(uvw[:, 2:3], 1e-9)


def _draw_box(ax, corners, color, intrinsics=None, label=None):
    pts = project(corners, intrinsics) if intrinsics is not None else corners
    for n, (i, j) in enumerate(_EDGES):
        seg = pts[[i, j]]
        kw = {"label": label} if n == 0 else {}
        if intrinsics is not None:
            ax.plot(seg[:, 0], seg[:, 1], color=color, lw=1.2, **kw)
        else:
            ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=color, lw=1.2, **kw)


def _scatter3d(ax, pts, color, title):
    pts = np.asarray(pts)
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1.5, c=color, depthshade=False)
    ax.set_title(title, fontsize=9)
    ax.set_xticks([]), ax.set_yticks([]), ax.set_zticks([])
    ax.view_init(elev=-70, azim=-90)  # roughly the camera's view (x right, y down, z forward)


def plot_example_sheet(examples: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> str:
    """A sheet with one row per example: input, C_kpt, P_kpt, P_com, predicted and GT boxes.

    Each example is a dict of numpy arrays (camera frame, metres):
      points (N, 3) partial input; c_kpt (K1, 3); p_kpt (K2, 3); p_com (N2, 3);
      pred_rotation (3, 3), pred_translation (3,), pred_size (3,);
      optional gt_rotation / gt_translation / gt_size; optional "title" (str);
      optional rgb (H, W, 3) uint8 or float in [0, 1] with intrinsics (3, 3): the boxes and
      input points are then drawn on the colour image.
    Returns the path.
    """
    if not examples:
        raise ValueError("examples must hold at least one example")
    cols = [("points", "input P", "tab:gray"), ("c_kpt", "C_kpt", "tab:orange"),
            ("p_kpt", "P_kpt", "tab:blue"), ("p_com", "P_com", "tab:green")]  # fmt: skip
    fig = plt.figure(figsize=(3.2 * 5, 3.2 * len(examples)))
    for r, ex in enumerate(examples):
        for c, (key, title, color) in enumerate(cols):
            if key not in ex:
                raise ValueError(f"example {r} lacks {key!r}; has {sorted(ex)}")
            ax = fig.add_subplot(len(examples), 5, r * 5 + c + 1, projection="3d")
            _scatter3d(ax, ex[key], color, f"{ex.get('title', '')} {title}".strip())
        pred = box_corners(ex["pred_rotation"], ex["pred_translation"], ex["pred_size"])
        gt = (box_corners(ex["gt_rotation"], ex["gt_translation"], ex["gt_size"])
              if "gt_rotation" in ex else None)  # fmt: skip
        if ex.get("rgb") is not None and ex.get("intrinsics") is not None:
            ax = fig.add_subplot(len(examples), 5, r * 5 + 5)
            rgb = np.asarray(ex["rgb"])
            ax.imshow(rgb if rgb.dtype == np.uint8 else np.clip(rgb, 0, 1))
            uv = project(ex["points"], ex["intrinsics"])
            ax.scatter(uv[:, 0], uv[:, 1], s=0.5, c="yellow", alpha=0.4)
            k = ex["intrinsics"]
            ax.set_axis_off()
        else:
            ax = fig.add_subplot(len(examples), 5, r * 5 + 5, projection="3d")
            _scatter3d(ax, ex["points"], "tab:gray", "boxes")
            k = None
        if gt is not None:
            _draw_box(ax, gt, "tab:green", k, "GT")
        _draw_box(ax, pred, "tab:red", k, "pred")
        ax.set_title("boxes (red pred, green GT)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return os.fspath(path)
