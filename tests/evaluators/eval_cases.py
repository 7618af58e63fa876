"""Hand-built NOCS result dicts for the evaluator tests."""

from fractions import Fraction

import numpy as np

NOCS = {"bottle": 1, "bowl": 2, "camera": 3, "can": 4, "laptop": 5, "mug": 6}


def rot_y(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rot_x(deg):
    a = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def rt(t, rotation=None, scale=1.0):
    """4x4 [s R | t; 0 0 0 1]."""
    out = np.eye(4)
    out[:3, :3] = scale * (np.eye(3) if rotation is None else rotation)
    out[:3, 3] = t
    return out


def image(gts=(), preds=()):
    """gts: (class_name, RT, extents, handle_visible); preds: (class_name, RT, extents, score)."""
    return {
        "gt_class_ids": np.array([NOCS[g[0]] for g in gts], np.int32),
        "gt_RTs": np.array([g[1] for g in gts]).reshape(-1, 4, 4),
        "gt_scales": np.array([g[2] for g in gts], float).reshape(-1, 3),
        "gt_handle_visibility": np.array([g[3] for g in gts], np.int32),
        "gt_bboxes": np.tile([[10, 10, 50, 50]], (len(gts), 1)),
        "pred_class_ids": np.array([NOCS[p[0]] for p in preds], np.int32),
        "pred_RTs": np.array([p[1] for p in preds]).reshape(-1, 4, 4),
        "pred_scales": np.array([p[2] for p in preds], float).reshape(-1, 3),
        "pred_scores": np.array([p[3] for p in preds], np.float32),
        "pred_bboxes": np.tile([[10, 10, 50, 50]], (len(preds), 1)),
    }


# Singular values 1 + d, 1, 1 - d (d = 2^-20 ~ 1e-6, a float32 SVD's orthonormality): for an
# exact copy of R @ SPREAD the exact cosine (tr(R1 R2^T) - 1) / 2 of the evaluators is ~ 1 + 2 d^2,
# an overshoot of some 8,000 float64 ulps of 1, where a float64 rounding of a rotation gives a
# few ulps that a CPU's det / cbrt / matmul kernels may or may not keep.
SPREAD = np.diag([1 + 2.0**-20, 1.0, 1 - 2.0**-20])
MIN_OVERSHOOT = Fraction(1, 10**13)  # ~450 ulps of 1: beyond any IEEE-754 det, cbrt and product


def exact_copy_overshoot(rt_a):
    """A lower bound, in exact rational arithmetic, of cos - 1 for an exact copy of `rt_a`.

    The published evaluators use R = RT[:3, :3] / cbrt(det) and cos = (tr(R1 R2^T) - 1) / 2. For
    R2 = R1, with t = tr(R R^T) and rho = t^3 / (27 det^2) >= 1 (AM-GM on the squared singular
    values), the exact cosine is (3 rho^(1/3) - 1) / 2, and rho^(1/3) - 1 >= (rho - 1) / (3 rho).
    """
    m = [[Fraction(float(x)) for x in row] for row in np.asarray(rt_a)[:3, :3]]
    t = sum(x * x for row in m for x in row)
    det = sum(
        m[0][i] * (m[1][(i + 1) % 3] * m[2][(i + 2) % 3] - m[1][(i + 2) % 3] * m[2][(i + 1) % 3])
        for i in range(3)
    )
    rho = t**3 / (27 * det * det)
    return (rho - 1) / (2 * rho)


BOX = (0.1, 0.3, 0.2)  # non-cubic extents: a 90° spin about y changes the box (x <-> z)
FAR = (2.0, 0.0, 1.0)  # a place far from every GT (IoU 0)


def random_scene(rng, n_gt, n_pred, exact_copies=0.0):
    """A random image: GTs on a table top, predictions near GTs (some of the wrong class).

    exact_copies: the fraction of predictions that copy their GT's RT and extents exactly
    (the draw is skipped at 0, so the random stream is the same as without the option).
    """
    gts, preds = [], []
    names = list(NOCS)
    for _ in range(n_gt):
        t = rng.uniform([-0.3, -0.2, 0.6], [0.3, 0.2, 1.2])
        gts.append((names[rng.integers(6)], rt(t, rot_y(rng.uniform(0, 360))),
                    rng.uniform(0.05, 0.2, 3), int(rng.integers(2))))  # fmt: skip
    for _ in range(n_pred):
        src = gts[rng.integers(len(gts))]
        if exact_copies and rng.random() < exact_copies:
            preds.append((src[0], src[1], src[2], float(rng.integers(1, 6)) / 5))
            continue
        t = src[1][:3, 3] + rng.normal(0, 0.02, 3)
        rot = src[1][:3, :3] @ rot_y(rng.normal(0, 8)) @ rot_x(rng.normal(0, 4))
        name = src[0] if rng.random() < 0.85 else names[rng.integers(6)]
        # scores on a coarse grid so that ties occur
        preds.append((name, rt(t, rot), src[2] * rng.uniform(0.8, 1.2, 3),
                      float(rng.integers(1, 6)) / 5))  # fmt: skip
    return image(gts, preds)


def with_dtypes(result, pred=np.float32, gt=np.float32):
    """A copy of a result dict with the RTs and scales of each side in the given dtype."""
    out = dict(result)
    for side, dtype in (("pred", pred), ("gt", gt)):
        for key in (f"{side}_RTs", f"{side}_scales"):
            out[key] = np.asarray(result[key]).astype(dtype)
    return out
