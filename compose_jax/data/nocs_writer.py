"""Export procedural frames in the CAMERA25 (or REAL275) layout (docs/architecture.md §9).

Written under ``root``: ``camera/<split>/<scene:05d>/<frame:04d>_{color,depth,mask,coord}.png``,
``_meta.txt`` and DPDN-style ``_label.pkl``; ``camera_full_depths/<split>/<scene>/<frame>_composed.png``;
``camera/<split>_list.txt``; ``obj_models/camera_<split>.pkl`` (model id -> (P, 3) points); for
val frames with ``with_detections`` also AG-Pose-format ``segmentation_results/CAMERA25/
results_val_<scene>_<frame>.pkl`` whose "predictions" are the GT masks (score 1).
``_depth.png`` uses CAMERA's 3-channel encoding and ``_composed.png`` plain uint16 mm, so a
reader sees both encodings. Model ids are ``proc_<category>_<instance id>``. The REAL275 variant
(``source="real"``) writes ``real/<split>/scene_<k>/<frame>_*`` with uint16 ``_depth.png``,
3-token meta lines and ``obj_models/real_<split>.pkl``.
"""

import os
import pickle

import numpy as np

from compose_jax.data._constants import SHAPENET_SYNSETS
from compose_jax.data.nocs_io import BACKGROUND_ID, encode_coord, encode_depth_3ch, write_png
from compose_jax.data.sample import mask_bbox


def model_id(category, instance_id):
    return f"proc_{int(category)}_{int(instance_id):06d}"


def _labels(frame):
    insts = [i for i in frame.instances if np.any(frame.mask == i.mask_id)]
    n = len(insts)
    sizes = np.array([i.size / i.scale for i in insts]).reshape(n, 3)
    rt = np.tile(np.eye(4), (n, 1, 1))
    for j, i in enumerate(insts):
        rt[j, :3, :3] = i.scale * i.rotation
        rt[j, :3, 3] = i.translation
    labels = {
        "class_ids": np.array([i.category + 1 for i in insts], np.int64),
        "bboxes": np.array([mask_bbox(frame.mask == i.mask_id) for i in insts]).reshape(n, 4),
        "scales": np.array([i.scale for i in insts], np.float64),
        "sizes": sizes,
        "rotations": np.array([i.rotation for i in insts]).reshape(n, 3, 3),
        "translations": np.array([i.translation for i in insts]).reshape(n, 3),
        "instance_ids": [int(i.mask_id) for i in insts],
        "model_list": [model_id(i.category, i.shape.instance_id) for i in insts],
        "poses": rt,
        "handle_visibility": np.array([int(i.handle_visible) for i in insts], np.int64),
    }
    return insts, labels


def _scene_name(source, scene):
    return f"{scene:05d}" if source == "camera" else f"scene_{scene + 1}"


def write_nocs_frame(frame, root, split, scene, index, *, source="camera"):
    """Write one ``scenes.Frame`` (rendered with colour) in the CAMERA25 ("camera") or REAL275
    ("real") layout; returns (written instances, label dict)."""
    if frame.color is None:
        raise ValueError("frame: expected a frame rendered with colour (frame.color is None)")
    scene_dir = _scene_name(source, scene)
    prefix = os.path.join(root, source, split, scene_dir, f"{index:04d}")
    insts, labels = _labels(frame)
    write_png(prefix + "_color.png", frame.color)
    depth_mm = np.round(frame.depth * 1000).astype(np.uint16)
    if source == "camera":  # raw 3-channel depth + the composed uint16 depth the peers train on
        write_png(prefix + "_depth.png", encode_depth_3ch(frame.depth))
        composed = os.path.join(
            root, "camera_full_depths", split, scene_dir, f"{index:04d}_composed.png"
        )
        write_png(composed, depth_mm)
    else:
        write_png(prefix + "_depth.png", depth_mm)
    mask = np.where(frame.mask > 0, frame.mask, BACKGROUND_ID).astype(np.uint8)
    write_png(prefix + "_mask.png", np.repeat(mask[..., None], 3, -1))
    write_png(prefix + "_coord.png", encode_coord(frame.coord, frame.mask > 0))
    with open(prefix + "_meta.txt", "w") as f:
        for i in frame.instances:
            synset = f"{SHAPENET_SYNSETS[i.category]} " if source == "camera" else ""
            f.write(
                f"{i.mask_id} {i.category + 1} {synset}{model_id(i.category, i.shape.instance_id)}\n"
            )
    with open(prefix + "_label.pkl", "wb") as f:
        pickle.dump(labels, f)
    return insts, labels


