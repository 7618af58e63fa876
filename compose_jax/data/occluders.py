"""Distractor occluders and border truncation of procedural scenes (``Clutter``, docs/data.md §2.1).

World frame as in ``scenes``: table y = 0, +y up. A distractor is a surface of no category placed
between the camera and one object of the scene: a box, a cylinder or an irregular blob standing
on the table in front of the object (seen from the camera), or a hand-like capsule (a flattened
forearm) reaching from above towards it. Truncation pans or tilts the camera about its centre so
that one object's projected box is cut by an image border. Everything is drawn from the frame's
clutter generator, never from the scene's own, so a frame with every knob off is unchanged.
"""

import functools

import numpy as np
import trimesh

from compose_jax.data import render as _render

KINDS = ("box", "cylinder", "blob", "hand")
_KIND_P = (0.3, 0.25, 0.25, 0.2)
_HAND_RGB = ((0.55, 0.95), (0.38, 0.72), (0.28, 0.6))  # skin-like RGB ranges, r > g > b


@functools.lru_cache(maxsize=8)
def _base_mesh(kind):
    """Unit mesh of a kind: box / cylinder / blob spanning [-0.5, 0.5]^3 (axis +y), the capsule
    along +z from z = 0 to z = 1, its cross-section of radius 0.5."""
    if kind == "box":
        mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=24)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    elif kind == "blob":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    else:
        mesh = trimesh.creation.capsule(height=1.0, radius=0.5, count=[12, 12])
    verts = np.asarray(mesh.vertices, np.float64)
    if kind == "hand":  # z in [-1, 1] (caps included) -> [0, 1]
        verts = verts * [1.0, 1.0, 0.5] + [0.0, 0.0, 0.5]
    return verts, np.asarray(mesh.faces, np.int64)


def _blob_vertices(verts, rng):
    """Radial displacement of the unit sphere by a few random low-order waves (a lumpy stone)."""
    d = verts / np.linalg.norm(verts, axis=1, keepdims=True)
    r = np.ones(len(verts))
    for _ in range(3):
        axis = rng.normal(size=3)
        wave = rng.uniform(2, 5) * d @ (axis / np.linalg.norm(axis)) + rng.uniform(0, 2 * np.pi)
        r += rng.uniform(0.08, 0.22) * np.sin(wave)
    verts = d * r[:, None]
    lo, hi = verts.min(0), verts.max(0)
    return (verts - (lo + hi) / 2) / (hi - lo)  # its box is [-0.5, 0.5]^3 again


