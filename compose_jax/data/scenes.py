"""Procedural category-level scenes: objects on a support plane seen from the upper hemisphere.

World frame: plane y = 0, +y up. Objects stand upright (canonical +y = world up) with a random
yaw, metric scale drawn per category (``SCALE_RANGE``), no two footprints overlapping. The camera
(OpenCV convention) sits on the upper hemisphere and looks at the objects. Everything is drawn from
one numpy Generator, so a frame is a pure function of its seed.
"""

import functools
from typing import NamedTuple

import numpy as np

from compose_jax.data import occluders as _occluders
from compose_jax.data import render as _render
from compose_jax.data._constants import CATEGORIES, MUG_ID, SCALE_RANGE
from compose_jax.data.shapes import Shape, make_shape, shape_instance_id


class Instance(NamedTuple):
    category: int
    shape: Shape
    rotation: np.ndarray  # (3, 3) float64, canonical -> camera
    translation: np.ndarray  # (3,) float64 metres
    scale: float  # bbox diagonal in metres
    size: np.ndarray  # (3,) float64 metric extents
    handle_visible: bool
    mask_id: int  # value of this instance in Frame.mask


class Frame(NamedTuple):
    depth: np.ndarray  # (H, W) float32 metres, noisy, 0 = missing
    depth_clean: np.ndarray  # (H, W) float32 metres, before sensor corruption
    mask: np.ndarray  # (H, W) int16, 0 background
    coord: np.ndarray  # (H, W, 3) float32 canonical (NOCS - 0.5) coordinates
    color: np.ndarray | None  # (H, W, 3) uint8 RGB, None when rendered without colour
    intrinsics: np.ndarray  # (4,) float64 fx, fy, cx, cy
    instances: tuple


@functools.lru_cache(maxsize=2048)
def cached_shape(category, instance_id, family="base"):
    """``make_shape`` memoised per process (shapes repeat across frames)."""
    return make_shape(category, instance_id, family)


def _hsv_to_rgb(hsv):
    h, s, v = hsv[..., 0] * 6.0, hsv[..., 1], hsv[..., 2]
    i = np.floor(h).astype(int) % 6
    f = h - np.floor(h)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [
            np.stack(c, -1)
            for c in ([v, t, p], [q, v, p], [p, v, t], [p, q, v], [t, p, v], [v, p, q])
        ]
    )
    return np.take_along_axis(table, i[None, ..., None].repeat(3, -1), 0)[0]


def _random_colour(rng, n=1):
    hsv = np.stack([rng.random(n), rng.uniform(0.15, 0.9, n), rng.uniform(0.25, 0.95, n)], -1)
    return _hsv_to_rgb(hsv)


# Per-category HSV ranges (hue, saturation, value) used with probability _PALETTE_P, so colour is
# informative about the category without giving it away: bottles glass green / brown / blue,
# bowls white / pastel, cameras black / silver, cans bright, laptops grey, mugs ceramic.
_PALETTES = (
    ((0.05, 0.6), (0.3, 0.8), (0.2, 0.7)),
    ((0.0, 1.0), (0.0, 0.25), (0.75, 0.98)),
    ((0.0, 1.0), (0.0, 0.12), (0.08, 0.75)),
    ((0.0, 1.0), (0.6, 1.0), (0.6, 1.0)),
    ((0.0, 1.0), (0.0, 0.08), (0.15, 0.8)),
    ((0.0, 1.0), (0.0, 0.5), (0.55, 0.98)),
)
_PALETTE_P = 0.65


def _category_colour(rng, category, n):
    if rng.random() >= _PALETTE_P:
        return _random_colour(rng, n)
    (h0, h1), (s0, s1), (v0, v1) = _PALETTES[category]
    hsv = np.stack([rng.uniform(h0, h1, n), rng.uniform(s0, s1, n), rng.uniform(v0, v1, n)], -1)
    return _hsv_to_rgb(hsv)


