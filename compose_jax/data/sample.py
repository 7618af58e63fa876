"""Per-instance training samples from a depth frame (shared by the generator and the readers).

Follows the peers' recipe (docs/architecture.md §3, §9): square crop window from the instance box,
valid pixels = instance mask ∧ depth > 0 inside the window, ``num_points`` pixels drawn (with
replacement when fewer), back-projected to metric camera points; instances with
``MIN_VALID_PIXELS`` or fewer valid pixels are skipped.

The complete-input oracle (``input_cloud="complete"``, ComPose §1 / Fig. 2: AG-Pose fed the
ground-truth complete cloud) replaces the partial cloud of every kept instance by ``num_points``
points drawn afresh from the object's complete surface and posed in the camera frame,
``scale · R S + t`` (the pose of ``model_obs``, but an independent draw: ``model_obs`` stays the
L_com target). The instance is still extracted first, so the same instances are kept and skipped
as for the partial cloud, and the draw uses a child generator of the frame's (``rng.spawn``), so
every other random choice (points, OccAug, augmentation) is the same as the partial run's. The
oracle is depth-only: invisible points have no pixel, so no RGB-D ``choose`` index exists.
"""

import numpy as np
from PIL import Image

from compose_jax.data._constants import IMAGENET_MEAN, IMAGENET_STD, MIN_VALID_PIXELS
from compose_jax.data.augment import augment_sample, occlude_mask

INPUT_CLOUDS = ("partial", "complete")  # the network's input: observed points, or the oracle's


def check_input_cloud(input_cloud, *, with_rgb=False):
    """ValueError unless ``input_cloud`` is one of ``INPUT_CLOUDS`` and, for the oracle
    ("complete"), ``with_rgb`` is False (the datasets' check of their ``input_cloud`` field)."""
    if input_cloud not in INPUT_CLOUDS:
        raise ValueError(f"input_cloud: expected one of {INPUT_CLOUDS}, got {input_cloud!r}")
    if input_cloud == "complete" and with_rgb:
        raise ValueError(
            "input_cloud='complete' (the oracle) is depth-only: with_rgb must be False"
        )


