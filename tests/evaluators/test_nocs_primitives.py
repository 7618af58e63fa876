"""IoU, AP and matching primitives on cases worked out by hand."""

import numpy as np
import pytest
from eval_cases import MIN_OVERSHOOT, SPREAD, exact_copy_overshoot, rot_y, rt

from compose_jax.evaluators import iou_matches, iou_matrix, pose_errors, pose_matches, voc_ap_rows


def test_legacy_and_aabb_iou_differ_as_derived():
    # Box extents (2, 2, 2) at t = (0, 0, 10) versus the same box moved +1 in x.
    # legacy: corner k with signs (sx, sy, sz) becomes [min(x, y, z), max(x, y, z)] =
    #   A: [min(sx, sy), 10 + sz]   B: [min(1 + sx, sy), 10 + sz]
    #   lengths A: 10, 8, 12, 10, 12, 10, 12, 10;  B: 10, 8, 11, 9, 12, 10, 12, 10, B inside A,
    #   so IoU = prod(B) / prod(A) = (11 * 9) / (12 * 10) = 0.825.
    # aabb: x [-1, 1] vs [0, 2] -> inter 1*2*2 = 4, union 8 + 8 - 4 = 12 -> 1/3.
    a, b = rt((0, 0, 10)), rt((1, 0, 10))
    ext = np.array([[2.0, 2, 2]])
    legacy = iou_matrix(b[None], ext, a[None], ext, np.array([False]), iou_mode="legacy")
    aabb = iou_matrix(b[None], ext, a[None], ext, np.array([False]), iou_mode="aabb")
    assert legacy.dtype == np.float32
    np.testing.assert_allclose(legacy, [[0.825]], rtol=1e-6)
    np.testing.assert_allclose(aabb, [[1 / 3]], rtol=1e-6)


def test_symmetric_iou_spins_the_prediction_about_y():
    # Extents (0.1, 0.3, 0.2); the prediction is the GT spun 90° about y.
    # aabb without symmetry: 0.1 x 0.3 x 0.2 vs 0.2 x 0.3 x 0.1: inter 0.1*0.3*0.1 = 0.003,
    # union 0.006 + 0.006 - 0.003 = 0.009 -> 1/3.  With symmetry, step i = 15 (270°) undoes
    # the spin exactly -> 1.
    gt, pred = rt((0, 0, 1)), rt((0, 0, 1), rot_y(90))
    ext = np.array([[0.1, 0.3, 0.2]])
    for mode in ("legacy", "aabb"):
        sym = iou_matrix(pred[None], ext, gt[None], ext, np.array([True]), iou_mode=mode)
        np.testing.assert_allclose(sym, [[1.0]], atol=1e-6)
    plain = iou_matrix(pred[None], ext, gt[None], ext, np.array([False]), iou_mode="aabb")
    np.testing.assert_allclose(plain, [[1 / 3]], rtol=1e-5)


def test_scale_split_between_rt_and_scales_does_not_matter():
    rot = rot_y(30)
    a = iou_matrix(
        rt((0.1, 0, 1), rot, 2.0)[None],
        np.array([[0.05, 0.1, 0.15]]),
        rt((0, 0, 1))[None],
        np.array([[0.1, 0.2, 0.3]]),
        np.array([False]),
    )
    b = iou_matrix(
        rt((0.1, 0, 1), rot)[None],
        np.array([[0.1, 0.2, 0.3]]),
        rt((0, 0, 1))[None],
        np.array([[0.1, 0.2, 0.3]]),
        np.array([False]),
    )
    np.testing.assert_allclose(a, b, rtol=1e-6)


def test_voc_ap_by_hand():
    # Ranked TP, FP, TP with 4 GTs: precision 1, 1/2, 2/3; recall .25, .25, .5; right-running
    # max of [0, 1, .5, .667, 0] is [1, 1, .667, .667, 0]; recall pads to [0, .25, .25, .5, 1]:
    # AP = .25 * 1 + .25 * 2/3 + .5 * 0 = 0.41667.
    tp = np.array([[True, False, True]])
    ap = voc_ap_rows(tp, np.array([0.9, 0.8, 0.7]), 4)
    np.testing.assert_allclose(ap, [0.25 + 0.25 * 2 / 3], rtol=1e-6)
    # Same matches listed in another order: ranking by score restores the result.
    ap2 = voc_ap_rows(np.array([[True, True, False]]), np.array([0.7, 0.9, 0.8]), 4)
    np.testing.assert_allclose(ap2, ap)


def test_voc_ap_edge_cases():
    assert np.isnan(voc_ap_rows(np.zeros((1, 2), bool), np.array([0.5, 0.4]), 0))[0]
    assert voc_ap_rows(np.zeros((1, 0), bool), np.zeros(0), 0)[0] == 0.0
    assert voc_ap_rows(np.zeros((1, 0), bool), np.zeros(0), 3)[0] == 0.0


def test_voc_ap_ties_stable_puts_later_entry_first():
    # Two predictions with score 1: the first a TP, the second an FP, 2 GTs.
    # stable argsort [0, 1] reversed -> FP first: precision 0, 1/2, recall 0, .5 -> AP .25.
    # The other order (TP first) would give .5 * 1 = .5.
    tp, scores = np.array([[True, False]]), np.array([1.0, 1.0])
    np.testing.assert_allclose(voc_ap_rows(tp, scores, 2, tie_order="stable"), [0.25])
    first = np.argsort(scores)[::-1][0]  # what the published code does on this NumPy
    expected = 0.5 if tp[0, first] else 0.25
    np.testing.assert_allclose(voc_ap_rows(tp, scores, 2, tie_order="numpy"), [expected])
    with pytest.raises(ValueError, match="tie_order"):
        voc_ap_rows(tp, scores, 2, tie_order="random")


