"""`NocsMetrics`: the result of a NOCS evaluation, its table and its JSON form."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from compose_jax.evaluators.presets import iou_column_name, pose_column_name

CURVE_KINDS = ("iou", "rotation", "translation")


@dataclasses.dataclass
class Curve:
    """AP versus one threshold. thresholds: (n,) float64; ap: (K, n) float64; mean: (n,)."""

    thresholds: np.ndarray
    ap: np.ndarray
    mean: np.ndarray


@dataclasses.dataclass
class NocsMetrics:
    """APs (fractions in [0, 1], NaN where a class has predictions but no GT).

    Attributes:
      preset / iou_mode / tie_order: how the numbers were computed.
      class_names: (K,) names, row k of every AP array is class id k + 1.
      iou_thresholds: (T,) reported IoU thresholds; iou_ap (K, T); iou_mean (T,).
      pose_thresholds: (Q, 2) reported (degrees, cm) pairs; pose_ap (K, Q); pose_mean (Q,).
      curves: "iou", "rotation" (at 100 cm), "translation" (at 360°) -> Curve; may be empty.
      num_gt, num_pred, num_gated: (K,) int GT count, prediction count, IoU-gate matches.
      num_images: number of image results added.
    """

    preset: str
    iou_mode: str
    tie_order: str
    class_names: tuple[str, ...]
    iou_thresholds: np.ndarray
    iou_ap: np.ndarray
    iou_mean: np.ndarray
    pose_thresholds: np.ndarray
    pose_ap: np.ndarray
    pose_mean: np.ndarray
    curves: dict[str, Curve]
    num_gt: np.ndarray
    num_pred: np.ndarray
    num_gated: np.ndarray
    num_images: int

    @property
    def columns(self) -> list[str]:
        """Column names: 'IoU25', ..., '5°2cm', ..."""
        return [iou_column_name(t) for t in self.iou_thresholds] + [
            pose_column_name(d, c) for d, c in self.pose_thresholds
        ]

    def table(self, *, percent: bool = True) -> dict[str, dict[str, float]]:
        """{row: {column: AP}} with one row per class and a final "mean" row."""
        factor = 100.0 if percent else 1.0
        values = np.concatenate([self.iou_ap, self.pose_ap], axis=1) * factor
        means = np.concatenate([self.iou_mean, self.pose_mean]) * factor
        cols = self.columns
        out = {
            name: dict(zip(cols, map(float, row))) for name, row in zip(self.class_names, values)
        }
        out["mean"] = dict(zip(cols, map(float, means)))
        return out

    def mean(self, column: str) -> float:
        """The mean AP (percent) of one column, e.g. `metrics.mean("5°2cm")`."""
        return self.table()["mean"][column]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; NaN becomes None."""

        def clean(x):
            arr = np.asarray(x, dtype=np.float64)
            return [None if math.isnan(v) else float(v) for v in arr.reshape(-1)]

        return {
            "preset": self.preset,
            "iou_mode": self.iou_mode,
            "tie_order": self.tie_order,
            "class_names": list(self.class_names),
            "columns": self.columns,
            "table_percent": {
                row: {c: (None if math.isnan(v) else v) for c, v in vals.items()}
                for row, vals in self.table().items()
            },
            "iou_thresholds": clean(self.iou_thresholds),
            "pose_thresholds": [clean(p) for p in self.pose_thresholds],
            "iou_ap": [clean(r) for r in self.iou_ap],
            "pose_ap": [clean(r) for r in self.pose_ap],
            "iou_mean": clean(self.iou_mean),
            "pose_mean": clean(self.pose_mean),
            "curves": {
                k: {
                    "thresholds": clean(c.thresholds),
                    "ap": [clean(r) for r in c.ap],
                    "mean": clean(c.mean),
                }  # fmt: skip
                for k, c in self.curves.items()
            },
            "num_gt": [int(v) for v in self.num_gt],
            "num_pred": [int(v) for v in self.num_pred],
            "num_gated": [int(v) for v in self.num_gated],
            "num_images": int(self.num_images),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NocsMetrics:
        """Inverse of `to_dict`."""

        def arr(x):
            return np.array([np.nan if v is None else v for v in np.ravel(np.array(x, object))],
                            dtype=np.float64).reshape(np.shape(np.array(x, object)))  # fmt: skip

        curves = {
            k: Curve(arr(c["thresholds"]), arr(c["ap"]), arr(c["mean"]))
            for k, c in d.get("curves", {}).items()
        }
        return cls(
            preset=d["preset"], iou_mode=d["iou_mode"], tie_order=d["tie_order"],
            class_names=tuple(d["class_names"]), iou_thresholds=arr(d["iou_thresholds"]),
            iou_ap=arr(d["iou_ap"]), iou_mean=arr(d["iou_mean"]),
            pose_thresholds=arr(d["pose_thresholds"]), pose_ap=arr(d["pose_ap"]),
            pose_mean=arr(d["pose_mean"]), curves=curves,
            num_gt=np.asarray(d["num_gt"], int), num_pred=np.asarray(d["num_pred"], int),
            num_gated=np.asarray(d["num_gated"], int), num_images=int(d["num_images"]),
        )  # fmt: skip