def _frame_to(direction):
    """(3, 3) rotation whose third column is the unit vector ``direction``."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def _footprint(obj):
    """(centre xz (2,), radius, height) of a layout entry (category, shape, scale, r_wo, t_wo)."""
    _, shape, scale, _, t_wo = obj
    radius = 0.5 * scale * np.hypot(shape.extents[0], shape.extents[2])
    return t_wo[[0, 2]], radius, scale * shape.extents[1]


def _standing(rng, kind, target, cam_pos, taken):
    """A box / cylinder / blob on the table between the camera and ``target``, or None when no
    spot clear of the other footprints ``taken`` [(xz, radius)] is found in 12 tries.

    Seen from the camera, an occluder of height H standing d in front of the object hides it up
    to about H - d tan(elevation): H is drawn to hide 20-90 % of the object's height, its lateral
    offset to cut its silhouette, not to cover it whole.
    """
    centre, r_obj, h_obj = _footprint(target)
    toward = cam_pos[[0, 2]] - centre
    ground = max(float(np.linalg.norm(toward)), 1e-9)
    toward /= ground
    tan_elev = (cam_pos[1] - 0.5 * h_obj) / ground
    side = np.array([-toward[1], toward[0]])
    half = rng.uniform(0.025, 0.07, 2)
    radius = float(np.hypot(*half))
    for _ in range(12):
        dist = r_obj + radius + rng.uniform(0.005, 0.08)
        spot = centre + dist * toward + rng.uniform(-1.0, 1.0) * r_obj * side
        if all(np.hypot(*(spot - q)) > r + radius + 0.005 for q, r in taken):
            break
    else:
        return None
    height = float(np.clip(rng.uniform(0.2, 0.9) * h_obj + (dist - r_obj) * tan_elev, 0.03, 0.5))
    verts, faces = _base_mesh(kind)
    if kind == "blob":
        verts = _blob_vertices(verts, rng)
    verts = verts * np.array([2 * half[0], height, 2 * half[1]])
    yaw = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    r_wd = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    t_wd = np.array([spot[0], height / 2, spot[1]])
    taken.append((spot, radius))
    return verts, faces, r_wd, t_wd


def _hand(rng, target, cam_pos):
    """A flattened capsule (a forearm and hand) hanging between the camera and ``target``: its
    tip lies just past the object's centre, seen from the camera, and its body crosses the
    object's silhouette towards a random direction of the image, rising rather than sinking
    (so it reaches in from a border, like an arm)."""
    _, shape, scale, _, t_wo = target
    radius = rng.uniform(0.035, 0.05)
    length = rng.uniform(0.3, 0.5)
    ray = cam_pos - t_wo
    dist = float(np.linalg.norm(ray))
    ray /= dist
    side = np.cross(ray, [0.0, 1.0, 0.0])
    side /= max(np.linalg.norm(side), 1e-9)
    up = np.cross(side, ray)  # the image's "up" at the object
    angle = rng.uniform(-0.6, 0.6) * np.pi  # from up, never pointing down
    axis = np.cos(angle) * up + np.sin(angle) * side
    clear = 0.5 * scale + radius + 0.02  # beyond the object's bounding sphere
    along = min(clear + rng.uniform(0.0, 0.15), 0.6 * dist)
    tip = t_wo + along * ray - rng.uniform(0.0, 0.5) * scale * axis
    tip += rng.uniform(-0.3, 0.3) * scale * np.cross(axis, ray)
    tip[1] = max(tip[1], radius + 0.01)
    r_wd = _frame_to(axis)
    verts, faces = _base_mesh("hand")
    verts = verts * np.array([2 * radius, 2 * radius * rng.uniform(0.55, 0.8), length])
    return verts, faces, r_wd, tip


def place_distractors(rng, layout, cam_pos, count):
    """Draw ``count`` distractors in the world frame.

    Args:
      rng: the frame's clutter Generator.
      layout: the scene's objects [(category, shape, scale, r_wo (3, 3), t_wo (3,))].
      cam_pos: (3,) camera position.
      count: distractors to try (a standing one that finds no free spot is dropped).
    Returns:
      list of (vertices (V, 3) in the distractor frame, faces (F, 3), r_wd (3, 3), t_wd (3,),
      face albedo (F, 3) float32).
    """
    taken = [_footprint(o)[:2] for o in layout]
    out = []
    for _ in range(int(count)):
        kind = KINDS[int(rng.choice(len(KINDS), p=_KIND_P))]
        target = layout[int(rng.integers(len(layout)))]
        if kind == "hand":
            placed = _hand(rng, target, cam_pos)
        else:
            placed = _standing(rng, kind, target, cam_pos, taken)
        if placed is None:
            continue
        verts, faces, r_wd, t_wd = placed
        if kind == "hand":
            colour = np.array([rng.uniform(*r) for r in _HAND_RGB])
        else:
            colour = rng.uniform(0.08, 0.92, 3)
        albedo = np.broadcast_to(colour.astype(np.float32), (len(faces), 3))
        out.append((verts, faces, r_wd, t_wd, albedo))
    return out


def to_camera(distractors, r_cw, cam_pos):
    """World-frame distractors -> ``render.RenderedObject`` in the camera frame (scale 1)."""
    return [
        _render.RenderedObject(
            verts,
            faces,
            np.zeros(len(faces), np.int8),
            albedo,
            r_cw @ r_wd,
            r_cw @ (t_wd - cam_pos),
            1.0,
        )
        for verts, faces, r_wd, t_wd, albedo in distractors
    ]


def truncate_view(rng, r_cw, cam_pos, layout, k, image_size, fraction_range):
    """Turn the camera about its centre so that one object is cut by an image border.

    A rotation about the camera's y (x) axis adds the same angle to every point's azimuth
    atan2(x, z) (elevation atan2(y, z)), and u = cx + fx tan(azimuth), so the object's leftmost
    (rightmost, top, bottom) vertex can be put exactly at the pixel that leaves the drawn fraction
    of its projected box outside the frame.

    Args:
      rng: the frame's clutter Generator.
      r_cw: (3, 3) world -> camera rotation (rows = camera axes); cam_pos: (3,).
      layout: the scene's objects; one is drawn.
      k: (4,) fx, fy, cx, cy; image_size: (H, W).
      fraction_range: (low, high) fraction of the box width / height to push outside.
    Returns:
      The new (3, 3) world -> camera rotation (``r_cw`` itself when the turn would bring a vertex
      of the object behind the camera).
    """
    _, shape, scale, r_wo, t_wo = layout[int(rng.integers(len(layout)))]
    edge = int(rng.integers(4))  # left, right, top, bottom
    fraction = rng.uniform(*fraction_range)
    cam = (scale * shape.mesh.vertices @ r_wo.T + t_wo - cam_pos) @ r_cw.T
    axis, f, c, size = (
        (0, k[0], k[2], image_size[1]) if edge < 2 else (1, k[1], k[3], image_size[0])
    )
    angle = np.arctan2(cam[:, axis], cam[:, 2])
    pix = c + f * np.tan(angle)
    extent = pix.max() - pix.min()
    if edge % 2 == 0:  # left / top: the smallest coordinate goes to -fraction * extent
        theta = angle.min() - np.arctan((-fraction * extent - 0.5 - c) / f)
    else:
        theta = angle.max() - np.arctan((size - 0.5 + fraction * extent - c) / f)
    # rotating the camera by theta subtracts theta from every angle
    ct, st = np.cos(theta), np.sin(theta)
    if axis == 0:
        turn = np.array([[ct, 0, -st], [0, 1, 0], [st, 0, ct]])
    else:
        turn = np.array([[1, 0, 0], [0, ct, -st], [0, st, ct]])
    if np.any((cam @ turn.T)[:, 2] < 0.05):
        return r_cw
    return turn @ r_cw


def clutter_view(rng, clutter, layout, r_cw, cam_pos, k, image_size):
    """The frame-level clutter of a scene: the camera turned for truncation (with probability
    ``clutter.truncation``) and the distractors (a count ~ U{clutter.distractors}).

    Returns:
      (r_cw (3, 3), distractors in the world frame as from ``place_distractors``).
    """
    lo, hi = clutter.distractors
    distractors = place_distractors(rng, layout, cam_pos, int(rng.integers(lo, hi + 1)))
    if rng.random() < clutter.truncation:
        r_cw = truncate_view(rng, r_cw, cam_pos, layout, k, image_size, clutter.truncation_range)
    return r_cw, distractors
