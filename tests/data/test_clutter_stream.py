"""The cluttered procedural stream's frame-level parts: distractors, truncation, flying pixels,
the unchanged test split, the "clutter" test split and determinism (compose_jax.data.clutter)."""

import dataclasses
import functools
import pathlib
import sys

import numpy as np
import pytest

from compose_jax.data import ProceduralDataset
from compose_jax.data.clutter import CLUTTER_SPLIT, Clutter
from compose_jax.data.render import EDGE_JUMP_M, corrupt_depth
from compose_jax.data.sample import crop_window
from compose_jax.data.visibility import visible_fractions

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import make_stream_fixture as msf  # noqa: E402

TINY = dict(image_size=(120, 160), num_points=64, num_model_points=64)

# What a last-bit difference of the CPU's SIMD paths (Embree's ISA kernels, numpy's SIMD
# transcendentals, BLAS) can move, and no real change of the stream stays within.
PARAM_RTOL, PARAM_ATOL = 1e-6, 1e-9  # drawn scene parameters (float64)
LABEL_RTOL, LABEL_ATOL = 1e-6, 1e-7  # sample labels (float32)
# training augmentation scales the translation about the points' centroid, which a rounded
# millimetre flipping in one of the 1024 points moves by ~1 um / 1024: 1 um absolute
TRANSLATION_ATOL_M = 1e-6
PIXELS_AGREE = 0.999  # masks equal / depth within 1 mm on this fraction of the pixels
# a last-bit difference moves a rounded millimetre only where the depth sits at a rounding
# boundary (~1e-4 of the pixels); a changed draw or noise model moves most of them
MM_EQUAL = 0.99
COLOUR_BLOCKS_AGREE = 0.995  # 8 x 8 colour block means within one level
POINTS_M = 1e-3  # point cloud centroid and extent, metres
EXACT = (
    "frame.category", "frame.instance_id", "frame.mask_id", "frame.handle_visible",
    "frame.mesh_counts", "samples.count", "samples.category", "samples.handle_visible",
)  # fmt: skip
PARAMS = (
    "frame.intrinsics", "frame.rotation", "frame.translation", "frame.scale", "frame.size",
    "frame.extents", "frame.mesh_moments",
)  # fmt: skip
LABELS = ("samples.rotation", "samples.translation", "samples.size", "samples.scale")
POINTS = ("samples.points_centroid", "samples.points_extent", "samples.model_obs_centroid")


@functools.cache
def _reference(split, index, rgb):
    """The case's arrays in tests/data/fixtures/stream_1621b23.npz (make_stream_fixture.py)."""
    prefix = msf.case_name(split, index, rgb) + "."
    with np.load(msf.FIXTURE) as f:
        return {k[len(prefix) :]: f[k] for k in f.files if k.startswith(prefix)}


def _share(ok):
    """Fraction of True in ``ok`` (1 when empty)."""
    return float(np.mean(ok)) if np.size(ok) else 1.0


def assert_stream_matches(ds, index, ref):
    """Frame ``index`` of ``ds`` and its samples (epoch 1) against the stored summaries ``ref``,
    with the tolerances above (AssertionError naming the field otherwise)."""
    frame = ds.frame(index)
    samples, _ = ds.load_item(index, epoch=msf.EPOCH)
    got = {f"frame.{k}": v for k, v in msf.frame_summary(frame).items()}
    got.update({f"samples.{k}": v for k, v in msf.sample_summary(samples).items()})
    assert sorted(got) == sorted(ref)
    for key in EXACT:
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    for key in PARAMS:
        np.testing.assert_allclose(got[key], ref[key], PARAM_RTOL, PARAM_ATOL, err_msg=key)
    agree = got["frame.mask"] == ref["frame.mask"]
    assert _share(agree) >= PIXELS_AGREE, f"masks equal on {_share(agree):.4%}"
    depth = msf.millimetres(frame.depth).astype(np.int64)
    for key, g, on in (
        ("depth_clean_mm", got["frame.depth_clean_mm"], agree),
        ("depth_objects_mm", depth[ref["frame.mask"] > 0], agree[ref["frame.mask"] > 0]),
        ("depth_grid_mm", depth[:: msf.GRID, :: msf.GRID], agree[:: msf.GRID, :: msf.GRID]),
    ):
        diff = np.abs(g.astype(np.int64) - ref[f"frame.{key}"].astype(np.int64))[on]
        assert _share(diff <= 1) >= PIXELS_AGREE, f"{key}: {_share(diff <= 1):.4%} within 1 mm"
        assert _share(diff == 0) >= MM_EQUAL, f"{key}: {_share(diff == 0):.4%} the same mm"
    if "frame.color_blocks" in ref:
        diff = np.abs(got["frame.color_blocks"].astype(np.float64) - ref["frame.color_blocks"])
        assert np.mean(diff <= 1.0) >= COLOUR_BLOCKS_AGREE, f"colour: {np.mean(diff <= 1.0)}"
        np.testing.assert_allclose(
            got["frame.color_instance_mean"], ref["frame.color_instance_mean"], atol=1.0
        )
        np.testing.assert_allclose(got["samples.rgb_mean"], ref["samples.rgb_mean"], atol=0.02)
    for key in LABELS:
        atol = TRANSLATION_ATOL_M if key == "samples.translation" else LABEL_ATOL
        np.testing.assert_allclose(got[key], ref[key], LABEL_RTOL, atol, err_msg=key)
    m_got, m_ref = got["samples.model_points"], ref["samples.model_points"]
    close = np.all(np.abs(m_got - m_ref) <= LABEL_ATOL + LABEL_RTOL * np.abs(m_ref), -1)
    assert close.mean() >= PIXELS_AGREE, f"model_points: {close.mean():.4%} of points close"
    assert np.all(np.abs(got["samples.bbox"] - ref["samples.bbox"]) <= 1), "bbox"
    for key in POINTS:
        np.testing.assert_allclose(got[key], ref[key], atol=POINTS_M, rtol=0, err_msg=key)


