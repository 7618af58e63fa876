"""Export procedural frames in the CAMERA25 layout (architecture.md §9).

Written under ``root``: ``camera/<split>/<scene:05d>/<frame:04d>_{color,depth,mask,coord}.png``,
``_meta.txt`` and DPDN-style ``_label.pkl``; ``camera_full_depths/<split>/<scene>/<frame>_composed.png``;
``camera/<split>_list.txt``; ``obj_models/camera_<split>.pkl`` (model id -> (P, 3) points); for
val frames with ``with_detections`` also AG-Pose-format ``segmentation_results/CAMERA25/
results_val_<scene>_<frame>.pkl`` whose "predictions" are the GT masks (score 1).
``_depth.png`` uses CAMERA's 3-channel encoding and ``_composed.png`` plain uint16 mm, so a
reader sees both encodings. Model ids are ``proc_<category>_<instance id>``.
"""

import os
import pickle

import numpy as np

from compose_jax.data._constants import SHAPENET_SYNSETS
from compose_jax.data.nocs_io import BACKGROUND_ID, encode_coord, encode_depth_3ch, write_png
from compose_jax.data.procedural import cached_model_points
from compose_jax.data.sample import mask_bbox


def model_id(category, instance_id):
    return f"proc_{int(category)}_{int(instance_id):06d}"


def _labels(frame, handle_vis):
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


def write_camera_frame(frame, root, split, scene, index):
    """Write one ``scenes.Frame`` (rendered with colour) as CAMERA25 files; returns the labels."""
    if frame.color is None:
        raise ValueError("frame: expected a frame rendered with colour (frame.color is None)")
    prefix = os.path.join(root, "camera", split, f"{scene:05d}", f"{index:04d}")
    insts, labels = _labels(frame, None)
    write_png(prefix + "_color.png", frame.color)
    write_png(prefix + "_depth.png", encode_depth_3ch(frame.depth))
    composed = os.path.join(
        root, "camera_full_depths", split, f"{scene:05d}", f"{index:04d}_composed.png"
    )
    write_png(composed, np.round(frame.depth * 1000).astype(np.uint16))
    mask = np.where(frame.mask > 0, frame.mask, BACKGROUND_ID).astype(np.uint8)
    write_png(prefix + "_mask.png", np.repeat(mask[..., None], 3, -1))
    write_png(prefix + "_coord.png", encode_coord(frame.coord, frame.mask > 0))
    with open(prefix + "_meta.txt", "w") as f:
        for i in frame.instances:
            f.write(
                f"{i.mask_id} {i.category + 1} {SHAPENET_SYNSETS[i.category]} "
                f"{model_id(i.category, i.shape.instance_id)}\n"
            )
    with open(prefix + "_label.pkl", "wb") as f:
        pickle.dump(labels, f)
    return insts, labels


def _detections(frame, insts, labels, split, scene, index):
    masks = (
        np.stack([frame.mask == i.mask_id for i in insts], -1)
        if insts
        else np.zeros(frame.mask.shape + (0,), bool)
    )
    return {
        "image_path": f"data/camera/{split}/{scene:05d}/{index:04d}",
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


def export_camera25(
    dataset,
    root,
    num_frames,
    *,
    split="train",
    frames_per_scene=10,
    with_detections=False,
    progress=None,
):
    """Render ``num_frames`` frames of a ``ProceduralDataset`` and write them as CAMERA25.

    Args:
      dataset: ``ProceduralDataset`` (its image size and intrinsics are used).
      root: output data folder (the peers' ``data/``).
      num_frames: frames 0..num_frames-1 of the dataset.
      split: CAMERA split name to write ("train" or "val").
      frames_per_scene: frames per ``<scene:05d>`` folder.
      with_detections: also write AG-Pose-format segmentation results (GT masks, score 1).
      progress: optional callable(n) called after each frame.
    Returns:
      list of the written prefixes (relative to ``root/camera``).
    """
    if split not in ("train", "val"):
        raise ValueError(f"split: expected 'train' or 'val' (CAMERA25 splits), got {split!r}")
    models, prefixes = {}, []
    for n in range(int(num_frames)):
        scene, index = divmod(n, frames_per_scene)
        frame = dataset.frame(n, with_color=True)
        insts, labels = write_camera_frame(frame, root, split, scene, index)
        for i in frame.instances:
            models[model_id(i.category, i.shape.instance_id)] = cached_model_points(
                i.category, i.shape.instance_id, dataset.num_model_points
            ).astype(np.float64)
        if with_detections:
            path = os.path.join(
                root,
                "segmentation_results",
                "CAMERA25",
                f"results_{split}_{scene:05d}_{index:04d}.pkl",
            )
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "wb") as f:
                pickle.dump(_detections(frame, insts, labels, split, scene, index), f)
        prefixes.append(f"{split}/{scene:05d}/{index:04d}")
        if progress is not None:
            progress(1)
    with open(os.path.join(root, "camera", f"{split}_list.txt"), "w") as f:
        f.write("\n".join(prefixes) + "\n")
    os.makedirs(os.path.join(root, "obj_models"), exist_ok=True)
    with open(os.path.join(root, "obj_models", f"camera_{split}.pkl"), "wb") as f:
        pickle.dump(models, f)
    return prefixes
