"""The complete-input oracle (`data.input_cloud = "complete"`, ComPose Fig. 2)."""

import dataclasses

import numpy as np
import pytest
import trimesh

from compose_jax.data import ProceduralDataset
from compose_jax.data.nocs import NocsDataset
from compose_jax.data.scenes import cached_shape
from compose_jax.inference.frames import make_frames
from compose_jax.train.config import ConfigError, apply_variants, base_config, validate_config


def _nearest(a, b):
    """(len(a),) distance from each row of a to its nearest row of b."""
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min(1)


def _pair(small, **kw):
    base = ProceduralDataset(split="val", augment=False, **small, **kw)
    return base, dataclasses.replace(base, input_cloud="complete")


def test_complete_cloud_lies_on_the_posed_surface_and_covers_it(small):
    partial, oracle = _pair(small)
    (p_samples, p_skip), (o_samples, o_skip) = partial.load_item(1), oracle.load_item(1)
    assert p_skip == o_skip and len(p_samples) == len(o_samples) > 0
    frame = oracle.frame(1)
    cover_o, cover_p = [], []
    for p, o in zip(p_samples, o_samples):
        for key in ("rotation", "translation", "size", "scale", "model_obs", "category", "bbox"):
            np.testing.assert_array_equal(p[key], o[key])  # same instance, same labels
        assert o["points"].shape == p["points"].shape and o["points"].dtype == np.float32
        inst = next(i for i in frame.instances if np.allclose(i.translation, o["translation"]))
        canon = (o["points"].astype(np.float64) - o["translation"]) @ o["rotation"] / o["scale"]
        mesh = cached_shape(inst.category, inst.shape.instance_id).mesh
        _, dist, _ = trimesh.proximity.closest_point(mesh, canon)
        assert dist.max() < 1e-4  # on the unit-diagonal surface, posed by s R x + t
        # it covers the whole object (the back included), the partial cloud does not: the 90th
        # percentile of the model points' distance to the input cloud is smaller
        cover_o.append(np.percentile(_nearest(o["model_obs"], o["points"]), 90))
        cover_p.append(np.percentile(_nearest(p["model_obs"], p["points"]), 90))
        assert cover_o[-1] < cover_p[-1]
        # a fresh draw from the surface, not the L_com target
        assert _nearest(o["points"], o["model_obs"]).max() > 1e-4
    assert sum(cover_o) < 0.75 * sum(cover_p)


def test_oracle_keeps_every_other_random_choice_under_augmentation_and_occaug(small):
    partial, oracle = _pair(small, occlusion=0.25)
    partial = dataclasses.replace(partial, split="train", augment=True)
    oracle = dataclasses.replace(oracle, split="train", augment=True)
    (p_samples, p_skip), (o_samples, o_skip) = partial.load_item(3), oracle.load_item(3)
    assert p_skip == o_skip and len(p_samples) == len(o_samples) > 0
    frame = oracle.frame(3)
    assert len({i.category for i in frame.instances}) == len(frame.instances)
    for p, o in zip(p_samples, o_samples):
        np.testing.assert_array_equal(p["rotation"], o["rotation"])
        # augmentation moves model_obs about the input's centroid, so it differs between the two
        # only by a translation; the oracle's points still lie on its (augmented) object
        shift = (o["model_obs"] - p["model_obs"]).mean(0)
        np.testing.assert_allclose(o["model_obs"], p["model_obs"] + shift, atol=1e-5)
        inst = next(i for i in frame.instances if i.category == int(o["category"]))
        canon = (o["points"].astype(np.float64) - o["translation"]) @ o["rotation"] / o["scale"]
        mesh = cached_shape(inst.category, inst.shape.instance_id).mesh
        _, dist, _ = trimesh.proximity.closest_point(mesh, canon)
        assert dist.max() * float(o["scale"]) <= 0.005 + 1e-5  # the point noise is clipped at 5 mm


def test_oracle_is_depth_only_and_names_bad_values(small):
    with pytest.raises(ValueError, match="depth-only"):
        ProceduralDataset(split="val", with_rgb=True, input_cloud="complete", **small)
    with pytest.raises(ValueError, match="input_cloud"):
        ProceduralDataset(split="val", input_cloud="full", **small)


def test_config_validation_of_input_cloud():
    def config(**data):
        c = apply_variants(base_config(), "depth,runlocal")
        c.data.update(data)
        return c

    validate_config(config(input_cloud="complete"))  # depth-only procedural: fine
    with pytest.raises(ConfigError, match=r"config\.data\.input_cloud must be one of"):
        validate_config(config(input_cloud="gt"))
    rgbd = config(input_cloud="complete")
    rgbd.model.use_rgb = True
    with pytest.raises(ConfigError, match=r"config\.data\.input_cloud='complete'.*depth-only"):
        validate_config(rgbd)
    with pytest.raises(ConfigError, match="object surfaces"):
        validate_config(config(input_cloud="complete", dataset="housecat6d"))


def test_nocs_layout_oracle_draws_from_the_model_points(camera_root, small):
    kw = dict(root=str(camera_root), source="camera", split="val", augment=False, **small)
    partial = NocsDataset(**kw)
    oracle = NocsDataset(**kw, input_cloud="complete")
    (p_samples, _), (o_samples, _) = partial.load_item(0), oracle.load_item(0)
    assert len(p_samples) == len(o_samples) > 0
    for p, o in zip(p_samples, o_samples):
        np.testing.assert_array_equal(p["model_obs"], o["model_obs"])
        # every oracle point is a posed model point; the partial cloud is not (depth noise)
        assert _nearest(o["points"], o["model_obs"]).max() < 1e-5
        assert _nearest(p["points"], p["model_obs"]).max() > 1e-4
    with pytest.raises(ValueError, match="GT-mask frames"):
        NocsDataset(**kw, input_cloud="complete", masks="mrcnn").detection_samples(0)


def test_evaluation_frames_carry_the_oracle_input():
    c = apply_variants(base_config(), "depth,runlocal")
    c.model.num_points = 64
    frames = {}
    for cloud in ("partial", "complete"):
        c.data.input_cloud = cloud
        frames[cloud] = next(iter(make_frames(c.data, c.model, occlusion=0.0, num_frames=1)))
    p, o = frames["partial"], frames["complete"]
    for key in p.gt:
        np.testing.assert_array_equal(p.gt[key], o.gt[key])
    assert len(p.inputs) == len(o.inputs) > 0
    for a, b in zip(p.inputs, o.inputs):
        assert a["gt_index"] == b["gt_index"]
        assert b["points"].shape == (64, 3)
        assert not np.allclose(a["points"], b["points"])
