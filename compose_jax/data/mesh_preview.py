"""A preview sheet of normalised meshes: each in its canonical frame, a few views, NOCS axes.

Each row is one mesh of a ``meshes.MeshLibrary``, rendered by the scene renderer
(``render.render_scene``, no second renderer) from the front (+x), the side (+z), above (+y) and
a three-quarter view, coloured by its NOCS coordinates (r, g, b = x, y, z + 0.5) and with the
canonical axes drawn from the box centre: x red, y green, z blue. A mesh whose orientation file is
right shows green up, red towards the front (mug handle, camera lens, laptop keyboard) in every
row of its category (docs/nocs_frame.md).
"""

import numpy as np
from PIL import Image, ImageDraw

from compose_jax.data import render as _render
from compose_jax.data._constants import CATEGORIES

VIEWS = (("front +x", (1.0, 0.0, 0.0)), ("side +z", (0.0, 0.0, 1.0)),
         ("top +y", (0.0, 1.0, 0.0)), ("3/4", (1.0, 0.7, 1.0)))  # fmt: skip
_AXIS_COLOURS = ((230, 40, 40), (40, 200, 40), (50, 90, 255))
_DIST, _FOCAL = 2.6, 2.3  # camera distance (unit-diagonal objects), focal length in image sides


def _look_at(direction):
    """World -> camera rotation (rows right, down, forward) and eye for a view from ``direction``."""
    d = np.asarray(direction, np.float64)
    eye = _DIST * d / np.linalg.norm(d)
    fwd = -eye / np.linalg.norm(eye)
    hint = np.array([-1.0, 0.0, 0.0]) if abs(fwd[1]) > 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(fwd, hint)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(fwd, right), fwd]), eye


def render_view(shape, direction, size=160):
    """(size, size, 3) uint8 image of a canonical ``shapes.Shape`` seen from ``direction`` with
    its NOCS axes drawn."""
    r, eye = _look_at(direction)
    t = -r @ eye
    k = np.array([_FOCAL * size, _FOCAL * size, (size - 1) / 2, (size - 1) / 2])
    albedo = np.clip(shape.mesh.triangles_center + 0.5, 0, 1).astype(np.float32)
    obj = _render.RenderedObject(shape.mesh.vertices, shape.mesh.faces, shape.part_ids, albedo,
                                 r, t, 1.0)  # fmt: skip
    no_plane = (
        np.array([0.0, 0.0, 1.0]),
        -1.0,
        lambda z, u, v: np.zeros(z.shape + (3,), np.float32),
    )
    light = np.array([0.3, -0.6, -1.0]) / np.linalg.norm([0.3, -0.6, -1.0])
    out = _render.render_scene([obj], k, (size, size), plane=no_plane, light=light, ambient=0.45)
    img = Image.fromarray(out.color)
    draw = ImageDraw.Draw(img)
    ends = np.vstack([np.zeros(3), 0.6 * np.eye(3)]) @ r.T + t
    uv = ends[:, :2] / ends[:, 2:] * k[:2] + k[2:]
    for axis in np.argsort(-ends[1:, 2]):  # farthest first, nearest drawn on top
        tip = tuple(uv[axis + 1])
        draw.line([tuple(uv[0]), tip], fill=_AXIS_COLOURS[axis], width=3)
        draw.text((tip[0] + 2, tip[1] - 5), "xyz"[axis], fill=_AXIS_COLOURS[axis])
    return np.asarray(img)


def preview_sheet(library, out_png, *, size=160, max_meshes=64):
    """Write the preview sheet of ``library`` (``meshes.MeshLibrary``) to ``out_png``.

    Args:
      size: side of one view in pixels.
      max_meshes: rows drawn (the first meshes in (category, path) order); the rest are counted
        in the header.
    Returns:
      the number of meshes drawn.
    Raises:
      ValueError: an empty library (nothing to preview).
    """
    if not library.shapes:
        raise ValueError("preview: no usable mesh to draw; " + "; ".join(library.report()))
    n = min(len(library.shapes), int(max_meshes))
    label_w, head = 220, 18
    sheet = Image.new("RGB", (label_w + size * len(VIEWS), head + size * n), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    more = len(library.shapes) - n
    draw.text((4, 3), f"{n} meshes" + (f" (+{more} not drawn)" if more else ""), fill=(0, 0, 0))
    for j, (name, _) in enumerate(VIEWS):
        draw.text((label_w + j * size + 4, 3), name, fill=(0, 0, 0))
    for i in range(n):
        shape, y = library.shapes[i], head + i * size
        ext = ", ".join(f"{e:.2f}" for e in shape.extents)
        draw.text((4, y + 6), CATEGORIES[shape.category], fill=(0, 0, 0))
        draw.text((4, y + 22), str(library.paths[i])[-34:], fill=(0, 0, 0))
        draw.text((4, y + 38), f"extents x/y/z {ext}", fill=(80, 80, 80))
        for j, (_, direction) in enumerate(VIEWS):
            sheet.paste(
                Image.fromarray(render_view(shape, direction, size)), (label_w + j * size, y)
            )
    sheet.save(out_png)
    return n
