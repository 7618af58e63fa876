"""Imperfect instance masks, like a detector's, and the training-time mask perturbation.

A Mask R-CNN mask is not the rendered silhouette: its border sits a few pixels inside or outside
the object, it bleeds onto whatever touches the object (the neighbour, the table) and it has
holes where the object's appearance is ambiguous. ``imperfect_mask`` makes such a mask from the
true one; the points a sample keeps are those of the imperfect mask, its targets (pose, size,
model) stay the true object's. ``mask_perturbation`` chains it with the OccAug edge truncation
(``augment.occlude_mask``, the same function the OccAug test uses) for the training stream.
"""

import numpy as np
from scipy import ndimage

from compose_jax.data.augment import occlude_mask

_REFERENCE_WIDTH = 640  # mask_noise_px is given at this image width


def _disk(radius):
    r = int(radius)
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return yy * yy + xx * xx <= r * r


def _stamp(out, centres, radius, value):
    """Set a disc of ``radius`` pixels around each (row, col) of ``centres`` to ``value``."""
    disk = _disk(radius)
    r = disk.shape[0] // 2
    h, w = out.shape
    for cy, cx in centres:
        y0, x0, y1, x1 = cy - r, cx - r, cy + r + 1, cx + r + 1
        sub = disk[
            max(0, -y0) : disk.shape[0] - max(0, y1 - h),
            max(0, -x0) : disk.shape[1] - max(0, x1 - w),
        ]
        view = out[max(y0, 0) : min(y1, h), max(x0, 0) : min(x1, w)]
        view[sub] = value


def imperfect_mask(mask, rng, *, max_px=3, border=None, bleed=None, holes=None):
    """A detector-like version of a true instance mask.

    Always a border error (erosion or dilation by 1..``max_px`` pixels, equally likely); then,
    each with probability 1/2 unless forced, a blob of 2-5 times that radius bleeding from a
    random border pixel outwards (onto the neighbour or the table), and 1-3 holes of 1-3 times
    that radius inside the mask.

    Args:
      mask: (H, W) bool true instance mask.
      rng: numpy Generator.
      max_px: largest border error, pixels.
      border: force "erode" or "dilate"; bleed / holes: force the blob / the holes on (True) or
        off (False); None draws them (for tests and figures).
    Returns:
      (H, W) bool imperfect mask (may be empty when erosion removes a thin object).
    """
    mask = np.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"mask: expected (H, W) bool, got shape {mask.shape}")
    if int(max_px) < 1:
        raise ValueError(f"max_px: expected >= 1, got {max_px}")
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return mask.copy()
    radius = int(rng.integers(1, int(max_px) + 1))
    border = ("erode", "dilate")[int(rng.integers(2))] if border is None else border
    if border not in ("erode", "dilate"):
        raise ValueError(f"border: expected 'erode' or 'dilate', got {border!r}")
    bleed = rng.random() < 0.5 if bleed is None else bleed
    holes = rng.random() < 0.5 if holes is None else holes
    # work on the mask's box plus the largest reach of a border error or a bleeding blob
    m = 6 * radius + 2
    y0, x0 = max(rows[0] - m, 0), max(cols[0] - m, 0)
    y1, x1 = min(rows[-1] + m + 1, mask.shape[0]), min(cols[-1] + m + 1, mask.shape[1])
    crop = mask[y0:y1, x0:x1]
    op = ndimage.binary_erosion if border == "erode" else ndimage.binary_dilation
    # border_value=1: the image border does not erode a truncated object (its true mask goes on)
    out = op(crop, structure=_disk(radius), border_value=int(border == "erode"))
    if bleed:
        edge = np.argwhere(crop & ~ndimage.binary_erosion(crop))
        if len(edge):
            _stamp(out, edge[rng.integers(len(edge), size=1)], rng.integers(2, 6) * radius, True)
    if holes:
        inside = np.argwhere(crop)
        centres = inside[rng.integers(len(inside), size=int(rng.integers(1, 4)))]
        _stamp(out, centres, int(rng.integers(1, 4)) * radius, False)
    result = np.zeros_like(mask)
    result[y0:y1, x0:x1] = out
    return result


def mask_perturbation(clutter, rng, image_width):
    """The training stream's per-instance mask function, or None when both parts are off.

    Args:
      clutter: ``clutter.Clutter`` (mask_noise, mask_noise_px, occaug_p, occaug_range).
      rng: the item's mask Generator (``clutter.MASK_TAG``).
      image_width: W, to scale ``mask_noise_px`` from 640 px.
    Returns:
      ``fn(mask (H, W) bool) -> (H, W) bool``: with probability ``mask_noise`` an
      ``imperfect_mask``, then with probability ``occaug_p`` an OccAug edge truncation of a
      fraction ~ U(occaug_range).
    """
    if not clutter.masks_on:
        return None
    max_px = max(1, round(clutter.mask_noise_px * image_width / _REFERENCE_WIDTH))

    def perturb(mask):
        if rng.random() < clutter.mask_noise:
            mask = imperfect_mask(mask, rng, max_px=max_px)
        if rng.random() < clutter.occaug_p:
            mask = occlude_mask(mask, rng, fraction=float(rng.uniform(*clutter.occaug_range)))
        return mask

    return perturb
