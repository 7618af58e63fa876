"""Depth, instance-mask, NOCS-map and colour rendering by ray casting (trimesh + embreex).

Only the pixels inside the union of the objects' projected boxes are ray cast against the object
meshes (embree BVH, docs/jax_idioms.md §9); the support plane is intersected analytically everywhere.
Camera frame is OpenCV's: x right, y down, z forward; a pixel (u, v) looks along
((u - cx) / fx, (v - cy) / fy, 1), so the hit's z is the depth.
"""

import functools
from typing import NamedTuple

import numpy as np
import trimesh


class RenderedObject(NamedTuple):
    """An object placed in the camera frame: y = scale * rotation @ x + translation."""

    vertices: np.ndarray  # (V, 3) float64 canonical vertices
    faces: np.ndarray  # (F, 3) int
    part_ids: np.ndarray  # (F,) int8
    face_albedo: np.ndarray  # (F, 3) float32 in [0, 1]
    rotation: np.ndarray  # (3, 3) float64
    translation: np.ndarray  # (3,) float64
    scale: float


class Render(NamedTuple):
    depth: np.ndarray  # (H, W) float32 metres, 0 = no surface
    mask: np.ndarray  # (H, W) int16, 0 background, i + 1 for object i
    coord: np.ndarray  # (H, W, 3) float32 canonical coordinates of object pixels (0 elsewhere)
    color: np.ndarray | None  # (H, W, 3) uint8 RGB (None without colour)
    part_pixels: np.ndarray  # (num_objects,) int64 pixels showing part 1 of each object


def _project_box(obj, k, image_size):
    """Pixel rectangle [v0, u0, v1, u1) covering the object's projected bbox, or None."""
    lo, hi = obj.vertices.min(0), obj.vertices.max(0)
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
    cam = obj.scale * corners @ obj.rotation.T + obj.translation
    if np.any(cam[:, 2] <= 1e-3):
        return (0, 0, image_size[0], image_size[1])
    u = k[0] * cam[:, 0] / cam[:, 2] + k[2]
    v = k[1] * cam[:, 1] / cam[:, 2] + k[3]
    box = (
        int(np.floor(v.min())) - 1,
        int(np.floor(u.min())) - 1,
        int(np.ceil(v.max())) + 2,
        int(np.ceil(u.max())) + 2,
    )
    box = (max(box[0], 0), max(box[1], 0), min(box[2], image_size[0]), min(box[3], image_size[1]))
    return box if box[2] > box[0] and box[3] > box[1] else None


def silhouette_pixels(obj, k):
    """Pixels whose centre ray hits ``obj`` rendered alone on an unbounded image plane (its part
    beyond the frame's border included); the denominator of ``visibility.visible_fractions``.

    Args:
      obj: ``RenderedObject`` in front of the camera; k: (4,) fx, fy, cx, cy.
    Returns:
      int pixel count.
    """
    verts = obj.scale * obj.vertices @ obj.rotation.T + obj.translation
    if np.any(verts[:, 2] <= 1e-3):
        raise ValueError("obj: expected every vertex in front of the camera (z > 0)")
    # a triangle projects inside the triangle of its projected vertices: their box bounds it
    u = k[0] * verts[:, 0] / verts[:, 2] + k[2]
    v = k[1] * verts[:, 1] / verts[:, 2] + k[3]
    uu, vv = np.meshgrid(np.arange(np.floor(u.min()), np.ceil(u.max()) + 1),
                         np.arange(np.floor(v.min()), np.ceil(v.max()) + 1))  # fmt: skip
    rays = np.stack([(uu - k[2]) / k[0], (vv - k[3]) / k[1], np.ones_like(uu)], -1).reshape(-1, 3)
    mesh = trimesh.Trimesh(verts, obj.faces, process=False)
    return int(np.count_nonzero(mesh.ray.intersects_any(np.zeros_like(rays), rays)))


def _shade(albedo, normals, dirs, light, ambient):
    """Lambert + ambient shading. albedo (P, 3), normals (P, 3), dirs (P, 3) view rays."""
    n = normals * np.where(np.sum(normals * dirs, 1, keepdims=True) > 0, -1.0, 1.0)
    lam = np.clip(n @ light, 0.0, None)[:, None]
    return albedo * (ambient + (1.0 - ambient) * lam)


