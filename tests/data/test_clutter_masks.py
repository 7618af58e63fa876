"""The cluttered stream's sample-level parts (imperfect masks, training OccAug), its config knobs
and the clutter test split's selection (compose_jax.data.masks, clutter, inference.frames)."""

import dataclasses
import importlib.util
import pathlib

import numpy as np
import pytest

from compose_jax.data import ProceduralDataset
from compose_jax.data.clutter import Clutter
from compose_jax.data.masks import imperfect_mask, mask_perturbation
from compose_jax.data.sample import backproject, frame_samples
from compose_jax.data.visibility import split_statistics, summary_row
from compose_jax.train.config import ConfigError, base_config, validate_config

TINY = dict(image_size=(120, 160), num_points=64, num_model_points=64)
ROOT = pathlib.Path(__file__).resolve().parents[2]


def _disc_mask(shape=(60, 80), centre=(30, 40), radius=15):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return (yy - centre[0]) ** 2 + (xx - centre[1]) ** 2 <= radius**2


def test_imperfect_mask_parts():
    mask = _disc_mask()
    rng = np.random.default_rng(0)
    eroded = imperfect_mask(mask, rng, max_px=3, border="erode", bleed=False, holes=False)
    assert np.all(eroded <= mask) and eroded.sum() < mask.sum()
    dilated = imperfect_mask(mask, rng, max_px=3, border="dilate", bleed=False, holes=False)
    assert np.all(dilated >= mask) and dilated.sum() > mask.sum()
    # dilation never reaches more than max_px from the true mask
    far = _disc_mask(radius=15 + 3 + 1)
    assert not np.any(dilated & ~far)
    holed = imperfect_mask(mask, rng, max_px=3, border="dilate", bleed=False, holes=True)
    assert np.any(mask & ~holed)  # a hole inside the object
    bled = imperfect_mask(mask, rng, max_px=3, border="erode", bleed=True, holes=False)
    assert np.any(bled & ~mask)  # the blob spills past the object's border
    with pytest.raises(ValueError, match="border"):
        imperfect_mask(mask, rng, border="grow")
    with pytest.raises(ValueError, match="mask"):
        imperfect_mask(mask[None], rng)


def _frame_inputs(ds, index):
    frame = ds.frame(index, with_color=False)

    def labels(inst):
        return lambda ext: dict(category=inst.category, rotation=inst.rotation,
                                translation=inst.translation, size=inst.size,
                                model_points=np.zeros((8, 3)), handle_visible=True)  # fmt: skip

    return frame, [(i.mask_id, labels(i)) for i in frame.instances]


def test_points_come_from_the_imperfect_mask_and_targets_stay_true():
    ds = ProceduralDataset(split="train", depth_noise=False, **TINY)
    frame, insts = _frame_inputs(ds, 0)
    seen = {}

    def erode(mask):
        out = imperfect_mask(mask, np.random.default_rng(1), max_px=2, border="erode",
                             bleed=False, holes=False)  # fmt: skip
        seen[int(np.flatnonzero(mask)[0])] = out
        return out

    common = dict(occlusion=0.0, num_points=64, crop_size=32, color=None, augment=False)
    true, _ = frame_samples(frame.depth, frame.mask, frame.intrinsics, insts,
                            np.random.default_rng(2), **common)  # fmt: skip
    noisy, _ = frame_samples(frame.depth, frame.mask, frame.intrinsics, insts,
                             np.random.default_rng(2), mask_fn=erode, **common)  # fmt: skip
    assert noisy and len(noisy) <= len(true)
    kept = np.zeros(frame.mask.shape, bool)
    for m in seen.values():
        kept |= m
    rows, cols = np.nonzero(kept)
    allowed = {
        tuple(p) for p in np.round(backproject(frame.depth, rows, cols, frame.intrinsics), 5)
    }
    for s in noisy:
        # every point is a pixel of an eroded mask: a subset of the object's own pixels
        assert all(tuple(p) in allowed for p in np.round(s["points"].astype(np.float64), 5))
        match = [t for t in true if np.array_equal(t["translation"], s["translation"])]
        assert match, "the eroded sample keeps its instance's pose"
        for key in ("rotation", "size", "scale", "category", "model_obs"):
            np.testing.assert_array_equal(s[key], match[0][key])


