"""NOCS CAMERA25 / REAL275 reader in the published layout (docs/architecture.md §9).

``root`` is the peers' ``data/`` folder: ``camera/{train,val}``, ``real/{train,test}``,
``camera_full_depths``, ``obj_models``, ``segmentation_results``; lower-case names as in AG-Pose
(``CAMERA`` / ``Real`` are accepted too). Frames are listed in ``<source>/<split>_list.txt``
(one prefix such as ``train/00000/0000`` per line) or found by scanning for ``*_color.png``.
Labels come from the DPDN-style ``<prefix>_label.pkl``; models from the SPD-style
``obj_models/<source>_<split>.pkl``, both loaded with the restricted unpickler.
"""

import dataclasses
import glob
import logging
import os

import numpy as np

from compose_jax.data import nocs_io
from compose_jax.data._constants import (
    CATEGORIES,
    MIN_VALID_PIXELS,
    MUG_ID,
    NOCS_IMAGE_SIZE,
    resolve_intrinsics,
)
from compose_jax.data.depth_fill import fill_depth_holes
from compose_jax.data.label_check import check_class_ids, check_labels
from compose_jax.data.model_check import check_model_points, mug_shift_x
from compose_jax.data.safe_pickle import require_keys, safe_load
from compose_jax.data.sample import (
    backproject,
    check_input_cloud,
    extract_instance,
    frame_samples,
    point_set_surface,
)

LOG = logging.getLogger(__name__)
LABEL_KEYS = ("class_ids", "bboxes", "rotations", "translations", "instance_ids", "model_list")
DETECTION_KEYS = ("pred_class_ids", "pred_bboxes", "pred_scores", "pred_masks")
_READ_ERRORS = (FileNotFoundError, KeyError, ValueError)


def _find_dir(root, *names):
    for n in names:
        if os.path.isdir(os.path.join(root, n)):
            return os.path.join(root, n)
    raise FileNotFoundError(f"{root}: expected one of the folders {list(names)}")


def list_frames(source_dir, split):
    """Frame prefixes of a split: ``<split>_list.txt`` when present, else a folder scan."""
    listing = os.path.join(source_dir, f"{split}_list.txt")
    if os.path.isfile(listing):
        with open(listing) as f:
            return [ln.strip() for ln in f if ln.strip()]
    hits = sorted(glob.glob(os.path.join(source_dir, split, "*", "*_color.png")))
    if not hits:
        raise FileNotFoundError(f"{listing}: no frame list and no */*_color.png under {split}/")
    return [os.path.relpath(h, source_dir)[: -len("_color.png")] for h in hits]


def _load_models(root, source, split, num_points):
    path = os.path.join(root, "obj_models", f"{source}_{split}.pkl")
    models = safe_load(path)
    if not isinstance(models, dict):
        raise ValueError(
            f"{path}: expected a dict model_id -> (P, 3) points, got {type(models).__name__}"
        )
    out = {}
    for name, pts in models.items():
        arr = check_model_points(pts, path, name)
        if len(arr) != num_points:  # deterministic resampling to the requested count
            rng = np.random.default_rng(len(arr))
            arr = arr[rng.choice(len(arr), num_points, replace=len(arr) < num_points)]
        out[name] = arr.astype(np.float32)
    return path, out