def _detections(frame, insts, labels, image_path):
    masks = (
        np.stack([frame.mask == i.mask_id for i in insts], -1)
        if insts
        else np.zeros(frame.mask.shape + (0,), bool)
    )
    return {
        "image_path": image_path,
        "gt_class_ids": labels["class_ids"],
        "gt_bboxes": labels["bboxes"],
        "gt_RTs": labels["poses"],
        "gt_scales": labels["sizes"],
        "gt_handle_visibility": labels["handle_visibility"],
        "pred_class_ids": labels["class_ids"].copy(),
        "pred_bboxes": labels["bboxes"].copy(),
        "pred_scores": np.ones(len(insts), np.float32),
        "pred_masks": masks,
    }


def export_nocs(
    dataset,
    root,
    num_frames,
    *,
    source="camera",
    split="train",
    frames_per_scene=10,
    with_detections=False,
    progress=None,
):
    """Render ``num_frames`` frames of a ``ProceduralDataset`` and write them in a NOCS layout.

    Args:
      dataset: ``ProceduralDataset`` (its image size and intrinsics are used; pick
        ``intrinsics="real275"`` for a REAL275-like export).
      root: output data folder (the peers' ``data/``).
      num_frames: frames 0..num_frames-1 of the dataset.
      source: "camera" (CAMERA25 layout, splits train / val) or "real" (REAL275, train / test).
      split: split name to write.
      frames_per_scene: frames per scene folder.
      with_detections: also write AG-Pose-format segmentation results (GT masks, score 1).
      progress: optional callable(n) called after each frame.
    Returns:
      list of the written prefixes (relative to ``root/<source>``).
    """
    allowed = {"camera": ("train", "val"), "real": ("train", "test")}
    if source not in allowed:
        raise ValueError(f"source: expected 'camera' or 'real', got {source!r}")
    if split not in allowed[source]:
        raise ValueError(f"split: expected one of {allowed[source]} for {source}, got {split!r}")
    models, prefixes = {}, []
    results_dir = os.path.join(
        root, "segmentation_results", "CAMERA25" if source == "camera" else "REAL275"
    )
    for n in range(int(num_frames)):
        scene, index = divmod(n, frames_per_scene)
        frame = dataset.frame(n, with_color=True)
        insts, labels = write_nocs_frame(frame, root, split, scene, index, source=source)
        for i in frame.instances:
            models[model_id(i.category, i.shape.instance_id)] = dataset.model_points(
                i.shape
            ).astype(np.float64)
        rel = f"{split}/{_scene_name(source, scene)}/{index:04d}"
        if with_detections:
            name = f"results_{split}_{_scene_name(source, scene)}_{index:04d}.pkl"
            os.makedirs(results_dir, exist_ok=True)
            with open(os.path.join(results_dir, name), "wb") as f:
                pickle.dump(_detections(frame, insts, labels, f"data/{source}/{rel}"), f)
        prefixes.append(rel)
        if progress is not None:
            progress(1)
    with open(os.path.join(root, source, f"{split}_list.txt"), "w") as f:
        f.write("\n".join(prefixes) + "\n")
    os.makedirs(os.path.join(root, "obj_models"), exist_ok=True)
    with open(os.path.join(root, "obj_models", f"{source}_{split}.pkl"), "wb") as f:
        pickle.dump(models, f)
    return prefixes


def export_camera25(dataset, root, num_frames, *, split="train", **kwargs):
    """``export_nocs`` in the CAMERA25 layout (splits "train" / "val")."""
    return export_nocs(dataset, root, num_frames, source="camera", split=split, **kwargs)
