"""The four ComPose losses (paper §3.2, §3.4), per example, pure jax.numpy.

Shape letters: B batch, P predicted points, T target points, C candidates, M keypoints.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from compose_jax.conventions import NOCS_SYMMETRIC_IDS
from compose_jax.ops import chamfer_distance, knn_points, remove_symmetric_yaw

SYMMETRIC_CATEGORIES = NOCS_SYMMETRIC_IDS  # bottle, bowl, can (docs/architecture.md §9)


def _safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm with a zero (not NaN) gradient at 0 (double-where)."""
    sq = jnp.sum(x * x, axis=axis)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def canonical_rotation(rotation, category, symmetric_categories=SYMMETRIC_CATEGORIES):
    """GT rotations with the yaw about y removed for the symmetric categories (the peers'
    label canonicalisation; ComPose's NOCS targets and AG-Pose's loss both use it).
    rotation (B, 3, 3), category (B,) int -> (B, 3, 3)."""
    sym = jnp.isin(category, jnp.asarray(tuple(symmetric_categories), dtype=category.dtype))
    return jnp.where(sym[:, None, None], remove_symmetric_yaw(rotation), rotation)


def _check(name, x, ndim, last=None):
    if x.ndim != ndim or (last is not None and x.shape[-1] != last):
        want = f"rank {ndim}" + (f" ending in {last}" if last is not None else "")
        raise ValueError(f"{name} must have {want}, got shape {x.shape}")


def completion_loss(pred: jax.Array, target: jax.Array, *, squared: bool = False) -> jax.Array:
    """CD(pred, target) = mean_x min_y d + mean_y min_x d (paper Eq. CD), d = ||x - y||^2 when
    ``squared`` else ||x - y||.

    Args:
      pred: (B, P, 3) float predicted points (P may be 0: the loss is then 0).
      target: (B, T, 3) float target points, e.g. M_obs.
      squared: squared distances (paper, evaluation) or Euclidean (AG-Pose, training default).

    Returns:
      (B,) float per-example Chamfer distance.
    """
    _check("pred", pred, 3, 3)
    _check("target", target, 3, 3)
    if pred.shape[0] != target.shape[0]:
        raise ValueError(f"pred {pred.shape} and target {target.shape} batch sizes differ")
    if pred.shape[1] == 0:
        return jnp.zeros(pred.shape[:1], pred.dtype)
    return chamfer_distance(pred, target, squared=squared).distance


def score_targets(
    candidates: jax.Array, target: jax.Array, *, temperature: float = 0.05
) -> jax.Array:
    """exp(-d / temperature), d = distance of each candidate to its nearest target point.

    candidates (B, C, 3), target (B, T, 3) -> (B, C), without gradient.
    """
    nearest = knn_points(candidates, target, k=1).dists[..., 0]
    d = jnp.sqrt(jnp.maximum(nearest, 0.0))
    return jax.lax.stop_gradient(jnp.exp(-d / temperature))


def score_loss(
    scores: jax.Array, candidates: jax.Array, target: jax.Array, *, temperature: float = 0.05
) -> jax.Array:
    """L_score = mean_c (scores_c - exp(-d_c / temperature))^2.

    Args:
      scores: (B, C) float predicted candidate scores, or (B, 0) when the network selects no
        candidates (then the loss is 0 whatever the candidates).
      candidates: (B, C, 3) float candidate points.
      target: (B, T, 3) float target points (M_obs).
      temperature: metres, 0.05 in the paper.

    Returns:
      (B,) float.
    """
    _check("scores", scores, 2)
    _check("candidates", candidates, 3, 3)
    if scores.shape[0] != candidates.shape[0]:
        raise ValueError(f"scores {scores.shape} and candidates {candidates.shape} batch differ")
    if scores.shape[1] == 0:  # no selection (PoinTr, no_selection, half_visible): no scores
        return jnp.zeros(scores.shape[:1], scores.dtype)
    if scores.shape != candidates.shape[:2]:
        raise ValueError(f"scores {scores.shape} must be candidates.shape[:2] {candidates.shape}")
    gt = score_targets(jax.lax.stop_gradient(candidates), target, temperature=temperature)
    return jnp.mean((scores - gt) ** 2, axis=1)


def nocs_targets(
    p_kpt: jax.Array,
    rotation: jax.Array,
    translation: jax.Array,
    scale: jax.Array,
    category: jax.Array,
    *,
    symmetric_categories: tuple[int, ...] = SYMMETRIC_CATEGORIES,
) -> jax.Array:
    """O_gt = R_gt^T (P_kpt - t_gt) / ||s_gt||, with the yaw about y removed from R_gt for the
    symmetric categories. Not detached from P_kpt (AG-Pose's target is built from the predicted
    keypoints with gradient, docs/architecture.md §5).

    Args:
      p_kpt: (B, M, 3) float keypoints, camera frame.
      rotation: (B, 3, 3) GT rotation; translation: (B, 3); scale: (B,) = ||size||.
      category: (B,) int category ids.

    Returns:
      (B, M, 3) float NOCS targets.
    """
    _check("p_kpt", p_kpt, 3, 3)
    r = canonical_rotation(rotation, category, symmetric_categories)
    rel = p_kpt - translation[:, None, :]
    return jnp.einsum("bij,bmi->bmj", r, rel, precision="highest") / scale[:, None, None]


def correspondence_loss(o_kpt: jax.Array, o_gt: jax.Array) -> jax.Array:
    """L_corr = mean_m ||O_kpt_m - O_gt_m||_2; o_kpt, o_gt (B, M, 3) -> (B,)."""
    _check("o_kpt", o_kpt, 3, 3)
    if o_kpt.shape != o_gt.shape:
        raise ValueError(f"o_kpt {o_kpt.shape} and o_gt {o_gt.shape} differ")
    return jnp.mean(_safe_norm(o_kpt - o_gt), axis=1)


def pairwise_distances(x: jax.Array) -> jax.Array:
    """x (B, M, 3) -> (B, M, M) Euclidean distances (zero diagonal, finite gradient)."""
    return _safe_norm(x[:, :, None, :] - x[:, None, :, :])


def geometric_consistency_loss(p_kpt: jax.Array, o_kpt: jax.Array, scale: jax.Array) -> jax.Array:
    """L_geo = mean_{m,n} (||P_m - P_n|| / ||s_gt|| - ||O_m - O_n||)^2.

    Args:
      p_kpt: (B, M, 3) float keypoints, camera frame (metres).
      o_kpt: (B, M, 3) float predicted NOCS.
      scale: (B,) float ||s_gt||.

    Returns:
      (B,) float.
    """
    _check("p_kpt", p_kpt, 3, 3)
    if p_kpt.shape != o_kpt.shape or scale.shape != p_kpt.shape[:1]:
        raise ValueError(f"p_kpt {p_kpt.shape}, o_kpt {o_kpt.shape}, scale {scale.shape} mismatch")
    ref = pairwise_distances(p_kpt) / scale[:, None, None]
    return jnp.mean((ref - pairwise_distances(o_kpt)) ** 2, axis=(1, 2))
