"""L_all = 15 L_com + 1 L_score + 2 L_corr + 1 L_geo (paper §3.4), per example."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from compose_jax.losses._terms import (
    SYMMETRIC_CATEGORIES,
    completion_loss,
    correspondence_loss,
    geometric_consistency_loss,
    nocs_targets,
    score_loss,
)

COMPLETION_TARGETS = ("model", "partial")


class LossWeights(NamedTuple):
    """Balance weights. ``com_miss``/``com_kpt``/``com_dense`` weight the three Chamfer terms inside
    L_com (1 each in the paper; 0 switches one off, e.g. PoinTr/AdaPoinTr put no constraint on
    C_miss)."""

    com: float = 15.0
    score: float = 1.0
    corr: float = 2.0
    geo: float = 1.0
    com_miss: float = 1.0
    com_kpt: float = 1.0
    com_dense: float = 1.0


DEFAULT_WEIGHTS = LossWeights()


def completion_terms(
    output: Any,
    target: jax.Array,
    *,
    weights: LossWeights,
    squared_chamfer: bool,
    chamfer_factor: float,
    score_temperature: float,
) -> dict[str, jax.Array]:
    """The completion module's own terms (unweighted by ``weights.com`` / ``weights.score``):
    L_com's three Chamfer terms and their weighted sum ``com``, and the keypoint-score ``score``.

    Shared by ``compose_loss`` and the two-stage pipeline's objective (losses/two_stage.py).

    Args:
      output: fields c_miss (B, N_miss, 3), p_kpt (B, M, 3), p_com (B, P, 3), scores (B, C),
        candidates (B, C, 3).
      target: (B, T, 3) the completion target (M_obs, or the observed points).
      weights, squared_chamfer, chamfer_factor, score_temperature: as for ``compose_loss``.

    Returns:
      {com_miss, com_kpt, com_dense, com, score}: each (B,).
    """
    w, t = weights, {}
    with jax.named_scope("com"):
        for name, pred in (("miss", output.c_miss), ("kpt", output.p_kpt), ("dense", output.p_com)):
            t[f"com_{name}"] = completion_loss(pred, target, squared=squared_chamfer)
        t["com"] = chamfer_factor * (
            w.com_miss * t["com_miss"] + w.com_kpt * t["com_kpt"] + w.com_dense * t["com_dense"]
        )
    with jax.named_scope("score"):
        t["score"] = score_loss(
            output.scores, output.candidates, target, temperature=score_temperature
        )
    return t


def compose_loss(
    output: Any,
    batch: Mapping[str, jax.Array],
    *,
    weights: LossWeights = DEFAULT_WEIGHTS,
    squared_chamfer: bool = False,
    chamfer_factor: float = 1.0,
    completion_target: str = "model",
    score_temperature: float = 0.05,
    symmetric_categories: tuple[int, ...] = SYMMETRIC_CATEGORIES,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Per-example ComPose loss.

    Args:
      output: a ``ComPoseOutput`` (fields c_miss (B, N_miss, 3), candidates (B, C, 3), scores
        (B, C), p_kpt (B, M, 3), p_com (B, P, 3), o_kpt (B, M, 3)); any object with these fields.
      batch: dict with ``model_obs`` (B, T, 3) M_obs in metres, ``rotation`` (B, 3, 3),
        ``translation`` (B, 3), ``scale`` (B,) = ||size||, ``category`` (B,) int32, and ``points``
        (B, N, 3) when ``completion_target="partial"``.
      weights: ``LossWeights``.
      squared_chamfer: False (default) trains with Euclidean Chamfer: in metres a squared CD is
        ~1e-4 and 15x it would vanish next to L_score/L_corr (docs/architecture.md §14.1; AG-Pose's
        weight 15 is calibrated for the non-squared form). Evaluate completion with squared CD.
      chamfer_factor: multiplies each Chamfer term of L_com. 1.0 (default): CD = the sum of the
        two directional means (paper Eq. CD); 0.5: their average, AG-Pose's form (its
        ``ChamferDis`` returns 0.5 a + 0.5 b under the same weight 15), i.e. half the term.
      completion_target: "model" (M_obs, the paper) or "partial" (the observed points: the
        "Partial Instance" ablation, AG-Pose's reconstruction target). Also the score target.
      score_temperature: metres, 0.05.
      symmetric_categories: category ids whose GT yaw about y is removed for L_corr.

    Returns:
      total (B,) and a dict of (B,) terms: com, com_miss, com_kpt, com_dense, score, corr, geo.
    """
    if completion_target not in COMPLETION_TARGETS:
        raise ValueError(
            f"completion_target must be one of {COMPLETION_TARGETS}, got {completion_target!r}"
        )
    target = batch["model_obs"] if completion_target == "model" else batch["points"]
    w = LossWeights(*weights)
    with jax.named_scope("loss"):
        t = completion_terms(
            output,
            target,
            weights=w,
            squared_chamfer=squared_chamfer,
            chamfer_factor=chamfer_factor,
            score_temperature=score_temperature,
        )
        with jax.named_scope("corr"):
            o_gt = nocs_targets(
                output.p_kpt,
                batch["rotation"],
                batch["translation"],
                batch["scale"],
                batch["category"],
                symmetric_categories=symmetric_categories,
            )
            t["corr"] = correspondence_loss(output.o_kpt, o_gt)
        with jax.named_scope("geo"):
            t["geo"] = geometric_consistency_loss(output.p_kpt, output.o_kpt, batch["scale"])
    total = w.com * t["com"] + w.score * t["score"] + w.corr * t["corr"] + w.geo * t["geo"]
    return total, {k: jnp.asarray(v) for k, v in t.items()}
