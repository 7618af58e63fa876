"""Writes tests/data/fixtures/stream_1621b23.npz: compact reference data of the default
procedural stream and the test split as the code of commit 1621b23 (before the clutter stream)
rendered them, for test_clutter_stream.py, which checks with tolerances that today's code still
draws the same scenes and samples.

Why not digests: a rendered frame's exact bits depend on the CPU's SIMD code paths (Embree's
ISA kernels for the ray hits, numpy's SIMD transcendental functions, BLAS), so a sha256 of the
frames holds on one x86 machine and fails on another. The summaries below are what a last-bit
difference cannot change and any real change of the stream does: the scene's drawn parameters,
the instance mask, depth in millimetres, colour in 8 x 8 block means and every sample's labels
with its point cloud's centroid and extent.

Run by hand against the old code (the summaries are computed by this file; only
``compose_jax`` comes from the worktree):

    git worktree add /tmp/old_1621b23 1621b23
    PYTHONPATH=/tmp/old_1621b23 python tests/data/make_stream_fixture.py
    git worktree remove /tmp/old_1621b23
"""

from __future__ import annotations

import pathlib
import subprocess
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
FIXTURE = HERE / "fixtures" / "stream_1621b23.npz"
# (split, index, with_rgb): the main job's splits (max_objects 2 in configs/default.py; the
# base config's 4 with RGB), samples from load_item(index, epoch=1)
CASES = (("test", 0, False), ("test", 11, True), ("train", 5, False))
EPOCH = 1
GRID = 4  # the noisy depth is stored at the object pixels and on this pixel grid
BLOCK = 8  # colour: mean of each BLOCK x BLOCK block


def case_name(split, index, rgb):
    return f"{split}_{index}" + ("_rgb" if rgb else "")


def dataset(split, rgb):
    from compose_jax.data import ProceduralDataset

    return ProceduralDataset(split=split, max_objects=4 if rgb else 2, with_rgb=rgb)


def millimetres(depth):
    """(H, W) float metres -> uint16 millimetres (the noisy depth is mm-quantised: exact)."""
    return np.round(np.asarray(depth, np.float64) * 1000.0).astype(np.uint16)


def frame_summary(frame):
    """The frame's drawn parameters and compact renderings (dict of arrays)."""
    inst = frame.instances
    mesh = [i.shape.mesh for i in inst]
    mask = np.asarray(frame.mask)
    out = dict(
        intrinsics=np.asarray(frame.intrinsics, np.float64),
        category=np.array([i.category for i in inst], np.int64),
        instance_id=np.array([i.shape.instance_id for i in inst], np.int64),
        mask_id=np.array([i.mask_id for i in inst], np.int64),
        handle_visible=np.array([i.handle_visible for i in inst], bool),
        rotation=np.array([i.rotation for i in inst], np.float64).reshape(-1, 3, 3),
        translation=np.array([i.translation for i in inst], np.float64).reshape(-1, 3),
        scale=np.array([i.scale for i in inst], np.float64),
        size=np.array([i.size for i in inst], np.float64).reshape(-1, 3),
        # the shape: (category, instance id) seeds its family's parameters; its mesh
        extents=np.array([i.shape.extents for i in inst], np.float64).reshape(-1, 3),
        mesh_counts=np.array([(len(m.vertices), len(m.faces)) for m in mesh], np.int64),
        mesh_moments=np.array(
            [np.concatenate([m.vertices.mean(0), m.vertices.std(0)]) for m in mesh], np.float64
        ).reshape(-1, 6),
        mask=mask.astype(np.uint8),
        depth_clean_mm=millimetres(frame.depth_clean),
        depth_objects_mm=millimetres(frame.depth)[mask > 0],
        depth_grid_mm=millimetres(frame.depth)[::GRID, ::GRID],
    )
    if frame.color is not None:
        h, w, _ = frame.color.shape
        blocks = frame.color[: h - h % BLOCK, : w - w % BLOCK].astype(np.float64)
        blocks = blocks.reshape(h // BLOCK, BLOCK, w // BLOCK, BLOCK, 3).mean((1, 3))
        out["color_blocks"] = blocks.astype(np.float16)
        out["color_instance_mean"] = np.array(
            [frame.color[mask == i.mask_id].mean(0) for i in inst], np.float64
        ).reshape(-1, 3)
    return out


def sample_summary(samples):
    """Every sample's labels and its point cloud's centroid and extent (dict of arrays)."""
    pts = [np.asarray(s["points"], np.float64) for s in samples]
    out = dict(
        count=np.array(len(samples), np.int64),
        category=np.array([s["category"] for s in samples], np.int64),
        handle_visible=np.array([s["handle_visible"] for s in samples], bool),
        rotation=np.array([s["rotation"] for s in samples], np.float64).reshape(-1, 3, 3),
        translation=np.array([s["translation"] for s in samples], np.float64).reshape(-1, 3),
        size=np.array([s["size"] for s in samples], np.float64).reshape(-1, 3),
        scale=np.array([s["scale"] for s in samples], np.float64),
        model_points=np.array([s["model_points"] for s in samples], np.float32),
        bbox=np.array([s["bbox"] for s in samples], np.int64).reshape(-1, 4),
        points_centroid=np.array([p.mean(0) for p in pts]).reshape(-1, 3),
        points_extent=np.array([p.max(0) - p.min(0) for p in pts]).reshape(-1, 3),
        model_obs_centroid=np.array(
            [np.asarray(s["model_obs"], np.float64).mean(0) for s in samples]
        ).reshape(-1, 3),
    )
    if "rgb" in samples[0]:
        out["rgb_mean"] = np.array(
            [np.asarray(s["rgb"], np.float64).mean((0, 1)) for s in samples]
        ).reshape(-1, 3)
    return out


def summarise(ds, index):
    """{"frame.KEY": ..., "samples.KEY": ...} of frame ``index`` of ``ds`` (the fixture's
    layout for one case)."""
    samples, _ = ds.load_item(index, epoch=EPOCH)
    out = {f"frame.{k}": v for k, v in frame_summary(ds.frame(index)).items()}
    out.update({f"samples.{k}": v for k, v in sample_summary(samples).items()})
    return out


def main():
    import compose_jax

    src = pathlib.Path(compose_jax.__file__).resolve().parent
    commit = subprocess.run(
        ["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    arrays = {"meta.commit": np.array(commit), "meta.numpy": np.array(np.__version__)}
    for split, index, rgb in CASES:
        name = case_name(split, index, rgb)
        for key, value in summarise(dataset(split, rgb), index).items():
            arrays[f"{name}.{key}"] = value
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(FIXTURE, **arrays)
    print(f"{FIXTURE}: {FIXTURE.stat().st_size} bytes, compose_jax of {commit} ({src})")


if __name__ == "__main__":
    sys.exit(main())
