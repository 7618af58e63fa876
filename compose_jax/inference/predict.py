"""Single-input inference for `bin/predict`: a point-cloud file or colour + depth + mask images.

result = predict(workdir, "mug", points_path="cloud.ply", picture="mug.png")
result["rotation"], result["translation"], result["size"]   # camera frame, metres
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from compose_jax.conventions import intrinsics_matrix
from compose_jax.data import MIN_VALID_PIXELS, categories_of

MIN_POINTS = MIN_VALID_PIXELS + 1  # the data pipeline skips instances with <= 16 valid pixels
# Input points are camera-frame metres; anything farther is a unit mistake or garbage, and
# values near float32's range overflow inside the network (1e30 gave NaN poses).
MAX_ABS_COORD_M = 1000.0


def load_point_cloud(path: str) -> np.ndarray:
    """(P, 3) float64 points from .npy ((P, >=3) array), or any file trimesh reads (its vertices).

    Rows that are not finite or all zero (padding) are dropped; a finite coordinate beyond
    ``MAX_ABS_COORD_M`` metres is a ValueError naming the file.
    """
    if not os.path.isfile(path):
        raise ValueError(f"point cloud file {path!r} does not exist")
    if path.endswith(".npy"):
        pts = np.load(path, allow_pickle=False)
    else:
        import trimesh

        try:
            geom = trimesh.load(path)
        except Exception as e:  # trimesh raises many types for unreadable files
            raise ValueError(f"trimesh cannot read {path!r}: {e}") from e
        if isinstance(geom, trimesh.Scene):
            parts = [g.vertices for g in geom.geometry.values() if hasattr(g, "vertices")]
            pts = np.concatenate(parts) if parts else np.zeros((0, 3))
        else:
            pts = getattr(geom, "vertices", np.zeros((0, 3)))
    try:
        pts = np.asarray(pts, np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a numeric point array ({e})") from e
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"{path}: expected an (P, 3) point array, got shape {pts.shape}")
    pts = pts[:, :3]
    pts = pts[np.all(np.isfinite(pts), axis=1) & np.any(pts != 0, axis=1)]
    check_coordinates(pts, path)
    return pts


def check_coordinates(points: np.ndarray, where: str) -> None:
    """ValueError naming `where` unless every coordinate is finite and within
    ``MAX_ABS_COORD_M`` metres of the camera."""
    pts = np.asarray(points, np.float64)
    if not np.isfinite(pts).all():
        raise ValueError(f"{where}: the points hold non-finite coordinates")
    big = float(np.max(np.abs(pts))) if pts.size else 0.0
    if big > MAX_ABS_COORD_M:
        raise ValueError(
            f"{where}: coordinates must be camera-frame metres within +-{MAX_ABS_COORD_M:g} m, "
            f"got |x| up to {big:.3g} (millimetres? divide by 1000)"
        )


def sample_cloud(points: np.ndarray, num_points: int, seed: int = 0) -> np.ndarray:
    """(num_points, 3) float32 drawn like the data pipeline (with replacement when fewer)."""
    if len(points) < MIN_POINTS:
        raise ValueError(
            f"the point cloud has {len(points)} valid points; at least {MIN_POINTS} are needed"
        )
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(points), num_points, replace=len(points) < num_points)
    return points[pick].astype(np.float32)


def parse_intrinsics(value: str | None, image_size: tuple[int, int]) -> tuple[float, ...]:
    """'fx,fy,cx,cy', 'camera25' or 'real275' -> (fx, fy, cx, cy)."""
    from compose_jax.data import resolve_intrinsics

    if not value:
        raise ValueError("intrinsics are needed with --depth: 'fx,fy,cx,cy', camera25 or real275")
    if value.lower() in ("camera25", "real275"):
        return tuple(resolve_intrinsics(value.lower(), image_size))
    parts = value.split(",")
    if len(parts) != 4:
        raise ValueError(f"intrinsics must be 'fx,fy,cx,cy', got {value!r}")
    try:
        k = tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"intrinsics must be four numbers 'fx,fy,cx,cy', got {value!r}") from None
    if not all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
        raise ValueError(f"intrinsics need finite values and fx, fy > 0, got {value!r}")
    return k


def rgbd_inputs(depth_path, mask_path, intrinsics, *, color_path=None, mask_id=None,
                num_points, crop_size, with_rgb, seed=0) -> tuple[dict, np.ndarray | None, tuple]:  # fmt: skip
    """Network inputs from images: (extract_points dict, colour or None, (fx, fy, cx, cy)).

    The mask's object pixels are `mask == mask_id`, or every non-zero pixel without `mask_id`.
    Depth is a uint16 millimetre PNG (or CAMERA's 3-channel encoding).
    """
    from compose_jax.data import extract_points
    from compose_jax.data.nocs_io import read_color, read_depth, read_mask

    depth = read_depth(depth_path)
    mask = read_mask(mask_path, depth.shape)
    color = read_color(color_path, depth.shape) if color_path else None
    if with_rgb and color is None:
        raise ValueError("this checkpoint is RGB-D: give --color as well")
    obj = mask == int(mask_id) if mask_id is not None else mask != 0
    k = parse_intrinsics(intrinsics, depth.shape)
    ext = extract_points(depth, obj, k, np.random.default_rng(seed), num_points=num_points,
                         crop_size=crop_size, color=color if with_rgb else None)  # fmt: skip
    if ext is None:
        n = int(np.sum(obj & (depth > 0)))
        raise ValueError(f"the mask has {n} pixels with depth; more than {MIN_VALID_PIXELS} needed")
    check_coordinates(ext["points"], f"{depth_path} back-projected with intrinsics {k}")
    return ext, color, k


def predict(workdir: str | None, category: str, *, step: int | None = None, points_path=None,
            depth_path=None, mask_path=None, color_path=None, intrinsics=None, mask_id=None,
            picture: str | None = None, seed: int = 0, model_dir: str | None = None,
            dinov2_weights: str | None = None) -> dict[str, Any]:  # fmt: skip
    """Pose and size of one object. Returns a JSON-ready dict (camera frame, metres).

    The network is a training folder's checkpoint (`workdir`, `step`) or an exported folder
    (`model_dir`, bin/export): exactly one of the two. `dinov2_weights`: the DINOv2 file of a
    network with the frozen DINOv2 (required with `model_dir`, which does not hold it).

    Non-finite outputs (e.g. from a diverged checkpoint) are None in the returned dict, so it
    always serialises as strict JSON; `non_finite_fields` lists them.

    Raises:
      FileNotFoundError: no checkpoint in `workdir` / no export in `model_dir`.
      ValueError: both or neither of `workdir` and `model_dir`, unknown category, unreadable / empty / too small input, coordinates that are
        not finite metres within ``MAX_ABS_COORD_M``, wrong input kind, or a checkpoint that
        cannot be read (one line naming its folder).
    """
    from compose_jax.inference.predictor import Predictor
    from compose_jax.inference.runs import open_model, read_model_config
    from compose_jax.train import model_config

    source = dict(workdir=workdir, model_dir=model_dir, step=step)

    if (points_path is None) == (depth_path is None):
        raise ValueError("give either a point-cloud file or a depth image (with a mask)")
    cloud = load_point_cloud(points_path) if points_path is not None else None
    config = read_model_config(**source)  # cheap: validate everything before the model loads
    names, mcfg = categories_of(config.data.dataset), model_config(config)
    if category not in names:
        raise ValueError(f"unknown category {category!r}; this model knows {list(names)}")
    color, k = None, None
    if points_path is not None:
        if mcfg.use_rgb:
            raise ValueError("this checkpoint is RGB-D: give --color/--depth/--mask, not a cloud")
        x = {"points": sample_cloud(cloud, mcfg.num_points, seed)}
    else:
        if mask_path is None:
            raise ValueError("--depth needs --mask")
        x, color, k = rgbd_inputs(depth_path, mask_path, intrinsics, color_path=color_path,
                                  mask_id=mask_id, num_points=mcfg.num_points,
                                  crop_size=mcfg.image_size, with_rgb=mcfg.use_rgb, seed=seed)  # fmt: skip
    model = open_model(**source, dinov2_weights=dinov2_weights).model
    x["category"] = np.int32(names.index(category))
    out = {
        key: v[0] for key, v in Predictor(model, use_rgb=mcfg.use_rgb, batch_size=1)([x]).items()
    }
    result = _result_json(category, out, len(x["points"]))
    if picture:
        from compose_jax.evaluators.plots import plot_example_sheet

        ex = {"points": x["points"], "c_kpt": out["c_kpt"], "p_kpt": out["p_kpt"],
              "p_com": out["p_com"], "pred_rotation": out["rotation"],
              "pred_translation": out["translation"], "pred_size": out["size"], "title": category}  # fmt: skip
        if color is not None:
            fx, fy, cx, cy = k
            ex.update(rgb=color, intrinsics=intrinsics_matrix(fx, fy, cx, cy))
        plot_example_sheet([ex], picture)
        result["picture"] = os.path.abspath(picture)
    return result


def _result_json(category: str, out: dict[str, np.ndarray], num_points: int) -> dict[str, Any]:
    rot, t, s = out["rotation"].astype(float), out["translation"].astype(float), float(out["scale"])
    srt = np.eye(4)
    srt[:3, :3], srt[:3, 3] = s * rot, t
    return {
        "category": category,
        "rotation": _finite_or_none(rot),
        "translation": _finite_or_none(t),
        "size": _finite_or_none(out["size"].astype(float)),
        "scale": _finite_or_none(np.float64(s)),
        "sRT": _finite_or_none(srt),
        "num_points": int(num_points),
    }


def _finite_or_none(arr: np.ndarray):
    """Nested lists of floats with None for every non-finite entry (strict JSON has no NaN)."""
    arr = np.asarray(arr, np.float64)
    if arr.ndim == 0:
        return float(arr) if np.isfinite(arr) else None
    return [_finite_or_none(a) for a in arr]


def non_finite_fields(result: dict[str, Any]) -> list[str]:
    """The keys of a `predict` result that hold a None (a non-finite network output)."""

    def has_none(v):
        return v is None or (isinstance(v, list) and any(has_none(a) for a in v))

    return [k for k in ("rotation", "translation", "size", "scale", "sRT") if has_none(result[k])]
