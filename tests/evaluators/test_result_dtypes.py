"""Result pickles are scored in their own dtypes, as the published numpy evaluators score them.

The published `compute_degree_cm_mAP` (hughw19/NOCS_CVPR2019 utils.py; the same in SPD and
Self-DPDN / AG-Pose) only wraps the pickle's arrays in `np.array`, so a float32 pickle (Self-DPDN
and AG-Pose write their float32 network outputs) is scored in float32 under NumPy 2's promotion
rules. Casting it to float64 changes results: a float32 rotation is orthonormal only to about
1e-7, and for an exact copy (tr(R1 R2^T) - 1) / 2 is then >= 1 in exact arithmetic (the sum of
the squared singular values is at least 3 det^(2/3)), by some 1e-15: float32 rounds that away and
gives cos = 1.0, 0°, float64 keeps it, cos > 1, NaN with the unclipped NOCS 2019 arccos.

Which way the last bits round depends on the CPU (`det` and the 3x3 product go through LAPACK /
BLAS kernels, `cbrt` through a SIMD path chosen per CPU): for the nearest float32 copy of a
rotation the exact overshoot is some 5e-16, about two ulps of 1, and float64 gave exactly 1.0 on
an AMD EPYC without AVX-512. So the case is constructed, not found: the float32 rotation here is
orthonormal to 1e-6 (as a float32 SVD's output is), its exact overshoot is verified with rational
arithmetic to exceed 1e-13 (some 450 ulps of 1, far beyond the few ulps that any IEEE-754 det,
cbrt and product can be off by), so float64 overshoots on every machine; that float32 rounds it
to exactly 1.0 is a last-bit outcome, so the rotation is the first of a fixed list for which this
machine's float32 does (60 of the 64 on the project's CPU).
"""

import functools
import pickle

import numpy as np
import pytest
from eval_cases import (
    BOX,
    MIN_OVERSHOOT,
    NOCS,
    SPREAD,
    exact_copy_overshoot,
    image,
    random_scene,
    rot_x,
    rot_y,
    rt,
    with_dtypes,
)
from nocs_reference import _err, _sym_iou, reference_aps

from compose_jax.evaluators import (
    compute_nocs_metrics,
    iou_matrix,
    normalize_result,
    pose_errors,
    read_result_pickle,
    score_results_dir,
    write_result_pickle,
)

CAMERA = NOCS["camera"] - 1


def _cos(rt_a, rt_b):
    """(tr(R_a R_b^T) - 1) / 2 with the published expressions, in the inputs' dtypes."""
    r1 = rt_a[:3, :3] / np.cbrt(np.linalg.det(rt_a[:3, :3]))
    r2 = rt_b[:3, :3] / np.cbrt(np.linalg.det(rt_b[:3, :3]))
    return (np.trace(r1 @ r2.transpose()) - 1) / 2


@functools.cache
def _overshooting_rotation():
    """(Q, float32 GT RT): float64 provably overshoots, this machine's float32 gives cos = 1."""
    for k in range(64):
        q = rot_y(40 + 7 * k) @ rot_x(30 + 11 * k)
        a = rt((0, 0, 1), q @ SPREAD).astype(np.float32)
        a64 = a.astype(np.float64)
        assert exact_copy_overshoot(a) > MIN_OVERSHOOT  # by construction, on any machine
        assert _cos(a64, a64.copy()) > 1.0  # hence in float64 (error bound some 1e-14)
        if _cos(a, a.copy()) == np.float32(1.0):
            return q @ SPREAD, a
    pytest.skip("no rotation of the list rounds to cos = 1.0 in this machine's float32")


def _dump(path, result):
    """A plain pickle of `result`, as the published tools write it (`cPickle.dump`)."""
    with open(path, "wb") as f:
        pickle.dump(result, f)
    return path


def _exact_copy_image():
    # camera GT 1 m in front; the prediction is the same float32 RT.
    a = _overshooting_rotation()[1]
    return with_dtypes(image([("camera", a, BOX, 1)], [("camera", a.copy(), BOX, 0.9)]))


