"""The training objective of a run: `config.loss` + the model's ablation switches -> the
keyword arguments of `compose_loss`, and the per-example loss / validation functions the jitted
steps call (both through the one model call, `compose_jax.models.apply`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import ml_collections

from compose_jax import ops
from compose_jax.diagnose import rotation_error_deg
from compose_jax.losses import LossWeights, agpose_loss, compose_loss
from compose_jax.losses.two_stage import two_stage_loss
from compose_jax.models import AgPoseConfig, AgPoseOutput, ComPoseConfig, apply
from compose_jax.models.two_stage import TwoStageConfig, TwoStageOutput
from compose_jax.train.config import LOSS_DEFAULTS

__all__ = ["agpose_loss_kwargs", "category_names", "eval_fn", "loss_fn", "loss_kwargs", "objective"]


def agpose_loss_kwargs() -> dict[str, Any]:
    """Keyword arguments of `losses.agpose_loss`: the public REAL275 config (camera_real.yaml:
    weights 0.3 / 2 / 2 / 10 / 15 / 1, th 0.01, obj_aware with outlier_th 0.1; docs/agpose.md).
    The run's `config.loss` section (ComPose's weights) does not apply to AG-Pose."""
    return {"obj_aware": True, "diversity_threshold": 0.01, "outlier_threshold": 0.1}


def loss_kwargs(
    model: ComPoseConfig | AgPoseConfig, loss: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Keyword arguments of `compose_loss` for a network and the run's loss settings
    (`agpose_loss_kwargs()` for an AgPoseConfig).

    Args:
      model: the ComPoseConfig; its ablation switches change the objective: PoinTr/AdaPoinTr drop
        the C_miss constraint, AdaPoinTr also the score supervision, no dense completion drops
        the P_com term, no consistency drops L_geo, partial instance targets the observed points.
      loss: `config.loss` (weights (com, score, corr, geo), squared_chamfer, chamfer_factor,
        score_temperature); missing keys take `LOSS_DEFAULTS`.
    """
    if isinstance(model, AgPoseConfig):
        return agpose_loss_kwargs()
    if isinstance(model, TwoStageConfig):  # the completion's L_com / L_score + AG-Pose's
        kw = loss_kwargs(model.completion, loss)
        kw.pop("completion_target")
        return kw | {"joint": model.mode == "joint", "agpose_kwargs": agpose_loss_kwargs()}
    if not isinstance(model, ComPoseConfig):
        raise ValueError(f"model must be a ComPoseConfig, got {type(model).__name__}")
    settings = dict(LOSS_DEFAULTS)
    settings.update(dict(loss or {}))
    com, score, corr, geo = (float(w) for w in settings["weights"])
    weights = LossWeights(com=com, score=score, corr=corr, geo=geo)
    if model.completion in ("pointr", "adapointr"):
        weights = weights._replace(com_miss=0.0)
    if model.completion == "adapointr":
        weights = weights._replace(score=0.0)
    if not model.dense_completion:
        weights = weights._replace(com_dense=0.0)
    if not model.relation_consistency:
        weights = weights._replace(geo=0.0)
    return {
        "weights": weights,
        "squared_chamfer": bool(settings["squared_chamfer"]),
        "chamfer_factor": float(settings["chamfer_factor"]),
        "score_temperature": float(settings["score_temperature"]),
        "completion_target": "partial" if model.completion == "partial_instance" else "model",
    }


def objective(output, batch, kwargs):
    """(per-example total (B,), terms) of the network's own loss: `agpose_loss` for an
    `AgPoseOutput`, `compose_loss` otherwise."""
    if isinstance(output, AgPoseOutput):
        return agpose_loss(output, batch, **kwargs)
    if isinstance(output, TwoStageOutput):
        return two_stage_loss(output, batch, **kwargs)
    return compose_loss(output, batch, **kwargs)


def loss_fn(model, batch, key, *, kwargs):
    """The train step's loss: (per-example total (B,), terms) of the network's objective.
    ComPose draws no randomness (no dropout; FPS starts at index 0); AG-Pose draws its
    in-network augmentation from `key`."""
    return objective(apply(model, batch, key=key), batch, kwargs)


# per-category validation rows: "<metric>/<category>", averaged over "n/<category>" examples
_PER_CATEGORY = ("rot_err_deg", "trans_err_cm", "acc_5deg_2cm", "acc_10deg_5cm")


def eval_fn(model, batch, *, kwargs, symmetric, category_names=()):
    """Per-example validation metrics: losses, pose errors, accuracy at 5°2cm / 10°5cm, CD;
    with `category_names`, also each of `_PER_CATEGORY` masked to one category ("rot_err_deg/mug")
    and that category's indicator ("n/mug"), which `compose_jax.train.loop._validate` turns into means over
    the category's examples."""
    out = apply(model, batch)
    total, terms = objective(out, batch, kwargs)
    cat = batch["category"]
    rot_deg = rotation_error_deg(
        out.rotation, batch["rotation"], cat, batch.get("handle_visible"), symmetric
    )
    trans_cm = 100.0 * jnp.linalg.norm(out.translation - batch["translation"], axis=-1)
    cd = ops.chamfer_distance(out.p_com, batch["model_obs"], squared=True).distance
    metrics = {
        "loss": total,
        **terms,
        "rot_err_deg": rot_deg,
        "trans_err_cm": trans_cm,
        "acc_5deg_2cm": ((rot_deg <= 5) & (trans_cm <= 2)).astype(jnp.float32),
        "acc_10deg_5cm": ((rot_deg <= 10) & (trans_cm <= 5)).astype(jnp.float32),
        "scale_rel_err": jnp.abs(out.scale / batch["scale"] - 1.0),
        "cd_x1e3": 1e3 * cd,
    }
    for c, name in enumerate(category_names):
        is_c = (cat == c).astype(jnp.float32)
        metrics[f"n/{name}"] = is_c
        for key in _PER_CATEGORY:
            metrics[f"{key}/{name}"] = metrics[key].astype(jnp.float32) * is_c
    return metrics


def category_names(config: ml_collections.ConfigDict) -> tuple[str, ...]:
    """Names of the model's categories for the per-category validation rows."""
    from compose_jax.data import categories_of

    names = categories_of(config.data.dataset)
    n = int(config.model.num_categories)
    return tuple(names[:n]) if len(names) >= n else tuple(f"category{i}" for i in range(n))
