"""AG-Pose's training losses (``Leeiieeo/AG-Pose: model/Net.py Loss``, ``model/losses.py``), per
example, pure jax.numpy.

``agpose_loss(output, batch, ...) -> (total (B,), terms)``; the terms are the weighted values the
public code logs (pose, nocs, cd, diversity, recon, delta) and the batch mean of ``total`` is the
public ``loss_all`` (every public term is a mean of per-sample values, docs/agpose.md).
Distances are Euclidean, never squared. Norms use the project's ``safe_norm``, whose derivative at
the zero vector is 0 - what PyTorch's ``norm`` backward returns - where ``jnp.linalg.norm`` would
give NaN: the diversity loss always takes the norm of the K zero vectors ``k_i - k_i``.

Shape letters: B batch, N input points, K keypoints, P reconstructed points.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from compose_jax.conventions import NOCS_SYMMETRIC_IDS
from compose_jax.losses._terms import canonical_rotation
from compose_jax.ops import chamfer_distance, knn_points
from compose_jax.ops._validate import safe_norm, safe_sqrt

_HI = jax.lax.Precision.HIGHEST


class AgPoseLossWeights(NamedTuple):
    """Weights of ``config/REAL/camera_real.yaml`` (the same in housecat6d.yaml)."""

    pose: float = 0.3
    nocs: float = 2.0
    cd: float = 2.0
    diversity: float = 10.0
    recon: float = 15.0
    delta: float = 1.0


AGPOSE_LOSS_WEIGHTS = AgPoseLossWeights()


def pose_loss(rotation, translation, size, rotation_gt, translation_gt, size_gt):
    """mean over the 3 columns of ||R_j - R*_j|| + ||t - t*|| + ||s - s*|| -> (B,)."""
    r = jnp.mean(safe_norm(rotation - rotation_gt, axis=-2), axis=-1)
    return r + safe_norm(translation - translation_gt) + safe_norm(size - size_gt)


def keypoint_to_points_loss(keypoints, points):
    """mean over keypoints of the distance to the nearest input point. (B, K, 3), (B, N, 3)."""
    return jnp.mean(safe_sqrt(knn_points(keypoints, points, k=1).dists[..., 0]), axis=-1)


def nocs_loss(nocs, keypoints, rotation_gt, translation_gt, size_gt, *, beta: float = 0.1):
    """Smooth-L1 (beta 0.1) between the predicted keypoint NOCS and the target
    R*^T (k - t*) / (||s*|| + 1e-8) built from the predicted keypoints (not detached), summed
    over xyz, mean over keypoints -> (B,)."""
    rel = (keypoints - translation_gt[:, None, :]) / (safe_norm(size_gt) + 1e-8)[:, None, None]
    target = jnp.einsum("bki,bij->bkj", rel, rotation_gt, precision=_HI)
    diff = jnp.abs(nocs - target)
    per = jnp.where(diff > beta, diff - beta / 2.0, diff * diff / (2.0 * beta))
    return jnp.mean(jnp.sum(per, axis=-1), axis=-1)


def diversity_loss(keypoints, *, threshold: float = 0.01):
    """mean over ordered pairs i != j of max(0, 1 - ||k_i - k_j|| / threshold) -> (B,).

    As the public code: the identity is added to the distances (the diagonal then lies above
    the threshold), values >= threshold are replaced by it (zero gradient), and the sum is
    divided by K (K - 1)."""
    k = keypoints.shape[1]
    d = safe_norm(keypoints[:, :, None, :] - keypoints[:, None, :, :]) + jnp.eye(k)
    d = jnp.where(d >= threshold, threshold, d)
    return jnp.sum(1.0 - d / threshold, axis=(1, 2)) / (k * (k - 1))


def inlier_mask(points, model_points, rotation_gt, translation_gt, size_gt, *, threshold=0.1):
    """AG-Pose's ``pc_mask``: input points whose NOCS, (p - t*) R* / (||s*|| + 1e-8), lie within
    ``threshold`` of the nearest canonical model point. (B, N, 3), (B, M, 3) -> (B, N) bool."""
    rel = (points - translation_gt[:, None, :]) / (safe_norm(size_gt) + 1e-8)[:, None, None]
    qo = jnp.einsum("bni,bij->bnj", rel, rotation_gt, precision=_HI)
    nearest = knn_points(jax.lax.stop_gradient(qo), model_points, k=1).dists[..., 0]
    return jnp.sqrt(nearest) < threshold


def reconstruction_loss(points, reconstruction, *, mask=None):
    """0.5 mean_p min_q ||p - q|| + 0.5 mean_q min_p ||p - q|| over the (masked) input points;
    0 for a sample without a valid point (the public code skips it but still divides by B)."""
    return 0.5 * chamfer_distance(points, reconstruction, squared=False, x_mask=mask).distance


def agpose_loss(
    output,
    batch,
    *,
    weights: AgPoseLossWeights = AGPOSE_LOSS_WEIGHTS,
    diversity_threshold: float = 0.01,
    obj_aware: bool = True,
    outlier_threshold: float = 0.1,
    symmetric_categories: tuple[int, ...] = NOCS_SYMMETRIC_IDS,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The public ``Loss.forward`` per example.

    Args:
      output: ``AgPoseOutput`` (training forward: camera frame, ``recon_delta`` in the network
        frame).
      batch: ``points`` (B, N, 3) the raw input cloud, ``category`` (B,), ``rotation`` (B, 3, 3)
        (canonicalised here for ``symmetric_categories``), ``translation`` (B, 3), ``size`` (B, 3);
        with ``obj_aware`` also ``pc_mask`` (B, N) or ``model_points`` (B, M, 3) to build it.
      weights: the public weights (camera_real.yaml).
      diversity_threshold: ``th`` (0.01 m).
      obj_aware: Chamfer against the inlier points only (REAL275 config) or all (HouseCat6D).
      outlier_threshold: NOCS distance of the inlier mask (0.1, camera_real.yaml).
      symmetric_categories: ids whose GT rotation loses its yaw about y.

    Returns:
      (total (B,), {"pose", "nocs", "cd", "diversity", "recon", "delta": (B,) weighted}).
    """
    with jax.named_scope("loss"):  # the whole loss, as losses/_total.py scopes ComPose's
        pts, kpt = batch["points"], output.keypoints
        rot = canonical_rotation(batch["rotation"], batch["category"], symmetric_categories)
        t_gt, s_gt = batch["translation"], batch["size"]
        mask = None
        if obj_aware:
            mask = batch.get("pc_mask")
            if mask is None:
                if "model_points" not in batch:
                    raise ValueError(
                        "agpose_loss(obj_aware=True) needs batch['pc_mask'] or ['model_points']"
                    )
                mask = inlier_mask(
                    pts, batch["model_points"], rot, t_gt, s_gt, threshold=outlier_threshold
                )
            mask = jnp.asarray(mask).astype(bool)
        terms = {
            "pose": pose_loss(output.rotation, output.translation, output.size, rot, t_gt, s_gt),
            "nocs": nocs_loss(output.keypoint_nocs, kpt, rot, t_gt, s_gt),
            "cd": keypoint_to_points_loss(kpt, pts),
            "diversity": diversity_loss(kpt, threshold=diversity_threshold),
            "recon": reconstruction_loss(pts, output.reconstruction, mask=mask),
            "delta": jnp.mean(safe_norm(output.recon_delta), axis=-1),
        }
        terms = {k: getattr(weights, k) * v for k, v in terms.items()}
        return sum(terms.values()), terms
