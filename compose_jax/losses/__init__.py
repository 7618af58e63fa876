"""ComPose losses: per-example, pure jax.numpy (no flax/optax/orbax/ml_collections).

``compose_loss(output, batch, *, weights, squared_chamfer)`` returns ``(total (B,), terms)``; the
train step takes the batch mean.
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

__all__ = [
    "COMPLETION_TARGETS",
    "SYMMETRIC_CATEGORIES",
    "LossWeights",
    "completion_loss",
    "compose_loss",
    "correspondence_loss",
    "geometric_consistency_loss",
    "nocs_targets",
    "pairwise_distances",
    "score_loss",
    "score_targets",
]
