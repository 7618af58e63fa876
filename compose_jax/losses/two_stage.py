"""The objective of the two-stage completion-then-pose pipeline (models/two_stage.py), per
example, pure jax.numpy.

joint: ``weights.com`` L_com + ``weights.score`` L_score of the completion stage (the terms of
``completion_terms``, as ComPose computes them) + AG-Pose's objective (``agpose_loss``) on its
input, the completion P_com. separate: AG-Pose's objective alone (the completion is frozen).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax

from compose_jax.conventions import NOCS_SYMMETRIC_IDS
from compose_jax.losses._total import LossWeights, completion_terms
from compose_jax.losses.agpose import agpose_loss


def two_stage_loss(
    output: Any,
    batch: Mapping[str, jax.Array],
    *,
    joint: bool,
    weights: LossWeights,
    squared_chamfer: bool = False,
    chamfer_factor: float = 1.0,
    score_temperature: float = 0.05,
    agpose_kwargs: Mapping[str, Any] | None = None,
    symmetric_categories: tuple[int, ...] = NOCS_SYMMETRIC_IDS,
    detach_input_targets: bool = True,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Per-example loss of the cascade.

    Args:
      output: a ``TwoStageOutput`` (completion fields c_miss, candidates, scores, p_kpt, p_com in
        the camera frame; ``pose`` the AG-Pose output; ``pose_points`` its input cloud).
      batch: the training batch (``model_obs`` (B, T, 3) the completion target and AG-Pose's keys:
        rotation, translation, size, category, model_points).
      joint: add the completion's L_com and L_score (end-to-end training).
      weights: ``com`` and ``score`` (and the three Chamfer weights) of the completion terms.
      squared_chamfer, chamfer_factor, score_temperature: as for ``compose_loss``.
      agpose_kwargs: keyword arguments of ``agpose_loss`` (weights, thresholds).
      symmetric_categories: ids whose GT yaw is removed in AG-Pose's pose and NOCS losses.
      detach_input_targets: AG-Pose's objective uses its input cloud as a target twice (the
        keypoint-to-input distance ``cd`` and the reconstruction Chamfer ``recon``); in AG-Pose
        that cloud is data, a constant. Here it is P_com: True (default) keeps it a constant in
        those two targets, so that no term can be lowered by moving the completion onto
        AG-Pose's own reconstruction; the gradients of every term still reach the completion
        through AG-Pose's network, whose input P_com is. False: gradients through the targets
        too. (The undetached form was run for 56 steps of the 800 x 24 budget: L_com rose from
        0.16 to 4.0 in both forms alike, so that rise does not come from this path;
        docs/compare.md.)

    Returns:
      (total (B,), terms): AG-Pose's weighted terms under ``agpose/<name>``; with ``joint`` also
      ``com``, ``com_miss``, ``com_kpt``, ``com_dense`` and ``score`` (unweighted, as
      ``compose_loss`` reports them).
    """
    points = output.pose_points  # AG-Pose's input is P_com
    if detach_input_targets:
        points = jax.lax.stop_gradient(points)
    pose_batch = dict(batch, points=points)
    pose_total, pose_terms = agpose_loss(
        output.pose,
        pose_batch,
        symmetric_categories=symmetric_categories,
        **dict(agpose_kwargs or {}),
    )
    terms = {f"agpose/{k}": v for k, v in pose_terms.items()}
    total = pose_total
    if joint:
        w = LossWeights(*weights)
        with jax.named_scope("loss"):
            comp = completion_terms(
                output,
                batch["model_obs"],
                weights=w,
                squared_chamfer=squared_chamfer,
                chamfer_factor=chamfer_factor,
                score_temperature=score_temperature,
            )
        total = total + w.com * comp["com"] + w.score * comp["score"]
        terms |= comp
    return total, terms