def _face_albedo(shape, rng):
    """Per-face albedo: base colour (category palette or random), optional bands / checker
    texture, distinct part colour."""
    mesh = shape.mesh
    centre = mesh.triangles_center
    base, second = _category_colour(rng, shape.category, 2)
    kind = rng.integers(3)
    freq = rng.uniform(6, 24)
    if kind == 0:
        pattern = np.sin(freq * centre[:, 1] + rng.uniform(0, 6.3)) > 0
    elif kind == 1:
        az = np.arctan2(centre[:, 2], centre[:, 0])
        pattern = (np.floor(az * freq / 6.3) + np.floor(centre[:, 1] * freq)) % 2 == 0
    else:
        pattern = np.zeros(len(centre), bool)
    albedo = np.where(pattern[:, None], second, base)
    if rng.random() < 0.7:
        albedo[shape.part_ids == 1] = _category_colour(rng, shape.category, 1)[0]
    return albedo.astype(np.float32)


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _place(rng, shapes, scales):
    """Non-overlapping footprint centres on the plane; drops objects that do not fit."""
    placed = []
    for shape, scale in zip(shapes, scales):
        radius = 0.5 * scale * np.hypot(shape.extents[0], shape.extents[2])
        for _ in range(30):
            p = rng.uniform(-0.3, 0.3, 2)
            others = (spot for spot in placed if spot is not None)
            if all(np.hypot(*(p - q)) > radius + r + 0.01 for q, r in others):
                placed.append((p, radius))
                break
        else:
            placed.append(None)
    return placed


def _camera(rng, centre, spread):
    """World->camera rotation (rows = camera axes) and camera position."""
    elev = np.deg2rad(rng.uniform(25.0, 70.0))
    az = rng.uniform(0, 2 * np.pi)
    dist = rng.uniform(0.55, 0.95) + 1.2 * spread
    pos = centre + dist * np.array(
        [np.cos(elev) * np.sin(az), np.sin(elev), np.cos(elev) * np.cos(az)]
    )
    target = centre + rng.normal(0, 0.02, 3)
    fwd = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    roll = np.deg2rad(rng.normal(0, 4.0))
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, fwd]), pos


def _plane_colour_fn(rng, r_cw, cam_pos):
    a, b = _random_colour(rng, 2) * 0.6 + 0.2
    freq = rng.uniform(4, 20)
    wood = rng.random() < 0.5

    ax, az = r_cw[:, 0].astype(np.float32), r_cw[:, 2].astype(np.float32)
    f32 = np.float32

    def colour(z, ray_u, ray_v):
        # world = p_cam @ r_cw + cam_pos with p_cam = z (a_u, b_v, 1)
        wx = z * (ax[0] * ray_u[None, :] + ax[1] * ray_v[:, None] + ax[2]) + f32(cam_pos[0])
        wz = z * (az[0] * ray_u[None, :] + az[1] * ray_v[:, None] + az[2]) + f32(cam_pos[2])
        if wood:
            t = f32(0.5) + f32(0.5) * np.sin(f32(freq) * wx + 2 * np.sin(3 * wz))
        else:
            t = ((np.floor(wx * f32(freq / 2)) + np.floor(wz * f32(freq / 2))) % 2).astype(f32)
        return a.astype(f32) + (b - a).astype(f32) * t[..., None]

    return colour


def _layout(rng, split_id, num_shapes, min_objects, max_objects, shape_source=None,
            shape_family="base"):  # fmt: skip
    """Draw categories, shapes, scales and world poses; returns kept (category, shape, scale,
    r_wo, t_wo) tuples (objects whose footprint did not fit are dropped). ``shape_source``
    (``rng, n -> [Shape]``, e.g. ``meshes.MeshSource``) replaces the procedural families;
    ``shape_family`` picks one of them (``shapes.SHAPE_FAMILIES``, the same random draws)."""
    n = int(rng.integers(min_objects, max_objects + 1))
    if shape_source is None:
        cats = rng.integers(0, len(CATEGORIES), n)
        shapes = [
            cached_shape(
                int(c), shape_instance_id(split_id, int(rng.integers(num_shapes))), shape_family
            )
            for c in cats
        ]
    else:
        shapes = list(shape_source(rng, n))
        cats = [s.category for s in shapes]
    scales = [float(rng.uniform(*SCALE_RANGE[c])) for c in cats]
    spots = _place(rng, shapes, scales)
    out = []
    for c, shape, scale, spot in zip(cats, shapes, scales, spots):
        if spot is None:
            continue
        r_wo = _rot_y(rng.uniform(0, 2 * np.pi))
        t_wo = np.array([spot[0][0], scale * shape.extents[1] / 2, spot[0][1]])
        out.append((int(c), shape, scale, r_wo, t_wo))
    return out