@dataclasses.dataclass
class NocsDataset:
    """Per-instance samples of CAMERA25 ("camera") or REAL275 ("real") frames.

    Attributes:
      root: the data folder. source: "camera" | "real". split: "train" | "val" | "test".
      masks: test-time masks of ``detections``: "mrcnn" (segmentation results) or "gt" (label
        instances, score 1; HouseCat6D-style protocol). Training samples always use GT masks.
      use_composed: CAMERA depth from ``camera_full_depths/*_composed.png`` when present.
      mug_shift: "detect" (fix shifted mug models), "error" (raise) or "ignore".
      on_error: "raise", or "skip" a frame whose files are missing / broken (counted as skipped);
        defaults to "skip" for train and "raise" otherwise.
      image_size: (H, W) of the files (640x480 for NOCS; smaller for procedural exports).
      fill_holes: fill missing depth before masking (``depth_fill``: the peers' multi-scale
        fill, which DPDN / AG-Pose apply to every CAMERA25 and REAL275 frame; the training
        configs turn it on with ``data.fill_holes = "auto"``); off by default here.
    """

    root: str
    source: str = "camera"
    split: str = "train"
    num_points: int = 1024
    num_model_points: int = 1024
    crop_size: int = 224
    with_rgb: bool = False
    masks: str = "gt"
    use_composed: bool = True
    augment: bool | None = None
    occlusion: float = 0.0
    seed: int = 0
    mug_shift: str = "detect"
    on_error: str | None = None
    image_size: tuple = NOCS_IMAGE_SIZE
    fill_holes: bool = False
    input_cloud: str = "partial"

    def __post_init__(self):
        check_input_cloud(self.input_cloud, with_rgb=self.with_rgb)
        if self.source not in ("camera", "real"):
            raise ValueError(f"source: expected 'camera' or 'real', got {self.source!r}")
        for name, val, ok in (
            ("masks", self.masks, ("gt", "mrcnn")),
            ("mug_shift", self.mug_shift, ("detect", "error", "ignore")),
            ("on_error", self.on_error, (None, "raise", "skip")),
        ):
            if val not in ok:
                raise ValueError(f"{name}: expected one of {ok}, got {val!r}")
        self.source_dir = _find_dir(
            self.root, self.source, self.source.upper(), self.source.title()
        )
        self.frames = list_frames(self.source_dir, self.split)
        self.model_path, self.models = _load_models(
            self.root, self.source, self.split, self.num_model_points
        )
        self.k = resolve_intrinsics(
            "camera25" if self.source == "camera" else "real275", tuple(self.image_size)
        )
        self._mug_shifts = {}
        self.mug_shifts_applied = 0

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_mug_shifts"} | {"_mug_shifts": {}}

    @property
    def num_items(self):
        return len(self.frames)

    def _depth_path(self, prefix):
        if self.source == "camera" and self.use_composed:
            split, scene, frame = prefix.split("/")[-3:]
            p = os.path.join(self.root, "camera_full_depths", split, scene, f"{frame}_composed.png")
            if os.path.isfile(p):
                return p
        return os.path.join(self.source_dir, prefix + "_depth.png")

    def read_frame(self, index):
        """Files of frame ``index``: dict depth, mask, color (None unless with_rgb), labels, prefix."""
        prefix = self.frames[index]
        base = os.path.join(self.source_dir, prefix)
        labels = safe_load(base + "_label.pkl")
        require_keys(labels, LABEL_KEYS, base + "_label.pkl")
        n = len(labels["class_ids"])
        for key, shape in (("rotations", (n, 3, 3)), ("translations", (n, 3)), ("bboxes", (n, 4))):
            if np.shape(labels[key]) != shape:
                raise ValueError(
                    f"{base}_label.pkl: {key}: expected shape {shape}, got {np.shape(labels[key])}"
                )
        if "sizes" not in labels or ("scales" not in labels and "poses" not in labels):
            raise KeyError(
                f"{base}_label.pkl: expected 'sizes' with 'scales' (train) or 'poses' (test), "
                f"has {sorted(labels)}"
            )
        if np.shape(labels["sizes"]) != (n, 3):
            raise ValueError(
                f"{base}_label.pkl: sizes: expected shape {(n, 3)}, got {np.shape(labels['sizes'])}"
            )
        check_labels(labels, base + "_label.pkl")
        depth = nocs_io.read_depth(self._depth_path(prefix), self.image_size)
        if self.fill_holes:
            depth = fill_depth_holes(depth)
        mask = nocs_io.read_mask(base + "_mask.png", self.image_size)
        color = nocs_io.read_color(base + "_color.png", self.image_size) if self.with_rgb else None
        return {"prefix": prefix, "depth": depth, "mask": mask, "color": color, "labels": labels}

    def _metric_size(self, labels, j, source):
        sizes = np.asarray(labels["sizes"][j], np.float64).reshape(-1)
        if "scales" in labels:
            return float(np.asarray(labels["scales"]).reshape(-1)[j]) * sizes
        if "poses" in labels:  # test labels: unit-norm sizes + sRT
            return (
                np.linalg.norm(np.asarray(labels["poses"][j])[:3, 0])
                * sizes
                / np.linalg.norm(sizes)
            )
        raise KeyError(f"{source}: expected 'scales' or 'poses' to recover metric sizes")

    def _model(self, name, category, points, rot, trans, scale, source):
        if name not in self.models:
            raise KeyError(f"{self.model_path}: no model {name!r} (needed by {source})")
        model = self.models[name]
        if category != MUG_ID or self.mug_shift == "ignore":
            return model
        if name not in self._mug_shifts:
            canon = (points.astype(np.float64) - trans) @ rot / scale
            shift, before, after = mug_shift_x(canon, model)
            if shift and self.mug_shift == "error":
                raise ValueError(
                    f"{self.model_path}: mug model {name!r} is shifted by {shift:+.3f} "
                    f"along x against {source} (overlap {before:.2f}; SPD-style pickle?)"
                )
            if shift:
                LOG.warning(
                    "%s: mug %s shifted by %+.3f (overlap %.2f -> %.2f); corrected",
                    self.model_path,
                    name,
                    shift,
                    before,
                    after,
                )
                self.mug_shifts_applied += 1
            self._mug_shifts[name] = shift
        return model + np.array([self._mug_shifts[name], 0, 0], np.float32)

    def load_item(self, index, epoch=0):
        """(samples, skipped) of frame ``index`` with GT masks (see procedural.py protocol)."""
        try:
            fr = self.read_frame(index)
        except _READ_ERRORS as e:
            if (self.on_error or ("skip" if self.split == "train" else "raise")) == "raise":
                raise
            LOG.warning("skipping frame %s: %s", self.frames[index], e)
            return [], 1
        rng = np.random.default_rng([int(self.seed), 3, int(index), int(epoch), 7])
        augment = (self.split == "train") if self.augment is None else self.augment
        labels, source = fr["labels"], os.path.join(self.source_dir, fr["prefix"] + "_label.pkl")
        hv = np.asarray(labels.get("handle_visibility", np.ones(len(labels["class_ids"]))))

        def labels_of(j):
            def make(ext):
                category = int(labels["class_ids"][j]) - 1
                rot = np.asarray(labels["rotations"][j], np.float64)
                trans = np.asarray(labels["translations"][j], np.float64)
                size = self._metric_size(labels, j, source)
                model = self._model(labels["model_list"][j], category, ext["points"], rot, trans,
                                    np.linalg.norm(size), source)  # fmt: skip
                return dict(category=category, rotation=rot, translation=trans, size=size,
                            model_points=model, surface=point_set_surface(model),
                            handle_visible=bool(hv[j]) if category == MUG_ID else True)  # fmt: skip

            return make

        instances = [(inst_id, labels_of(j)) for j, inst_id in enumerate(labels["instance_ids"])]
        return frame_samples(fr["depth"], fr["mask"], self.k, instances, rng,
                             occlusion=self.occlusion, num_points=self.num_points,
                             crop_size=self.crop_size, augment=augment, input_cloud=self.input_cloud,
                             color=None if self.input_cloud == "complete" else fr["color"])  # fmt: skip

    def detections(self, index):
        """Test-time instance masks of frame ``index`` as an AG-Pose-format result dict.

        ``masks="mrcnn"``: ``segmentation_results/{CAMERA25,REAL275}/results_<split>_<scene>_
        <frame>.pkl`` in AG-Pose's format, or SPD's (``class_ids``, ``rois``, ``scores``,
        ``masks``; converted). ``masks="gt"``: the label instances with score 1.
        """
        if self.masks == "gt":
            return self._gt_detections(index)
        split, scene, frame = self.frames[index].split("/")[-3:]
        folder = "CAMERA25" if self.source == "camera" else "REAL275"
        name = f"results_{split}_{scene}_{frame}.pkl"
        path = os.path.join(self.root, "segmentation_results", folder, name)
        result = safe_load(path)
        if isinstance(result, dict) and "pred_class_ids" not in result and "rois" in result:
            require_keys(result, ("class_ids", "rois", "scores", "masks"), path)
            result = {
                "pred_class_ids": result["class_ids"],
                "pred_bboxes": result["rois"],
                "pred_scores": result["scores"],
                "pred_masks": result["masks"],
            }
        require_keys(result, DETECTION_KEYS, path)
        result["pred_class_ids"] = check_class_ids(
            result["pred_class_ids"], CATEGORIES, path, "pred_class_ids"
        )
        n = len(result["pred_class_ids"])
        want = tuple(self.image_size) + (n,)
        if np.shape(result["pred_masks"]) != want:
            raise ValueError(
                f"{path}: pred_masks: expected shape {want}, got {np.shape(result['pred_masks'])}"
            )
        return result

    def _gt_detections(self, index):
        """The label instances as a result dict (pred_* = gt_*, scores 1)."""
        fr = self.read_frame(index)
        labels, source = fr["labels"], fr["prefix"] + "_label.pkl"
        ids = [int(i) for i in labels["instance_ids"]]
        n = len(ids)
        rts, unit = np.tile(np.eye(4), (n, 1, 1)), np.zeros((n, 3))
        for j in range(n):
            size = self._metric_size(labels, j, source)
            rts[j, :3, :3] = np.linalg.norm(size) * np.asarray(labels["rotations"][j])
            rts[j, :3, 3] = np.asarray(labels["translations"][j])
            unit[j] = size / np.linalg.norm(size)
        masks = np.stack([fr["mask"] == i for i in ids], -1) if ids else None
        class_ids = np.asarray(labels["class_ids"]).astype(np.int64)
        return {
            "gt_class_ids": class_ids,
            "gt_bboxes": np.asarray(labels["bboxes"]),
            "gt_RTs": rts,
            "gt_scales": unit,
            "gt_handle_visibility": np.asarray(labels.get("handle_visibility", np.ones(n))),
            "pred_class_ids": class_ids.copy(),
            "pred_bboxes": np.asarray(labels["bboxes"]).copy(),
            "pred_scores": np.ones(n, np.float32),
            "pred_masks": masks if ids else np.zeros(tuple(self.image_size) + (0,), bool),
        }

    def detection_samples(self, index, epoch=0, *, frame=None):
        """Test inputs from ``detections``: (a list with, per detection, a dict of points,
        category, bbox, score [, rgb, choose] or None when skipped (<= 16 valid pixels), the
        result dict). ``frame``: the ``read_frame(index)`` dict when the caller has it."""
        if self.input_cloud == "complete":
            raise ValueError(
                "input_cloud='complete': detections have no ground-truth pose to place the "
                "complete cloud; evaluate the oracle on GT-mask frames (procedural data)"
            )
        fr = self.read_frame(index) if frame is None else frame
        result = self.detections(index)
        rng = np.random.default_rng([int(self.seed), 4, int(index), int(epoch)])
        out = []
        for j, cls in enumerate(result["pred_class_ids"]):
            mask = np.asarray(result["pred_masks"][..., j], bool)
            ext = extract_instance(
                fr["depth"],
                mask,
                self.k,
                rng,
                occlusion=self.occlusion,
                num_points=self.num_points,
                crop_size=self.crop_size,
                color=fr["color"],
            )
            if ext is not None:
                ext.update(
                    category=np.int32(int(cls) - 1), score=np.float32(result["pred_scores"][j])
                )
            out.append(ext)
        return out, result

    def instance_models(self, index, *, frame=None):
        """The completion targets of the labelled instances of frame ``index`` (label order).

        Returns:
          a list with, per label instance, a dict: ``category`` (0-based), ``rotation`` (3, 3),
          ``translation`` (3,) m, ``size`` (3,) m, ``scale`` (the metric box diagonal),
          ``model_points`` (P, 3) canonical (the mug-shift correction applied as for training
          samples, judged on the instance's masked depth pixels) and ``model_obs`` (P, 3) float32
          = scale · R M + t, camera frame, metres: M_obs, the target CD is measured against.
        """
        fr = self.read_frame(index) if frame is None else frame
        labels = fr["labels"]
        source = os.path.join(self.source_dir, fr["prefix"] + "_label.pkl")
        out = []
        for j, inst_id in enumerate(labels["instance_ids"]):
            category = int(labels["class_ids"][j]) - 1
            rot = np.asarray(labels["rotations"][j], np.float64)
            trans = np.asarray(labels["translations"][j], np.float64)
            size = self._metric_size(labels, j, source)
            scale = float(np.linalg.norm(size))
            name = labels["model_list"][j]
            rows, cols = np.nonzero((fr["mask"] == int(inst_id)) & (fr["depth"] > 0))
            if len(rows) > MIN_VALID_PIXELS or category != MUG_ID or name in self._mug_shifts:
                points = backproject(fr["depth"], rows, cols, self.k)
                model = self._model(name, category, points, rot, trans, scale, source)
            else:  # too few pixels to judge a mug's shift: the file's model
                if name not in self.models:
                    raise KeyError(f"{self.model_path}: no model {name!r} (needed by {source})")
                model = self.models[name]
            obs = scale * np.asarray(model, np.float64) @ rot.T + trans
            out.append(
                dict(category=category, rotation=rot, translation=trans, size=size, scale=scale,
                     model_points=model, model_obs=obs.astype(np.float32))
            )  # fmt: skip
        return out


def observed_nocs(depth, mask, intrinsics, rotation, translation, scale):
    """Canonical coordinates of all masked depth pixels: Rᵀ(p − t)/s.

    Args:
      depth: (H, W) float32 metres, 0 = missing.
      mask: (H, W) bool instance mask.
      intrinsics: (4,) float fx, fy, cx, cy.
      rotation: (3, 3) float; translation: (3,) float metres; scale: float bbox diagonal.
    Returns:
      (P, 3) float64 canonical (NOCS - 0.5) coordinates of the P valid pixels.
    """
    rows, cols = np.nonzero(mask & (depth > 0))
    pts = backproject(depth, rows, cols, intrinsics)
    return (pts - translation) @ rotation / scale