def test_mask_noise_and_training_occaug_only_when_augmenting(monkeypatch):
    from compose_jax.data import procedural

    knobs = Clutter(mask_noise=1.0, occaug_p=1.0, occaug_range=(0.5, 0.6))
    assert mask_perturbation(Clutter(), np.random.default_rng(0), 640) is None
    fn = mask_perturbation(knobs, np.random.default_rng(0), 640)
    mask = _disc_mask()
    # OccAug at 50-60 % after the border error: about half the mask is gone
    assert 0.3 < fn(mask).sum() / mask.sum() < 0.6
    plain = ProceduralDataset(split="train", augment=False, **TINY)
    off = dataclasses.replace(plain, clutter=knobs)
    for index in range(2):
        a, b = plain.load_item(index)[0], off.load_item(index)[0]
        assert len(a) == len(b)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x["points"], y["points"])
    perturbed = []

    def spy(clutter, rng, width):
        inner = mask_perturbation(clutter, rng, width)
        return None if inner is None else (lambda m: perturbed.append(m.sum()) or inner(m))

    monkeypatch.setattr(procedural, "mask_perturbation", spy)
    off.load_item(0)
    assert perturbed == []  # not augmenting: the knobs draw nothing
    on = dataclasses.replace(off, augment=True)
    on.load_item(0)
    assert len(perturbed) == len(on.frame(0, with_color=False).instances)
    # and the test split never takes a knob at all
    for split in ("test", "clutter"):
        with pytest.raises(ValueError, match="fixed definition"):
            ProceduralDataset(split=split, clutter=Clutter(occaug_p=0.5))


def _config(variant):
    spec = importlib.util.spec_from_file_location("cfg_default", ROOT / "configs" / "default.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config(variant)


def test_clutter_variant_shapes_the_training_stream_only():
    from compose_jax.train.config import model_config
    from compose_jax.train.data import make_dataset

    c = _config("clutter,long")
    validate_config(c)
    assert c.data.batch_size == 24 and c.data.clutter.distractors == (1, 3)
    mcfg = model_config(c)
    train = make_dataset(c.data, mcfg, "train", 0)
    assert not train.clutter.is_off and train.clutter.masks_on
    for split in ("val", "test"):
        assert make_dataset(c.data, mcfg, split, 0).clutter.is_off
    assert make_dataset(_config("").data, mcfg, "train", 0).clutter.is_off  # default: today's


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("truncation", 1.5, "config.data.clutter.truncation must be a number >= 0"),
        ("distractors", (3, 1), "config.data.clutter.distractors must have low <= high"),
        ("objects", (0, 2), "config.data.clutter.objects must be an integer >= 1"),
        ("occaug_range", (0.2, 1.0), "config.data.clutter.occaug_range must be a number"),
        ("mask_noise_px", 0, "config.data.clutter.mask_noise_px must be an integer >= 1"),
        ("flying_pixels", -0.1, "config.data.clutter.flying_pixels"),
    ],
)
def test_bad_knob_is_a_config_error_naming_it(key, value, match):
    c = base_config()
    c.data.clutter[key] = value
    with pytest.raises(ConfigError, match=match.replace(".", r"\.").replace("(", r"\(")):
        validate_config(c)


def test_unknown_knob_is_named():
    with pytest.raises(ValueError, match="fog: unknown clutter knob"):
        Clutter.from_mapping({"fog": 1.0})
    c = base_config()
    c.data.clutter.fog = 0.5
    with pytest.raises(ConfigError, match="config.data.clutter.fog"):
        validate_config(c)


def test_statistics_rank_the_streams():
    plain = split_statistics(ProceduralDataset(split="train", max_objects=2, **TINY), 4)
    busy = split_statistics(
        ProceduralDataset(split="train", clutter=Clutter(objects=(3, 4), distractors=(2, 3)),
                          **TINY), 4)  # fmt: skip
    rows = summary_row(plain), summary_row(busy)
    assert rows[1]["mean"] < rows[0]["mean"] and rows[1]["instances_per_frame"] > 2
    assert np.all((busy["fractions"] >= 0) & (busy["fractions"] <= 1))
    assert abs(sum(rows[1]["histogram"]) - 100.0) < 1e-6


def test_make_frames_selects_the_clutter_split():
    from compose_jax.inference.frames import make_frames
    from compose_jax.train.config import model_config

    c = _config("runlocal")
    mcfg = model_config(c)
    frame = next(iter(make_frames(c.data, mcfg, occlusion=0.0, num_frames=1, split="clutter")))
    assert frame.name == "results_clutter_0000.pkl"
    assert len(frame.gt["gt_class_ids"]) >= 1
    c.data.dataset = "housecat6d"
    with pytest.raises(ValueError, match="split"):
        make_frames(c.data, mcfg, occlusion=0.0, num_frames=1, split="clutter")
