"""AG-Pose's small parts: the augmentation and its inverse, the 6-D rotation convention, the
config variants (no network is compiled here)."""

import pathlib

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _config_flags import parse_config as parse

from compose_jax.models import AgPoseConfig
from compose_jax.models.agpose_augment import (
    augment_points,
    sample_augmentation,
    unaugment_points,
    unaugment_pose,
)
from compose_jax.ops import rotation_6d_to_matrix
from compose_jax.train.config import apply_variants, base_config, model_config

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")
CONFIGS = pathlib.Path(__file__).resolve().parents[2] / "configs"


def test_augmentation_ranges_and_inverse():
    aug = sample_augmentation(jax.random.key(0), 64)
    assert np.all(np.abs(np.asarray(aug.shift)) <= 0.02)
    assert np.all((np.asarray(aug.scale) >= 0.8) & (np.asarray(aug.scale) <= 1.2))
    r = np.asarray(aug.rotation)
    chex.assert_trees_all_close(
        r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-5
    )
    # every Euler angle within 20 degrees: the rotation angle is at most sqrt(3) * 20 degrees
    angle = np.degrees(np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angle.max() <= np.sqrt(3) * 20 + 1e-3 and angle.max() > 5
    pts = jax.random.normal(jax.random.key(1), (64, 50, 3)) * 0.1
    chex.assert_trees_all_close(unaugment_points(augment_points(pts, aug), aug), pts, atol=1e-6)


def test_pose_predicted_in_the_augmented_frame_maps_back():
    """A pose p = R diag(s) x + t of the centred cloud, seen in the augmented frame as
    (R', t', s'), comes back as (R, t, s) through unaugment_pose."""
    aug = sample_augmentation(jax.random.key(2), 8)
    key = jax.random.split(jax.random.key(3), 3)
    r = rotation_6d_to_matrix(jax.random.normal(key[0], (8, 6)), convention="agpose")
    t = jax.random.normal(key[1], (8, 3)) * 0.05
    s = jax.random.uniform(key[2], (8, 3), minval=0.1, maxval=0.3)
    x = jax.random.uniform(jax.random.key(4), (8, 20, 3), minval=-0.5, maxval=0.5)
    p = jnp.einsum("bij,bnj->bni", r, x * s[:, None]) + t[:, None]
    r_aug = jnp.einsum("bji,bjk->bik", aug.rotation, r)  # dr^T R
    t_aug = jnp.einsum("bji,bj->bi", aug.rotation, t - aug.shift) / aug.scale[:, None]
    s_aug = s / aug.scale[:, None]
    p_aug = jnp.einsum("bij,bnj->bni", r_aug, x * s_aug[:, None]) + t_aug[:, None]
    chex.assert_trees_all_close(p_aug, augment_points(p, aug), atol=1e-6)
    back = unaugment_pose(r_aug, t_aug, s_aug, aug)
    chex.assert_trees_all_close(back, (r, t, s), atol=1e-5)


def test_agpose_rotation_6d_fixes_y_from_the_second_vector():
    d6 = jax.random.normal(jax.random.key(5), (16, 6))
    r = np.asarray(rotation_6d_to_matrix(d6, convention="agpose"))
    v = np.asarray(d6[:, 3:])
    chex.assert_trees_all_close(r[:, :, 1], v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-6)
    chex.assert_trees_all_close(np.linalg.det(r), np.ones(16), atol=1e-5)
    # x lies in the plane of the two vectors, on the side of the first
    assert np.all(np.einsum("bi,bi->b", r[:, :, 0], np.asarray(d6[:, :3])) > 0)
    assert not np.allclose(r, np.asarray(rotation_6d_to_matrix(d6)), atol=1e-3)
    with pytest.raises(ValueError, match="convention"):
        rotation_6d_to_matrix(d6, convention="xy")


@pytest.mark.parametrize("name", ["default.py", "real275.py", "housecat6d.py"])
@pytest.mark.parametrize(
    "variant", ["agpose", "agpose,rgbd", "agpose,runlocal", "rgbd,agpose,runlocal"]
)
def test_agpose_variants_build(name, variant):
    c = parse([f"--config={CONFIGS / name}:{variant}"])
    m = model_config(c)
    assert isinstance(m, AgPoseConfig) and c.model.arch == "agpose"
    rgb = "rgbd" in variant
    tiny = "runlocal" in variant
    assert m.use_rgb == rgb
    point_width = 32 if tiny else 128
    assert m.feature_dim == point_width + (m.image_feature_dim if rgb else 0)
    assert m.kpt_num == (16 if tiny else 96) and m.fps_skip_small_norm
    assert m.num_categories == (10 if name == "housecat6d.py" else 6)
    if rgb and not tiny:
        assert m.feature_dim == 256
        assert m.image_encoder == ("small_cnn" if name == "default.py" else "dinov2")


def test_agpose_variant_refuses_ablations_and_bad_arch():
    with pytest.raises(ValueError, match="agpose"):
        apply_variants(base_config(), "agpose,static_query")
    c = parse([f"--config={CONFIGS / 'default.py'}:agpose"])
    c.model.arch = "posenet"
    with pytest.raises(ValueError, match="posenet"):
        model_config(c)


def test_load_agpose_refuses_a_non_dinov2_image_branch_and_names_missing_keys():
    from compose_jax.models import agpose_tiny_config, load_agpose

    with pytest.raises(ValueError, match="image_encoder='dinov2'"):
        load_agpose({}, config=AgPoseConfig(use_rgb=True, image_encoder="small_cnn"))
    with pytest.raises(ValueError, match=r"missing keys \['GAFA\.GAFA_blocks\.0\."):
        load_agpose({"rgb_extractor.blocks.0.weight": np.zeros(3)}, config=agpose_tiny_config())