def render_scene(
    objects,
    k,
    image_size,
    *,
    plane,
    light,
    ambient=0.35,
    max_depth=3.0,
    with_color=True,
    occluders=(),
):
    """Ray cast objects standing on a plane.

    Args:
      objects: sequence of ``RenderedObject``.
      occluders: sequence of ``RenderedObject`` of no instance (distractors): rendered into depth
        and colour like the objects, but their pixels stay 0 in ``mask`` and ``coord``.
      k: (4,) float (fx, fy, cx, cy).
      image_size: (H, W).
      plane: (normal (3,), offset float, colour_fn) with plane points x satisfying n·x = offset in
        the camera frame; colour_fn(z (H, W), a (W,), b (H,)) maps the plane depth of pixel rays
        (a_u, b_v, 1) to (H, W, 3) float32 albedo.
      light: (3,) float unit vector towards the light, camera frame.
      with_color: shade the colour image (skipped for depth-only data: ``color`` is then None).
    Returns:
      ``Render``.
    """
    h, w = image_size
    mask = np.zeros((h, w), np.int16)
    coord = np.zeros((h, w, 3), np.float32)
    part_pixels = np.zeros(len(objects), np.int64)
    dirs = _pixel_rays(tuple(float(x) for x in k), (h, w))
    # ray (a_u, b_v, 1) is separable, so per-pixel plane terms are sums of a row and a column
    ray_u, ray_v = dirs[0, :, 0].astype(np.float32), dirs[:, 0, 1].astype(np.float32)

    normal, offset, colour_fn = plane
    n32 = np.asarray(normal, np.float32)
    denom = n32[0] * ray_u[None, :] + n32[1] * ray_v[:, None] + n32[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z_plane = np.where(np.abs(denom) > 1e-9, np.float32(offset) / denom, np.float32(0))
    plane_hit = (z_plane > 0) & (z_plane < max_depth)
    depth = np.where(plane_hit, z_plane, np.float32(0)).astype(np.float64)
    color = None
    if with_color:
        # flat plane: one Lambert factor for all its pixels (normal turned towards the camera)
        n_cam = normal if offset < 0 else -normal
        lam = np.float32(ambient + (1.0 - ambient) * max(float(n_cam @ light), 0.0))
        # background beyond the plane: a dim vertical gradient
        back = (0.25 + 0.2 * np.arange(h, dtype=np.float32) / h)[:, None, None] * np.array(
            [0.8, 0.85, 1.0], np.float32
        )
        texture = colour_fn(z_plane, ray_u, ray_v) * lam
        color = np.where(plane_hit[..., None], texture, back).astype(np.float32)

    everything = list(objects) + list(occluders)
    hits = _cast_objects(everything, k, image_size, dirs)
    if hits is not None:
        obj, local, rv, ru, loc, normals = hits
        keep = (loc[:, 2] < depth[rv, ru]) | ~plane_hit[rv, ru]
        obj, local, rv, ru, loc, normals = (x[keep] for x in hits)
        depth[rv, ru] = loc[:, 2]
        mask[rv, ru] = np.where(obj < len(objects), obj + 1, 0)
        albedo = np.zeros((len(obj), 3))
        for i, o in enumerate(everything):
            sel = obj == i
            albedo[sel] = o.face_albedo[local[sel]]
            if i >= len(objects):
                continue
            coord[rv[sel], ru[sel]] = (loc[sel] - o.translation) @ o.rotation / o.scale
            part_pixels[i] = int(np.sum(o.part_ids[local[sel]] == 1))
        if with_color:
            color[rv, ru] = _shade(albedo, normals, dirs[rv, ru], light, ambient)
    color8 = (np.clip(color, 0, 1) * 255 + 0.5).astype(np.uint8) if with_color else None
    return Render(depth.astype(np.float32), mask, coord, color8, part_pixels)


def _cast_objects(objects, k, image_size, dirs):
    """Ray cast the pixels of the objects' projected boxes against all object meshes.

    Returns (object index, local face index, row, col, hit (P, 3), face normal (P, 3)) per hit
    pixel, or None when nothing is in view.
    """
    boxes = [_project_box(o, k, image_size) for o in objects]
    live = [i for i, b in enumerate(boxes) if b is not None]
    if not live:
        return None
    # only the pixels of some object's box (not of their bounding rectangle) can hit a mesh;
    # a ray's hit does not depend on the other rays cast, so this changes no pixel
    covered = np.zeros(image_size, bool)
    for i in live:
        b0, b1, b2, b3 = boxes[i]
        covered[b0:b2, b1:b3] = True
    pixels = np.flatnonzero(covered)
    verts, faces, owner, local, offset = [], [], [], [], 0
    for i in live:
        o = objects[i]
        verts.append(o.scale * o.vertices @ o.rotation.T + o.translation)
        faces.append(o.faces + offset)
        owner.append(np.full(len(o.faces), i))
        local.append(np.arange(len(o.faces)))
        offset += len(o.vertices)
    mesh = trimesh.Trimesh(np.vstack(verts), np.vstack(faces), process=False)
    rays = dirs.reshape(-1, 3)[pixels]
    tri, ray, loc = mesh.ray.intersects_id(
        np.zeros_like(rays), rays, multiple_hits=False, return_locations=True
    )
    if len(tri) == 0:
        return None
    rv, ru = np.divmod(pixels[ray], image_size[1])
    owner, local = np.concatenate(owner), np.concatenate(local)
    return owner[tri], local[tri], rv, ru, loc, mesh.face_normals[tri]


@functools.lru_cache(maxsize=8)
def _pixel_rays(k, image_size):
    """(H, W, 3) float64 ray directions with unit z for intrinsics k = (fx, fy, cx, cy)."""
    h, w = image_size
    vv, uu = np.mgrid[0:h, 0:w]
    dirs = np.stack([(uu - k[2]) / k[0], (vv - k[3]) / k[1], np.ones((h, w))], -1)
    dirs.setflags(write=False)
    return dirs


EDGE_JUMP_M = 0.02
"""A depth jump larger than this between neighbouring pixels is an occlusion boundary."""


def corrupt_depth(
    depth,
    rng,
    *,
    noise_m=0.001,
    quad_noise=0.0015,
    dropout=0.01,
    edge_drop=0.5,
    flying=0.0,
    flying_rng=None,
):
    """Sensor-like depth: Gaussian noise growing with z², mm quantisation, missing pixels, and
    optionally flying pixels at occlusion boundaries.

    Args:
      depth: (H, W) float32 metres, 0 = missing.
      rng: numpy Generator.
      dropout: probability of a missing pixel anywhere; edge_drop: of a missing pixel where the
        depth jumps by more than ``EDGE_JUMP_M`` to the pixel above or to the left.
      flying: probability that a pixel whose depth jumps by more than ``EDGE_JUMP_M`` to one
        of its 4 neighbours becomes a mixed ("flying") pixel: a depth drawn uniformly between
        the nearest and the farthest of its own and its neighbours' depths, as a time-of-flight
        or stereo sensor returns where fore- and background share a pixel. 0 (default) draws
        nothing, so the result is that of the sensor model without them.
      flying_rng: Generator of the flying pixels (default ``rng``, after its other draws).
    Returns:
      (H, W) float32 corrupted depth (0 = missing).
    """
    depth = np.asarray(depth, np.float32)
    valid = depth > 0
    noise = rng.standard_normal(depth.shape, dtype=np.float32)
    noisy = depth + noise * (np.float32(noise_m) + np.float32(quad_noise) * depth * depth)
    noisy = np.round(noisy * np.float32(1000.0)) / np.float32(1000.0)
    grad = np.zeros_like(depth)
    np.maximum(np.abs(depth[1:] - depth[:-1]), grad[1:], out=grad[1:])
    np.maximum(np.abs(depth[:, 1:] - depth[:, :-1]), grad[:, 1:], out=grad[:, 1:])
    u = rng.random((2,) + depth.shape, dtype=np.float32)
    edges = (grad > EDGE_JUMP_M) & (u[0] < edge_drop)
    drop = u[1] < dropout
    out = np.where(valid & ~edges & ~drop & (noisy > 0), noisy, 0.0).astype(np.float32)
    if flying > 0:
        out = _flying_pixels(depth, out, rng if flying_rng is None else flying_rng, flying)
    return out


def _flying_pixels(clean, out, rng, probability):
    """Replace a ``probability`` share of the boundary pixels of ``clean`` (valid pixels whose
    depth and their 4 neighbours' valid depths span more than EDGE_JUMP_M) by a depth drawn
    uniformly between the nearest and the farthest of those depths (mm-quantised)."""
    h, w = clean.shape
    jump_v = np.abs(clean[1:] - clean[:-1]) > EDGE_JUMP_M
    jump_h = np.abs(clean[:, 1:] - clean[:, :-1]) > EDGE_JUMP_M
    cand = np.zeros((h, w), bool)
    cand[1:] |= jump_v
    cand[:-1] |= jump_v
    cand[:, 1:] |= jump_h
    cand[:, :-1] |= jump_h
    rows, cols = np.nonzero(cand & (clean > 0))
    pad = np.pad(clean, 1)  # 0 (no depth) outside the image
    around = np.stack([pad[rows + 1 + dr, cols + 1 + dc]
                       for dr, dc in ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))])  # fmt: skip
    far = around.max(0)
    near = np.where(around > 0, around, np.float32(np.inf)).min(0)
    u = rng.random((2, len(rows)), dtype=np.float32)
    pick = (far - near > EDGE_JUMP_M) & (u[0] < probability)
    mixed = near[pick] + u[1][pick] * (far[pick] - near[pick])
    out = out.copy()
    out[rows[pick], cols[pick]] = np.round(mixed * np.float32(1000.0)) / np.float32(1000.0)
    return out
