"""Augmentation keeps points, M_obs and the GT pose consistent; OccAug cuts from one edge."""

import numpy as np
import pytest

from compose_jax.data import augment_sample, jitter_colour, occlude_mask
from compose_jax.data.augment import euler_rotation


def _sample(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    r = q * np.sign(np.linalg.det(q))
    t = np.array([0.05, -0.02, 0.7])
    m = rng.uniform(-0.3, 0.3, (50, 3))
    size = np.array([0.1, 0.2, 0.1])
    s = np.linalg.norm(size)
    obs = s * m @ r.T + t
    return {
        "points": obs[:30].astype(np.float32),
        "model_points": m.astype(np.float32),
        "model_obs": obs.astype(np.float32),
        "rotation": r.astype(np.float32),
        "translation": t.astype(np.float32),
        "size": size.astype(np.float32),
        "scale": np.float32(s),
        "rgb": rng.normal(size=(8, 8, 3)).astype(np.float32) * 0.5,
    }


def test_augmentation_is_consistent():
    rng = np.random.default_rng(0)
    s = _sample(rng)
    for seed in range(5):
        a = augment_sample(s, np.random.default_rng(seed))
        np.testing.assert_allclose(a["rotation"] @ a["rotation"].T, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(a["scale"], np.linalg.norm(a["size"]), rtol=1e-5)
        np.testing.assert_allclose(
            a["model_obs"],
            a["scale"] * s["model_points"] @ a["rotation"].T + a["translation"],
            atol=1e-5,
        )
        # points got the same motion as M_obs, up to the clipped 1 mm noise
        err = np.abs(a["points"] - a["model_obs"][:30])
        assert err.max() <= 0.005 + 1e-6 and err.max() > 0
        assert 0.8 <= a["scale"] / s["scale"] <= 1.2
        rel = a["rotation"] @ s["rotation"].T
        assert (
            np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))) <= 20 * np.sqrt(3) + 1e-3
        )
        assert not np.allclose(a["rgb"], s["rgb"])
    np.testing.assert_array_equal(
        augment_sample(s, np.random.default_rng(3))["points"],
        augment_sample(s, np.random.default_rng(3))["points"],
    )


def test_euler_and_colour_jitter_ranges():
    r = euler_rotation([0.1, 0.0, 0.0])
    np.testing.assert_allclose(r @ [0, 1, 0], [0, np.cos(0.1), np.sin(0.1)], atol=1e-12)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    rgb = ((np.random.default_rng(0).random((6, 6, 3)) - mean) / std).astype(np.float32)
    out = jitter_colour(rgb, np.random.default_rng(1)) * std + mean
    assert out.min() >= -1e-6 and out.max() <= 1 + 1e-6


@pytest.mark.parametrize("edge", ["top", "bottom", "left", "right"])
def test_occlusion_cuts_a_quarter_from_the_edge(edge):
    mask = np.zeros((40, 50), bool)
    mask[5:35, 10:40] = True
    mask[12:18, 20:28] = False
    out = occlude_mask(mask, np.random.default_rng(0), fraction=0.25, edge=edge)
    removed = mask & ~out
    assert not np.any(out & ~mask)
    frac = removed.sum() / mask.sum()
    assert 0.25 <= frac < 0.25 + 30 / mask.sum() + 1e-9  # at most one extra row / column
    rows, cols = np.nonzero(out)
    rr, rc = np.nonzero(removed)
    if edge == "top":
        assert rr.max() < rows.min()
    elif edge == "bottom":
        assert rr.min() > rows.max()
    elif edge == "left":
        assert rc.max() < cols.min()
    else:
        assert rc.min() > cols.max()


def test_occlusion_random_edge_and_errors():
    mask = np.ones((20, 20), bool)
    kinds = set()
    for seed in range(20):
        out = occlude_mask(mask, np.random.default_rng(seed))
        kinds.add((out[0].any(), out[-1].any(), out[:, 0].any(), out[:, -1].any()))
    assert len(kinds) == 4
    with pytest.raises(ValueError, match="fraction"):
        occlude_mask(mask, np.random.default_rng(0), fraction=1.0)
    with pytest.raises(ValueError, match="edge"):
        occlude_mask(mask, np.random.default_rng(0), edge="middle")
