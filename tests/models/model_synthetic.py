"""A tiny generator of posed objects for the model tests (independent of compose_jax.data).

Each object is the surface of an axis-aligned box in its canonical (NOCS) frame, with distinct
per-example extents, scaled to unit bbox diagonal and centred. It is posed by a random rotation,
a metric scale of 0.15-0.25 m and a translation ~0.6 m in front of the camera. The partial cloud is
the half of the surface facing the camera (points whose outward normal has a negative camera z),
sampled to ``num_points``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _box_surface(extents, n, rng):
    """n points uniformly on the surface of a centred box, with their outward normals."""
    ex, ey, ez = extents
    areas = np.array([ey * ez, ey * ez, ex * ez, ex * ez, ex * ey, ex * ey])
    face = rng.choice(6, size=n, p=areas / areas.sum())
    u = rng.uniform(-0.5, 0.5, size=(n, 3)) * np.asarray(extents)
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    u[np.arange(n), axis] = sign * np.asarray(extents)[axis] / 2
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = sign
    return u, normals


def make_batch(
    num_examples: int = 4,
    *,
    num_points: int = 128,
    num_model_points: int = 256,
    categories=(2, 4, 5, 2),
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """A batch dict with the CONTRACTS.md keys points, category, rotation, translation, size,
    scale, model_points, model_obs (float32 / int32 numpy)."""
    rng = np.random.default_rng(seed)
    out = {
        k: []
        for k in ("points", "rotation", "translation", "size", "scale", "model_points", "model_obs")
    }
    for _ in range(num_examples):
        extents = rng.uniform(0.3, 1.0, size=3)
        extents /= np.linalg.norm(extents)  # unit bbox diagonal (NOCS)
        rot = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        scale = rng.uniform(0.15, 0.25)
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.5, 0.7)])
        model, _ = _box_surface(extents, num_model_points, rng)
        dense, normals = _box_surface(extents, 8 * num_points, rng)
        cam = scale * dense @ rot.T + t
        facing = (normals @ rot.T)[:, 2] < 0
        visible = cam[facing]
        pick = rng.choice(len(visible), size=num_points, replace=len(visible) < num_points)
        out["points"].append(visible[pick])
        out["rotation"].append(rot)
        out["translation"].append(t)
        out["size"].append(scale * extents)
        out["scale"].append(scale)
        out["model_points"].append(model)
        out["model_obs"].append(scale * model @ rot.T + t)
    batch = {k: np.asarray(v, np.float32) for k, v in out.items()}
    batch["category"] = np.asarray(categories[:num_examples], np.int32)
    return batch