def test_iou_matching_is_strict_and_takes_best_unmatched():
    # pred 0 (higher score) IoUs [0.5, 0.8]; pred 1 IoUs [0.6, 0.9].
    # tau 0.5: p0 takes GT1 (0.8); p1's best unmatched is GT0 (0.6 > 0.5) -> both TP.
    # tau 0.6: p1's best unmatched GT0 has IoU == 0.6 -> not strictly above -> FP.
    # tau 0.85: p0's best (0.8) fails; p1 takes GT1 (0.9).
    ious = np.array([[0.5, 0.8], [0.6, 0.9]], np.float32)
    tp, gt_idx, gt_matched = iou_matches(
        ious, np.array([0.5, float(np.float32(0.6)), 0.85]), tie_order="numpy"
    )
    np.testing.assert_array_equal(tp, [[True, True], [True, False], [False, True]])
    assert gt_idx[0, 0] == 1 and gt_idx[0, 1] == 0 and gt_idx[2, 1] == 1
    np.testing.assert_array_equal(gt_matched, [[True, True], [False, True], [False, True]])


def test_pose_matching_prefers_smallest_degree_plus_cm():
    # pred 0: GT0 (4°, 1 cm) sum 5, GT1 (1°, 1 cm) sum 2 -> takes GT1.
    # pred 1: GT0 (4°, 1 cm), GT1 (1°, 0.5 cm): GT1 taken, so GT0 at (5°, 2 cm): TP;
    #   at (2°, 2 cm) GT0's 4° fails -> FP.  A NaN angle passes every threshold.
    errors = np.array([[[4, 1], [1, 1]], [[4, 1], [1, 0.5]]], float)
    tp = pose_matches(errors, np.array([5.0, 2.0]), np.array([2.0, 2.0]), tie_order="numpy")
    np.testing.assert_array_equal(tp, [[True, True], [True, False]])
    nan = pose_matches(
        np.array([[[np.nan, 1.0]]]), np.array([5.0]), np.array([2.0]), tie_order="numpy"
    )
    assert nan[0, 0]


def test_pose_errors_symmetric_and_general():
    # GT identity; prediction spun 90° about y and shifted 3 cm, then tilted 10° about x.
    gt = rt((0, 0, 1))
    pred = rt((0.03, 0, 1), rot_y(90))
    err_general = pose_errors(pred[None], gt[None], np.array([False]), arccos_clip="general")
    err_sym = pose_errors(pred[None], gt[None], np.array([True]), arccos_clip="general")
    np.testing.assert_allclose(err_general[0, 0], [90.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(err_sym[0, 0], [0.0, 3.0], atol=1e-6)
    # The scale in the RT is divided out by cbrt(det).
    scaled = pose_errors(
        rt((0.03, 0, 1), rot_y(90), 0.3)[None], gt[None], np.array([False]), arccos_clip="general"
    )
    np.testing.assert_allclose(scaled, err_general, atol=1e-9)


def test_unclipped_exact_copy_can_be_nan():
    # An exact copy whose (tr(R R^T) - 1) / 2 exceeds 1 by construction (exact arithmetic, with a
    # margin no CPU's rounding can undo): NOCS 2019 ("none") gives NaN, the clipped presets 0°.
    # (Searching for a float64 rotation whose trace happens to round above 3 found one on one
    # CPU, but after det / cbrt the evaluator's cosine is such a CPU's last bits.)
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    r = rt((0, 0, 1), q * np.sign(np.linalg.det(q)) @ SPREAD)
    assert exact_copy_overshoot(r) > MIN_OVERSHOOT
    none = pose_errors(r[None], r[None], np.array([False]), arccos_clip="none")
    clipped = pose_errors(r[None], r[None], np.array([False]), arccos_clip="general")
    assert np.isnan(none[0, 0, 0]) and clipped[0, 0, 0] == 0.0


@pytest.mark.parametrize(
    "gt_t,pred_t,half,legacy,aabb",
    [
        ((0, 0, 0.5), (0.02, 0, 0.5), False, 0.90, 0.58),
        ((0, 0, 1.0), (0.02, 0, 1.0), False, 0.95, 0.58),
        ((0, 0, 1.0), (0.05, 0, 1.0), False, 0.89, 0.20),
        ((0, 0, 0.8), (0, 0, 0.8), True, 0.67, 0.13),
        ((0, 0, 0.8), (0, 0.03, 0.8), False, 0.91, None),
        ((0.3, 0.2, 0.8), (0.3, 0.23, 0.8), False, 0.69, None),
    ],
)
def test_matches_the_published_code_table(gt_t, pred_t, half, legacy, aabb):
    # docs/nocs_eval.md §5.1 lists these IoUs (2 decimals) from running the published code on a
    # "box with scale 0.15 m" without giving its extents; extents 0.15 * (0.5, 0.6, 0.633)
    # reproduce all ten values, and the legacy values depend on position as that table says.
    ext = np.array([[0.075, 0.09, 0.095]])
    pred_ext = ext / 2 if half else ext
    args = (rt(pred_t)[None], pred_ext, rt(gt_t)[None], ext, np.array([False]))
    assert abs(float(iou_matrix(*args, iou_mode="legacy")[0, 0]) - legacy) <= 0.005
    if aabb is not None:  # 0.125 is printed as 0.13
        assert abs(float(iou_matrix(*args, iou_mode="aabb")[0, 0]) - aabb) <= 0.005 + 1e-6