@pytest.mark.parametrize("split, index, rgb", msf.CASES)
def test_default_stream_and_test_split_unchanged_since_1621b23(split, index, rgb):
    """The clutter work left the main job's stream and the test split as commit 1621b23 drew
    them (old numbers stay comparable): the fixture holds that code's scene parameters, masks,
    millimetre depth, colour block means and sample labels, compared with tolerances that a
    last-bit difference between CPUs cannot break but a changed draw or pose would."""
    assert_stream_matches(msf.dataset(split, rgb), index, _reference(split, index, rgb))


def _pair(clutter_a, clutter_b, index, **kw):
    a = ProceduralDataset(split="train", clutter=clutter_a, depth_noise=False, **TINY, **kw)
    return a.frame(index, with_color=False), dataclasses.replace(a, clutter=clutter_b).frame(
        index, with_color=False
    )


def test_distractors_occlude_objects_and_stay_out_of_the_masks():
    base = Clutter(objects=(3, 3))
    lowered = 0
    for index in range(8):
        plain, busy = _pair(base, dataclasses.replace(base, distractors=(3, 3)), index)
        v_plain = dict(zip([i.mask_id for i in plain.instances], visible_fractions(plain)[0]))
        v_busy = dict(zip([i.mask_id for i in busy.instances], visible_fractions(busy)[0]))
        for mask_id, v in v_plain.items():
            assert v_busy.get(mask_id, 0.0) <= v + 1e-9
            lowered += v_busy.get(mask_id, 0.0) < v - 0.05
        # the same scene with the occluders in front: masks only lose pixels, and where they
        # do, a nearer surface (the occluder) took the pixel, labelled background (0)
        assert np.all((busy.mask == plain.mask) | (busy.mask == 0))
        lost = (plain.mask > 0) & (busy.mask == 0)
        assert np.all(busy.depth_clean[lost] < plain.depth_clean[lost])
        assert np.all(busy.coord[busy.mask == 0] == 0)
    assert lowered >= 4  # distractors cut some objects by more than 5 % of their silhouette


def test_truncation_cuts_an_object_at_the_border_and_sampling_handles_it():
    ds = ProceduralDataset(split="train", clutter=Clutter(truncation=1.0), augment=False, **TINY)
    plain = dataclasses.replace(ds, clutter=Clutter())
    h, w = TINY["image_size"]
    cut = 0
    for index in range(6):
        frame = ds.frame(index, with_color=False)
        v, border, _ = visible_fractions(frame)
        cut += bool(np.any(border & (v < 0.95)))
        samples, _ = ds.load_item(index)
        for s in samples:
            y1, x1, y2, x2 = (int(x) for x in s["bbox"])
            assert 0 <= y1 < y2 <= h and 0 <= x1 < x2 <= w
            win = crop_window(s["bbox"], (h, w))
            assert win[0] >= 0 and win[1] >= 0 and win[2] <= h and win[3] <= w
            assert s["points"].shape == (64, 3) and np.all(np.isfinite(s["points"]))
            assert np.all(s["points"][:, 2] > 0)
    border_plain = sum(
        visible_fractions(plain.frame(i, with_color=False))[1].sum() for i in range(6)
    )
    assert cut >= 5 and cut > border_plain