def mask_bbox(mask):
    """[y1, x1, y2, x2] (y2/x2 exclusive) int32 of a (H, W) bool mask, or None when empty."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return None
    return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1], np.int32)


def crop_window(bbox, image_size):
    """AG-Pose's square crop: side (max(h, w) // 40 + 1) * 40 capped, centred, kept inside.

    Args:
      bbox: (4,) int [y1, x1, y2, x2], exclusive ends.
      image_size: (H, W).
    Returns:
      (4,) int [y1, x1, y2, x2] of the window.
    """
    h, w = image_size
    y1, x1, y2, x2 = (int(v) for v in bbox)
    side = min((max(y2 - y1, x2 - x1) // 40 + 1) * 40, 440, h, w)
    cy, cx = (y1 + y2) // 2, (x1 + x2) // 2
    wy = min(max(cy - side // 2, 0), h - side)
    wx = min(max(cx - side // 2, 0), w - side)
    return np.array([wy, wx, wy + side, wx + side])


def backproject(depth, rows, cols, intrinsics):
    """Pixels -> camera points. depth (H, W) float metres; rows/cols (P,) int; returns (P, 3)."""
    fx, fy, cx, cy = intrinsics
    z = depth[rows, cols].astype(np.float64)
    return np.stack([(cols - cx) * z / fx, (rows - cy) * z / fy, z], -1)


def rgb_crop(color, window, crop_size):
    """Resize an RGB window bilinearly to (S, S, 3) float32, ImageNet-normalised.

    Args:
      color: (H, W, 3) uint8 RGB image.
      window: (4,) int [y1, x1, y2, x2] inside the image.
      crop_size: output side S.
    """
    y1, x1, y2, x2 = window
    img = Image.fromarray(np.ascontiguousarray(color[y1:y2, x1:x2]))
    img = img.resize((crop_size, crop_size), Image.BILINEAR)
    return ((np.asarray(img, np.float32) / 255.0) - IMAGENET_MEAN) / IMAGENET_STD


def extract_points(depth, inst_mask, intrinsics, rng, *, num_points, crop_size=None, color=None):
    """Sample one instance's partial cloud (and the RGB crop when ``color`` is given).

    Args:
      depth: (H, W) float32 metres, 0 = missing.
      inst_mask: (H, W) bool instance mask (after any occlusion augmentation).
      intrinsics: (4,) float fx, fy, cx, cy.
      rng: numpy Generator.
      num_points: points to draw.
      crop_size: side S of the RGB crop (needed with ``color``).
      color: optional (H, W, 3) uint8 RGB image.
    Returns:
      dict with points (num_points, 3) float32, bbox (4,) int32, and with colour rgb (S, S, 3)
      float32 and choose (num_points,) int32; None when the instance has <= MIN_VALID_PIXELS
      valid pixels.
    """
    if num_points <= 0:
        raise ValueError(f"num_points: expected > 0, got {num_points}")
    if depth.ndim != 2:
        raise ValueError(f"depth: expected (H, W), got shape {depth.shape}")
    if depth.shape != inst_mask.shape:
        raise ValueError(
            f"inst_mask: expected shape {depth.shape} like depth, got {inst_mask.shape}"
        )
    bbox = mask_bbox(inst_mask)
    if bbox is None:
        return None
    window = crop_window(bbox, depth.shape)
    y1, x1, y2, x2 = window
    valid = inst_mask[y1:y2, x1:x2] & (depth[y1:y2, x1:x2] > 0)
    flat = np.flatnonzero(valid)
    if len(flat) <= MIN_VALID_PIXELS:
        return None
    pick = rng.choice(flat, num_points, replace=len(flat) < num_points)
    side = y2 - y1
    r, c = np.divmod(pick, x2 - x1)
    points = backproject(depth, r + y1, c + x1, intrinsics)
    out = {"points": points.astype(np.float32), "bbox": bbox}
    if color is not None:
        if crop_size is None:
            raise ValueError("crop_size: required when color is given")
        ratio = crop_size / side
        out["rgb"] = rgb_crop(color, window, crop_size)
        rr = np.minimum(np.floor(r * ratio), crop_size - 1).astype(np.int64)
        cc = np.minimum(np.floor(c * ratio), crop_size - 1).astype(np.int64)
        out["choose"] = (rr * crop_size + cc).astype(np.int32)
    return out


def make_sample(extracted, *, category, rotation, translation, size, model_points, handle_visible):
    """Complete an ``extract_points`` result into a batch-table sample (CONTRACTS.md).

    Args:
      extracted: dict from ``extract_points``.
      category: int 0..5.
      rotation: (3, 3) float canonical -> camera rotation.
      translation: (3,) float metres.
      size: (3,) float metric extents; scale = ‖size‖.
      model_points: (P, 3) float canonical model points M (unit bbox diagonal).
      handle_visible: bool.
    """
    rotation = np.asarray(rotation, np.float64)
    translation = np.asarray(translation, np.float64).reshape(3)
    size = np.asarray(size, np.float64).reshape(3)
    if rotation.shape != (3, 3):
        raise ValueError(f"rotation: expected (3, 3), got {rotation.shape}")
    scale = float(np.linalg.norm(size))
    model_points = np.asarray(model_points, np.float64)
    sample = dict(extracted)
    sample.update(
        category=np.int32(category),
        rotation=rotation.astype(np.float32),
        translation=translation.astype(np.float32),
        size=size.astype(np.float32),
        scale=np.float32(scale),
        model_points=model_points.astype(np.float32),
        model_obs=(scale * model_points @ rotation.T + translation).astype(np.float32),
        handle_visible=np.bool_(handle_visible),
        bbox=np.asarray(extracted["bbox"], np.int32),
    )
    return sample


def mesh_surface(mesh):
    """A surface sampler of a canonical trimesh: ``(rng, n) -> (n, 3)`` float64 points drawn
    area-uniformly (``trimesh.sample.sample_surface``) with a seed taken from ``rng``."""
    import trimesh

    def draw(rng, num_points):
        pts, _ = trimesh.sample.sample_surface(mesh, num_points, seed=int(rng.integers(2**31)))
        return np.asarray(pts, np.float64)

    return draw


def point_set_surface(points):
    """A surface sampler of an object given only as canonical points (the NOCS-layout model
    pickles): ``(rng, n) -> (n, 3)`` float64, ``n`` of the points drawn at random (with
    replacement only when fewer than ``n``)."""
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points: expected (P, 3) with P > 0, got shape {points.shape}")

    def draw(rng, num_points):
        return points[rng.choice(len(points), num_points, replace=len(points) < num_points)]

    return draw


def complete_cloud(surface, rng, *, num_points, rotation, translation, scale):
    """The oracle's input: ``num_points`` fresh surface points posed in the camera frame.

    Args:
      surface: ``(rng, n) -> (n, 3)`` canonical points (unit bbox diagonal), e.g. `mesh_surface`.
      rng: numpy Generator of the draw.
      num_points: N.
      rotation: (3, 3); translation: (3,); scale: () ‖size‖ (the NOCS -> camera scale).
    Returns:
      (N, 3) float32 ``scale · R S + t``.
    """
    canon = np.asarray(surface(rng, num_points), np.float64)
    if canon.shape != (num_points, 3):
        raise ValueError(f"surface: expected ({num_points}, 3) points, got shape {canon.shape}")
    rot = np.asarray(rotation, np.float64)
    return (float(scale) * canon @ rot.T + np.asarray(translation, np.float64)).astype(np.float32)


def extract_instance(
    depth, inst_mask, intrinsics, rng, *, occlusion, num_points, crop_size=None, color=None
):
    """`extract_points` after the optional OccAug edge occlusion of the instance mask.

    Every dataset (procedural, NOCS, HouseCat6D) samples its instances through this, so that
    OccAug is applied the same way, before the points are drawn (the paper's occlusion test).

    The other arguments are those of `extract_points`.

    Args:
      occlusion: fraction of the mask removed from a random edge (0 = off), see `occlude_mask`.

    Returns:
      What `extract_points` returns (None when too few valid pixels remain).
    """
    if occlusion > 0:
        inst_mask = occlude_mask(inst_mask, rng, fraction=occlusion)
    return extract_points(
        depth, inst_mask, intrinsics, rng, num_points=num_points, crop_size=crop_size, color=color
    )


def frame_samples(
    depth,
    instance_mask,
    intrinsics,
    instances,
    rng,
    *,
    occlusion,
    num_points,
    crop_size,
    color,
    augment,
    input_cloud="partial",
    mask_fn=None,
):
    """The per-instance step every reader shares: extract each instance's points (OccAug first),
    count the ones with too few valid pixels, build the sample, augment it.

    Args:
      depth: (H, W) metres; instance_mask: (H, W) int instance ids; intrinsics: (fx, fy, cx, cy)
        or a (3, 3) matrix; color: (H, W, 3) uint8 or None.
      instances: iterable of ``(mask_id, labels)`` where ``labels(extracted)`` returns the
        `make_sample` keyword arguments (category, rotation, translation, size, model_points,
        handle_visible) and, for the oracle, ``surface`` (a `mesh_surface` / `point_set_surface`
        sampler); it is called only for instances that are kept, so object models are
        loaded only when needed, and it may look at the extracted points (NOCS's mug shift).
      rng: the frame's generator, consumed in instance order (extraction, then augmentation).
      augment: apply `augment_sample` to every kept sample.
      input_cloud: "partial" (the observed points) or "complete" (the oracle: `complete_cloud`
        replaces them before augmentation; depth-only, ``color`` must be None).
      mask_fn: None, or ``fn(mask (H, W) bool) -> (H, W) bool`` applied to each instance's mask
        before OccAug and extraction (the training stream's imperfect masks,
        ``masks.mask_perturbation``); the sample's targets stay the instance's own.

    Returns:
      (samples, skipped): the sample dicts and the number of instances skipped (<= 16 valid
      pixels after masking and occlusion).
    """
    check_input_cloud(input_cloud)  # the RGB case is refused below, naming `color`
    oracle = input_cloud == "complete"
    if oracle and color is not None:
        raise ValueError(
            "input_cloud='complete' is depth-only: the complete cloud's hidden points have no "
            "pixel, so RGB-D `choose` indices cannot exist (pass color=None)"
        )
    oracle_rng = rng.spawn(1)[0] if oracle else None  # leaves `rng`'s own sequence unchanged
    samples, skipped = [], 0
    for mask_id, labels in instances:
        inst_mask = instance_mask == int(mask_id)
        ext = extract_instance(
            depth,
            inst_mask if mask_fn is None else mask_fn(inst_mask),
            intrinsics,
            rng,
            occlusion=occlusion,
            num_points=num_points,
            crop_size=crop_size,
            color=color,
        )
        if ext is None:
            skipped += 1
            continue
        kwargs = dict(labels(ext))
        surface = kwargs.pop("surface", None)
        sample = make_sample(ext, **kwargs)
        if oracle:
            if surface is None:
                raise ValueError(
                    "input_cloud='complete': this reader gives no object surface (labels() "
                    "returned no 'surface'); the oracle needs the procedural or NOCS-layout data"
                )
            sample["points"] = complete_cloud(
                surface, oracle_rng, num_points=len(ext["points"]), rotation=sample["rotation"],
                translation=sample["translation"], scale=sample["scale"],
            )  # fmt: skip
        samples.append(augment_sample(sample, rng) if augment else sample)
    return samples, skipped