def make_scene(
    rng,
    *,
    split_id,
    num_shapes,
    intrinsics,
    image_size,
    min_objects=1,
    max_objects=4,
    depth_noise=True,
    handle_min_pixels=4,
    with_color=True,
    shape_source=None,
    clutter=None,
    clutter_rng=None,
    shape_family="base",
):
    """Draw and render one procedural frame.

    Args:
      rng: numpy Generator (the frame is a pure function of its state).
      split_id: 0 train, 1 val, 2 test; selects the disjoint shape-instance pool.
      num_shapes: shapes per category in the split's pool.
      intrinsics: (4,) float fx, fy, cx, cy for ``image_size``.
      image_size: (H, W).
      with_color: render the colour image (``Frame.color`` is None otherwise; the random draws
        are the same either way, so depth, masks and poses do not depend on it).
      shape_source: None (the procedural families of ``shapes``) or a callable
        ``(rng, n) -> [Shape]`` of canonical shapes (``meshes.MeshSource``: user meshes).
      clutter: None or a ``clutter.Clutter``: distractors, border truncation and flying pixels
        (``occluders``), drawn from ``clutter_rng`` only, so ``rng``'s draws are unchanged.
      shape_family: the procedural family, "base" or "wide" (``shapes.SHAPE_FAMILIES``); the
        scene's random draws are the same for both, only the shapes differ.
    Returns:
      ``Frame``.
    """
    if not 1 <= min_objects <= max_objects:
        raise ValueError(
            f"min_objects/max_objects: expected 1 <= min <= max, got {min_objects}, {max_objects}"
        )
    layout = _layout(rng, split_id, num_shapes, min_objects, max_objects, shape_source,
                     shape_family)  # fmt: skip
    centres = np.array([t for *_, t in layout])
    spread = float(np.max(np.linalg.norm(centres[:, [0, 2]] - centres[:, [0, 2]].mean(0), axis=1)))
    r_cw, cam_pos = _camera(rng, centres.mean(0), spread)
    distractors = []
    if clutter is not None and not clutter.is_off:
        r_cw, distractors = _occluders.clutter_view(
            clutter_rng, clutter, layout, r_cw, cam_pos, intrinsics, image_size
        )
    poses = [(r_cw @ r_wo, r_cw @ (t_wo - cam_pos)) for *_, r_wo, t_wo in layout]
    objects = [
        _render.RenderedObject(
            shape.mesh.vertices,
            shape.mesh.faces,
            shape.part_ids,
            _face_albedo(shape, rng),
            r,
            t,
            scale,
        )
        for (_, shape, scale, _, _), (r, t) in zip(layout, poses)
    ]
    normal = r_cw @ np.array([0.0, 1.0, 0.0])
    plane = (normal, float(normal @ (r_cw @ -cam_pos)), _plane_colour_fn(rng, r_cw, cam_pos))
    light_w = np.array([rng.normal(0, 0.5), 1.0, rng.normal(0, 0.5)])
    light = r_cw @ (light_w / np.linalg.norm(light_w))
    ambient = float(rng.uniform(0.25, 0.5))
    out = _render.render_scene(
        objects,
        intrinsics,
        image_size,
        plane=plane,
        light=light,
        ambient=ambient,
        with_color=with_color,
        occluders=_occluders.to_camera(distractors, r_cw, cam_pos),
    )
    gain, noise_rng = rng.uniform(0.8, 1.2), np.random.default_rng(rng.integers(2**63))
    color = None
    if with_color:
        noise = noise_rng.standard_normal(out.color.shape, dtype=np.float32)
        color = out.color.astype(np.float32) * np.float32(gain) + np.float32(2.0) * noise
        color = np.clip(color, 0, 255).astype(np.uint8)
    flying = {} if clutter is None else dict(flying=clutter.flying_pixels, flying_rng=clutter_rng)
    depth = _render.corrupt_depth(out.depth, rng, **flying) if depth_noise else out.depth
    instances = []
    # a cluttered frame annotates only what is in view (truncation may turn an object out of
    # the frame, a distractor may hide one whole); the plain scene keeps every object
    if clutter is not None:
        seen = np.bincount(out.mask.ravel(), minlength=len(layout) + 1)[1:] > 0
    for slot, ((c, shape, scale, _, _), (r, t)) in enumerate(zip(layout, poses)):
        if clutter is not None and not seen[slot]:
            continue
        vis = bool(out.part_pixels[slot] >= handle_min_pixels) if c == MUG_ID else True
        instances.append(Instance(c, shape, r, t, scale, scale * shape.extents, vis, slot + 1))
    k = np.asarray(intrinsics, np.float64)
    return Frame(depth, out.depth, out.mask, out.coord, color, k, tuple(instances))