def test_float32_exact_copy_is_zero_degrees_not_nan(tmp_path):
    res = _exact_copy_image()
    a32 = res["gt_RTs"][0]
    # The premise: float32 gives cos = 1 exactly, the same values in float64 overshoot.
    assert _cos(a32, a32.copy()) == np.float32(1.0)
    assert _cos(a32.astype(np.float64), a32.astype(np.float64)) > 1.0
    back = read_result_pickle(_dump(tmp_path / "results_a.pkl", res))[0]
    for clip in ("none", "general", "both"):  # NOCS 2019 has no clip: float64 would give NaN
        err = pose_errors(back["pred_RTs"], back["gt_RTs"], np.array([False]), arccos_clip=clip)
        np.testing.assert_array_equal(err, [[[0.0, 0.0]]])
        assert _err(back["pred_RTs"][0], back["gt_RTs"][0], False, clip) == (0.0, 0.0)
    assert back["pred_RTs"].dtype == np.float32 and back["gt_RTs"].dtype == np.float32
    m, _ = score_results_dir(tmp_path, preset="nocs2019")
    assert m.num_gated[CAMERA] == 1 and np.all(m.pose_ap[CAMERA] == 1.0)  # matched everywhere


def _two_cameras():
    """Two camera GTs 1.5 cm and 1° apart; p1 copies GT A exactly, p2 is 1 cm from A.

    IoU matching (both presets): p1 (0.9) takes A (IoU 1), p2 (0.8) takes B (2.5 cm away, IoU
    well above 0.1), so the pose APs see both pairs. Pose errors (degrees, cm):
        p1: A (0, 0)      B (1, 1.5)
        p2: A (0.5, 1)    B (0.5, 2.5)
    At 5°2cm, float32 (the published code on this pickle): p1 visits A first (sum 0) and takes it;
    p2 finds A taken and B 2.5 cm > 2 cm away: TP, FP with 2 gated GTs -> AP = 0.5.
    Float64 without clip: p1-A is NaN, argsort puts it last, p1 takes B (1°, 1.5 cm) and p2 then
    takes A (0.5°, 1 cm): two TPs -> AP = 1.
    """
    q, a32 = _overshooting_rotation()
    a = a32.astype(np.float64)  # float32-exact values
    b = rt((0.015, 0, 1), q @ rot_x(1.0))
    p2 = rt((-0.01, 0, 1), q @ rot_x(0.5))
    return image([("camera", a, BOX, 1), ("camera", b, BOX, 1)],
                 [("camera", a, BOX, 0.9), ("camera", p2, BOX, 0.8)])  # fmt: skip


def _camera_pose_aps(tmp_path, res, preset):
    m, _ = score_results_dir(_dump(tmp_path / "results_x.pkl", res).parent, preset=preset)
    clip = {"nocs2019": "none", "dpdn": "general"}[preset]
    _, ref = reference_aps([res], m.iou_thresholds, m.pose_thresholds, clip=clip)
    np.testing.assert_array_equal(m.pose_ap[CAMERA], ref[CAMERA])  # the transcription agrees
    assert m.num_gated[CAMERA] == 2 and np.all(m.iou_ap[CAMERA] == 1.0)
    return dict(zip(m.columns[len(m.iou_thresholds) :], m.pose_ap[CAMERA], strict=True))


def test_float32_two_cameras_score_as_the_published_code(tmp_path):
    res = with_dtypes(_two_cameras())
    ap = _camera_pose_aps(tmp_path, res, "nocs2019")
    assert ap["5°2cm"] == 0.5 and ap["10°2cm"] == 0.5  # float64 scoring gave 1.0 here
    assert ap["5°5cm"] == 1.0 and ap["10°5cm"] == 1.0  # at 5 cm p2 reaches B
    assert _camera_pose_aps(tmp_path, res, "dpdn")["5°2cm"] == 0.5  # clipped: 0° either way


def test_float64_pickle_keeps_the_old_results(tmp_path):
    # The same values saved as float64: the published code computes in float64, p1-A is NaN
    # under NOCS 2019 and 5°2cm is 1.0, as this project always gave; clipped (dpdn) 0.5.
    res = with_dtypes(_two_cameras(), np.float64, np.float64)
    ap = _camera_pose_aps(tmp_path, res, "nocs2019")
    assert ap["5°2cm"] == 1.0 and ap["10°2cm"] == 1.0 and ap["5°5cm"] == 1.0
    assert _camera_pose_aps(tmp_path, res, "dpdn")["5°2cm"] == 0.5
    err = pose_errors(res["pred_RTs"], res["gt_RTs"], np.array([False, False]), arccos_clip="none")
    assert np.isnan(err[0, 0, 0]) and err.dtype == np.float64


