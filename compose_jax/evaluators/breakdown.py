"""Where the pose errors come from: per-instance errors and the tables that explain an AP column.

The NOCS APs (``nocs.NocsEvaluator``) say how often a pose passes; they do not say why the others
fail. With ground-truth masks as the detections (the procedural and mesh test splits), every
prediction belongs to one known instance, so its errors can be read directly and set against what
is known about the instance: how much of it the camera saw, its category, its shape. This module
holds that per-instance view (host-side numpy, no network):

- ``InstanceRecord``: one prediction with its GT instance: rotation error (degrees, with the
  evaluator's symmetry rule: the y-axis angle for a symmetric class or a mug whose handle is
  hidden), translation error (cm), relative size error, the instance's visible fraction
  (``data.visibility``: mask pixels over the pixels of the object rendered alone), whether it
  touches the image border, its shape id and shape descriptors (``data.shape_descriptors``).
- ``breakdown_markdown``: per category, instance-level pass rates at the four pose thresholds
  and the median errors; for each pose column, the share of failures that are rotation-only,
  translation-only or both; the same pass rates per visible-fraction bucket; and, per category,
  the rank correlation of the errors with each shape descriptor.

Instance-level pass rates are not the APs: an AP also ranks by score, interpolates precision
and counts the GT instances that got no prediction (16 or fewer valid pixels) as misses; the pass
rates count only the instances that were predicted.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from compose_jax.evaluators._matching import pose_errors

# the four pose columns of the NOCS table: (name, degrees, cm)
POSE_COLUMNS = (("5°2cm", 5.0, 2.0), ("5°5cm", 5.0, 5.0), ("10°2cm", 10.0, 2.0),
                ("10°5cm", 10.0, 5.0))  # fmt: skip
# visible-fraction buckets (lower edges inclusive, the last upper edge inclusive)
VISIBLE_BUCKETS = (0.0, 0.25, 0.5, 0.75, 0.9, 1.0)
MIN_FOR_CORRELATION = 5


class InstanceRecord(NamedTuple):
    """One prediction matched to its GT instance (GT-mask sources)."""

    frame: str  # result pickle name
    category: str
    shape_id: int  # the shape instance id (procedural) or the mesh's id (mesh folders); -1 unknown
    rot_deg: float
    trans_cm: float
    size_err: float  # |‖size_pred‖ - ‖size_gt‖| / ‖size_gt‖ (metric box diagonals)
    visible: float  # NaN where unknown
    border: bool
    descriptors: dict[str, float]

    def to_json(self) -> str:
        d = self._asdict()
        d["visible"] = None if math.isnan(d["visible"]) else d["visible"]
        d["descriptors"] = {k: (None if v != v else v) for k, v in d["descriptors"].items()}
        return json.dumps(d, allow_nan=False)

    @classmethod
    def from_json(cls, line: str) -> InstanceRecord:
        d = json.loads(line)
        d["visible"] = float("nan") if d["visible"] is None else float(d["visible"])
        d["descriptors"] = {k: float("nan") if v is None else float(v)
                            for k, v in d["descriptors"].items()}  # fmt: skip
        return cls(**d)


def _scale(rt: np.ndarray) -> float:
    return float(np.cbrt(np.linalg.det(np.asarray(rt, np.float64)[:3, :3])))


def instance_errors(pred_rt: np.ndarray, pred_scale_unit: np.ndarray, gt_rt: np.ndarray,
                    gt_scale_unit: np.ndarray, symmetric: bool) -> tuple[float, float, float]:  # fmt: skip
    """(rotation error in degrees, translation error in cm, relative size error) of one pair.

    The rotation and translation errors are the evaluator's own (``_matching.pose_errors``, in
    float64, arccos clipped on both branches): the angle between the y axes for a symmetric GT,
    the geodesic angle otherwise. The
    size error compares the metric box diagonals ``s · ‖unit scale‖``.

    Args:
      pred_rt: (4, 4) predicted similarity transform ``[s R | t]``.
      pred_scale_unit: (3,) predicted box extents in the unit frame (the pickles' scales).
      gt_rt: (4, 4) GT similarity transform.
      gt_scale_unit: (3,) GT box extents in the unit frame.
      symmetric: the GT counts as y-symmetric.
    """
    pred = np.asarray(pred_rt, np.float64)[None]
    gt = np.asarray(gt_rt, np.float64)[None]
    rot, trans = pose_errors(pred, gt, np.array([bool(symmetric)]), arccos_clip="both")[0, 0]
    d1 = _scale(pred_rt) * float(np.linalg.norm(pred_scale_unit))
    d2 = _scale(gt_rt) * float(np.linalg.norm(gt_scale_unit))
    return float(rot), float(trans), abs(d1 - d2) / d2 if d2 > 0 else float("nan")


def frame_records(name: str, result: Mapping[str, np.ndarray], inputs: Sequence[Mapping[str, Any]],
                  *, class_names: Sequence[str], symmetric_classes: Iterable[str],
                  mug_rule: bool) -> list[InstanceRecord]:  # fmt: skip
    """The records of one result dict (1-based class ids) whose prediction ``i`` is
    ``inputs[i]`` and carries ``gt_index`` (GT-mask sources); inputs without one are left out.

    Optional input keys: ``visible`` (float), ``border`` (bool), ``shape_id`` (int),
    ``descriptors`` (dict of floats)."""
    symmetric_classes = set(symmetric_classes)
    out = []
    for i, x in enumerate(inputs):
        if "gt_index" not in x:
            continue
        j = int(x["gt_index"])
        cls = class_names[int(result["gt_class_ids"][j]) - 1]
        sym = cls in symmetric_classes or (
            mug_rule and cls == "mug" and int(result["gt_handle_visibility"][j]) == 0
        )
        rot, trans, size = instance_errors(result["pred_RTs"][i], result["pred_scales"][i],
                                           result["gt_RTs"][j], result["gt_scales"][j], sym)  # fmt: skip
        out.append(InstanceRecord(
            frame=name, category=cls, shape_id=int(x.get("shape_id", -1)), rot_deg=rot,
            trans_cm=trans, size_err=size, visible=float(x.get("visible", float("nan"))),
            border=bool(x.get("border", False)),
            descriptors={k: float(v) for k, v in dict(x.get("descriptors", {})).items()},
        ))  # fmt: skip
    return out


def write_records(records: Iterable[InstanceRecord], path: str) -> None:
    """One JSON object per line."""
    with open(path, "w") as f:
        for r in records:
            f.write(r.to_json() + "\n")


def read_records(path: str) -> list[InstanceRecord]:
    with open(path) as f:
        return [InstanceRecord.from_json(line) for line in f if line.strip()]


def _passes(records: Sequence[InstanceRecord], deg: float, cm: float) -> np.ndarray:
    rot = np.array([r.rot_deg for r in records], np.float64)
    trans = np.array([r.trans_cm for r in records], np.float64)
    return (rot <= deg) & (trans <= cm)


def pass_rates(records: Sequence[InstanceRecord]) -> dict[str, float]:
    """% of the records passing each pose column (NaN for no records)."""
    if not records:
        return {c: float("nan") for c, _, _ in POSE_COLUMNS}
    return {c: 100.0 * float(_passes(records, d, m).mean()) for c, d, m in POSE_COLUMNS}


def failure_causes(records: Sequence[InstanceRecord]) -> dict[str, dict[str, float]]:
    """Per pose column, of the records failing it: % rotation only, translation only, both;
    plus ``failures`` (their number)."""
    rot = np.array([r.rot_deg for r in records], np.float64)
    trans = np.array([r.trans_cm for r in records], np.float64)
    out = {}
    for c, d, m in POSE_COLUMNS:
        bad_r, bad_t = rot > d, trans > m
        fail = bad_r | bad_t
        n = int(fail.sum())

        def share(k, n=n):
            return 100.0 * int(k.sum()) / n if n else float("nan")

        out[c] = {"failures": n, "rotation_only": share(bad_r & ~bad_t),
                  "translation_only": share(bad_t & ~bad_r), "both": share(bad_r & bad_t)}  # fmt: skip
    return out


def _rank(v: np.ndarray) -> np.ndarray:
    order = np.argsort(v, kind="stable")
    ranks = np.empty(len(v), np.float64)
    ranks[order] = np.arange(len(v), dtype=np.float64)
    for value in np.unique(v):  # average ranks of ties
        tie = v == value
        if tie.sum() > 1:
            ranks[tie] = ranks[tie].mean()
    return ranks


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN pairs dropped; NaN when fewer
    than ``MIN_FOR_CORRELATION`` pairs remain or either side is constant."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    if len(x) < MIN_FOR_CORRELATION or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    rx, ry = _rank(x), _rank(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    return float(rx @ ry / math.sqrt(float(rx @ rx) * float(ry @ ry)))


def _fmt(v: float, digits: int = 1) -> str:
    return "–" if v != v else f"{v:.{digits}f}"


def _rate_row(label: str, records: Sequence[InstanceRecord]) -> str:
    rates = pass_rates(records)
    rot = np.median([r.rot_deg for r in records]) if records else float("nan")
    trans = np.median([r.trans_cm for r in records]) if records else float("nan")
    return (f"| {label} | {len(records)} | " + " | ".join(_fmt(rates[c]) for c, _, _ in POSE_COLUMNS)
            + f" | {_fmt(float(rot))} | {_fmt(float(trans), 2)} |")  # fmt: skip


def breakdown_markdown(records: Sequence[InstanceRecord], title: str = "") -> str:
    """The tables of the module docstring, as markdown (empty tables say so)."""
    cols = " | ".join(c for c, _, _ in POSE_COLUMNS)
    head = (f"| {{}} | n | {cols} | median rot (°) | median trans (cm) |\n"
            "|---|---:|---:|---:|---:|---:|---:|---:|")  # fmt: skip
    lines = [f"### Per instance{': ' + title if title else ''}", "",
             "Instance-level pass rates (%), GT masks; not the APs.", "",
             head.format("category")]  # fmt: skip
    cats = sorted({r.category for r in records})
    for c in cats:
        lines.append(_rate_row(c, [r for r in records if r.category == c]))
    lines.append(_rate_row("**all**", list(records)))
    lines += ["", "Failures by cause (% of the instances failing the column):", "",
              "| column | failures | rotation only | translation only | both |",
              "|---|---:|---:|---:|---:|"]  # fmt: skip
    for c, f in failure_causes(records).items():
        lines.append(f"| {c} | {f['failures']} | {_fmt(f['rotation_only'])} | "
                     f"{_fmt(f['translation_only'])} | {_fmt(f['both'])} |")  # fmt: skip
    vis = [r for r in records if r.visible == r.visible]
    if vis:
        lines += ["", "By visible fraction v (mask pixels / silhouette alone, before OccAug):",
                  "", head.format("v")]  # fmt: skip
        edges = VISIBLE_BUCKETS
        for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
            last = k == len(edges) - 2
            sel = [
                r for r in vis if lo <= r.visible and (r.visible <= hi if last else r.visible < hi)
            ]
            lines.append(_rate_row(f"{lo:.2f}-{hi:.2f}", sel))
        border = [r for r in vis if r.border]
        if border:
            lines.append(_rate_row("touching the border", border))
    names = sorted({k for r in records for k in r.descriptors})
    if names:
        lines += ["", "Shape descriptors: Spearman rank correlation with the rotation / "
                  "translation error, per category (– : fewer than "
                  f"{MIN_FOR_CORRELATION} instances or a constant descriptor):", "",
                  "| category | n | " + " | ".join(names) + " |",
                  "|---|---:|" + "---:|" * len(names)]  # fmt: skip
        for c in cats:
            sel = [r for r in records if r.category == c]
            cells = []
            for name in names:
                d = [r.descriptors.get(name, float("nan")) for r in sel]
                rho_r = spearman(d, [r.rot_deg for r in sel])
                rho_t = spearman(d, [r.trans_cm for r in sel])
                cells.append(f"{_fmt(rho_r, 2)} / {_fmt(rho_t, 2)}")
            lines.append(f"| {c} | {len(sel)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