def test_flying_pixels_only_at_depth_discontinuities():
    depth = np.full((40, 50), 1.5, np.float32)
    depth[10:30, 15:35] = 0.8  # a box in front of a wall
    rng = np.random.default_rng(0)
    plain = corrupt_depth(depth, np.random.default_rng(1), dropout=0.0, edge_drop=0.0)
    flying = corrupt_depth(depth, np.random.default_rng(1), dropout=0.0, edge_drop=0.0,
                           flying=1.0, flying_rng=rng)  # fmt: skip
    changed = flying != plain
    jump = np.zeros_like(changed)
    jump[1:] |= np.abs(depth[1:] - depth[:-1]) > EDGE_JUMP_M
    jump[:-1] |= np.abs(depth[1:] - depth[:-1]) > EDGE_JUMP_M
    jump[:, 1:] |= np.abs(depth[:, 1:] - depth[:, :-1]) > EDGE_JUMP_M
    jump[:, :-1] |= np.abs(depth[:, 1:] - depth[:, :-1]) > EDGE_JUMP_M
    assert changed.any() and not np.any(changed & ~jump)
    assert changed.sum() > 0.9 * jump.sum()  # probability 1: nearly every boundary pixel
    assert np.all((flying[changed] >= 0.8 - 1e-3) & (flying[changed] <= 1.5 + 1e-3))
    # between the surfaces, not only at either one: mixed pixels float in the gap
    assert np.mean((flying[changed] > 0.85) & (flying[changed] < 1.45)) > 0.5
    # in a frame: the same scene, pixels away from every jump of the clean depth never fly
    off, on = _pair(Clutter(objects=(3, 3)), Clutter(objects=(3, 3), flying_pixels=0.5), 2)
    assert np.array_equal(off.depth_clean, on.depth_clean)


def test_flying_pixels_in_a_noisy_frame_sit_at_occlusion_edges():
    ds = ProceduralDataset(split="train", clutter=Clutter(objects=(3, 3)), **TINY)
    off = ds.frame(1, with_color=False)
    on = dataclasses.replace(ds, clutter=Clutter(objects=(3, 3), flying_pixels=1.0)).frame(
        1, with_color=False
    )
    d = off.depth_clean
    jump = np.zeros(d.shape, bool)
    for a, b in (
        ((slice(1, None),), (slice(None, -1),)),
        ((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
    ):
        j = np.abs(d[a] - d[b]) > EDGE_JUMP_M
        jump[a] |= j
        jump[b] |= j
    changed = on.depth != off.depth
    assert changed.any() and not np.any(changed & ~jump)


def test_clutter_frames_deterministic_by_seed():
    c = Clutter(objects=(2, 4), distractors=(1, 3), truncation=0.5, flying_pixels=0.3)
    ds = ProceduralDataset(split="train", clutter=c, **TINY)
    a, b = ds.frame(3, with_color=False), ds.frame(3, with_color=False)
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.mask, b.mask)
    other = dataclasses.replace(ds, seed=1).frame(3, with_color=False)
    assert not np.array_equal(a.depth, other.depth)
    sa, sb = ds.load_item(3, epoch=2)[0], ds.load_item(3, epoch=2)[0]
    for x, y in zip(sa, sb):
        for key in x:
            np.testing.assert_array_equal(x[key], y[key])


def test_clutter_split_is_fixed_harder_and_uses_test_shapes():
    clutter = ProceduralDataset(split="clutter", max_objects=2, **TINY)
    test = ProceduralDataset(split="test", max_objects=2, **TINY)
    assert clutter.scene_clutter == CLUTTER_SPLIT and test.scene_clutter.is_off
    frames = [clutter.frame(i, with_color=False) for i in range(8)]
    assert {i.shape.instance_id % 10 for f in frames for i in f.instances} == {9}
    v_clutter = np.concatenate([visible_fractions(f)[0] for f in frames])
    v_test = np.concatenate(
        [visible_fractions(test.frame(i, with_color=False))[0] for i in range(8)]
    )
    assert v_clutter.mean() < v_test.mean() - 0.05
    assert np.mean([len(f.instances) for f in frames]) > 2  # CLUTTER_SPLIT's 3-6, not max 2
    # a fixed definition: the dataset's max_objects and no knob change it
    same = ProceduralDataset(split="clutter", max_objects=4, **TINY).frame(0, with_color=False)
    assert np.array_equal(same.depth, frames[0].depth)
    with pytest.raises(ValueError, match="clutter"):
        ProceduralDataset(split="clutter", clutter=Clutter(distractors=(1, 1)))