def test_dtypes_are_kept_array_by_array(tmp_path):
    res = _two_cameras()
    res.update(
        gt_RTs=res["gt_RTs"].astype(np.float64),
        gt_scales=res["gt_scales"].astype(np.float32),
        pred_RTs=res["pred_RTs"].astype(np.float32),
        pred_scales=res["pred_scales"].astype(np.float64),
        pred_scores=res["pred_scores"].astype(np.float32),
        pred_bboxes=res["pred_bboxes"].astype(np.int32),
    )
    back = read_result_pickle(_dump(tmp_path / "results_m.pkl", res))[0]
    for key in ("gt_RTs", "gt_scales", "pred_RTs", "pred_scales", "pred_scores", "pred_bboxes"):
        assert back[key].dtype == res[key].dtype, key
        np.testing.assert_array_equal(back[key], res[key])
    # Not float32 / float64: read as float64 (what the published code promotes ints to).
    res.update(gt_scales=[[1, 2, 3], [1, 1, 1]], pred_scores=np.array([1, 0], np.int64))
    back = normalize_result(res)
    assert back["gt_scales"].dtype == np.float64 and back["pred_scores"].dtype == np.float64
    assert back["gt_class_ids"].dtype == np.int64


def test_write_result_pickle_keeps_the_given_dtypes(tmp_path):
    f32 = with_dtypes(_two_cameras())
    f64 = with_dtypes(_two_cameras(), np.float64, np.float64)
    for name, res in (("a", f32), ("b", f64)):
        path = tmp_path / f"results_{name}.pkl"
        write_result_pickle(path, res)
        with open(path, "rb") as f:
            raw = pickle.load(f)  # a published reader
        for key in ("gt_RTs", "gt_scales", "pred_RTs", "pred_scales"):
            assert raw[key].dtype == res[key].dtype, key
        assert raw["pred_scores"].dtype == np.float32 and raw["pred_class_ids"].dtype == np.int32
        back = read_result_pickle(path)[0]
        for key, value in normalize_result(res).items():  # the round trip is exact
            assert back[key].dtype == value.dtype, key
            np.testing.assert_array_equal(back[key], value)
    m, _ = score_results_dir(tmp_path, preset="nocs2019", tie_order="stable")
    direct = compute_nocs_metrics([f32, f64], preset="nocs2019", tie_order="stable")
    assert m.table() == direct.table()


@pytest.mark.parametrize("pred,gt", [(np.float32, np.float32), (np.float32, np.float64),
                                     (np.float64, np.float32)])  # fmt: skip
def test_ious_and_pose_errors_equal_the_transcription_bit_for_bit(pred, gt):
    # Per pair, the vectorised IoU and the pose-error loop give the very bits of the literal
    # transcription of the published functions (nocs_reference), in every dtype combination.
    rng = np.random.default_rng(5)
    for _ in range(15):
        r = with_dtypes(random_scene(rng, 4, 6, exact_copies=0.3), pred, gt)
        sym = np.array([True, False, True, False])
        pairs = [(i, j) for i in range(6) for j in range(4)]
        for mode in ("legacy", "aabb"):
            got = iou_matrix(r["pred_RTs"], r["pred_scales"], r["gt_RTs"], r["gt_scales"], sym,
                             iou_mode=mode)  # fmt: skip
            ref = [_sym_iou(r["pred_RTs"][i], r["gt_RTs"][j], r["pred_scales"][i],
                            r["gt_scales"][j], sym[j], mode) for i, j in pairs]  # fmt: skip
            np.testing.assert_array_equal(got.ravel(), np.array(ref, np.float32))
        for clip in ("none", "general", "both"):
            got = pose_errors(r["pred_RTs"], r["gt_RTs"], sym, arccos_clip=clip)
            ref = [_err(r["pred_RTs"][i], r["gt_RTs"][j], sym[j], clip) for i, j in pairs]
            np.testing.assert_array_equal(got.reshape(-1, 2), np.array(ref, np.float64))


@pytest.mark.parametrize("preset,clip", [("nocs2019", "none"), ("dpdn", "general"),
                                         ("spd", "both")])  # fmt: skip
def test_float32_result_sets_match_the_transcription(preset, clip):
    rng = np.random.default_rng(11)
    imgs = [with_dtypes(random_scene(rng, int(rng.integers(1, 5)), int(rng.integers(0, 6)),
                                     exact_copies=0.3)) for _ in range(12)]  # fmt: skip
    m = compute_nocs_metrics(imgs, preset=preset, tie_order="stable", curves=False)
    ref_iou, ref_pose = reference_aps(imgs, m.iou_thresholds, m.pose_thresholds, clip=clip)
    np.testing.assert_allclose(m.iou_ap, ref_iou, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.pose_ap, ref_pose, rtol=0, atol=1e-12)
    assert 0 < np.nanmean(m.pose_ap) < 1
