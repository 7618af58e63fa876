"""ComPose losses: per-example, pure jax.numpy (no flax/optax/orbax/ml_collections).

``compose_loss(output, batch, *, weights, squared_chamfer)`` returns ``(total (B,), terms)``; the
train step takes the batch mean. ``agpose_loss`` (losses/agpose.py) is the AG-Pose baseline's
objective in the same per-example form.
"""

from compose_jax.losses._terms import (
    SYMMETRIC_CATEGORIES,
    completion_loss,
    correspondence_loss,
    geometric_consistency_loss,
    nocs_targets,
    pairwise_distances,
    score_loss,
    score_targets,
)
from compose_jax.losses._total import COMPLETION_TARGETS, LossWeights, compose_loss
from compose_jax.losses.agpose import AgPoseLossWeights, agpose_loss

__all__ = [
    "COMPLETION_TARGETS",
    "AgPoseLossWeights",
    "SYMMETRIC_CATEGORIES",
    "LossWeights",
    "agpose_loss",
    "completion_loss",
    "compose_loss",
    "correspondence_loss",
    "geometric_consistency_loss",
    "nocs_targets",
    "pairwise_distances",
    "score_loss",
    "score_targets",
]
