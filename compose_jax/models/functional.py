"""The functional boundary: build once, ``nnx.split`` once, then pure functions over pytrees.

    model = create_model(config, nnx.Rngs(0))
    graphdef, params, rest = split_model(model)          # rest: BatchNorm statistics
    out, rest = forward(graphdef, params, rest, batch, train=True)   # inside jax.jit / grad
    out = apply(model, batch)                                        # a live module

``apply`` is the one place a batch dict becomes a network call (train loss, validation,
inference, benchmarks all go through it). ``forward`` merges with ``copy=True`` (required inside jit/grad, docs/jax_idioms.md §3) and returns the
updated BatchNorm statistics, so train and eval code never repeat the split/merge logic.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
from flax import nnx

from compose_jax.models.agpose import AgPose, AgPoseConfig
from compose_jax.models.compose import ComPose, ComPoseOutput
from compose_jax.models.config import ComPoseConfig
from compose_jax.models.two_stage import TwoStage, TwoStageConfig


def create_model(config: ComPoseConfig | AgPoseConfig, rngs: nnx.Rngs | int = 0) -> nnx.Module:
    """A freshly initialised ``ComPose`` (or ``AgPose`` for an ``AgPoseConfig``, ``TwoStage``
    for a ``TwoStageConfig``); ``rngs`` may be an ``nnx.Rngs`` or an int seed."""
    if not isinstance(config, ComPoseConfig | AgPoseConfig | TwoStageConfig):
        raise ValueError(
            "config must be a ComPoseConfig, AgPoseConfig or TwoStageConfig, got "
            f"{type(config).__name__}"
        )
    if isinstance(rngs, int):
        rngs = nnx.Rngs(rngs)
    if isinstance(config, TwoStageConfig):
        return TwoStage(config, rngs=rngs)
    return (
        AgPose(config, rngs=rngs)
        if isinstance(config, AgPoseConfig)
        else ComPose(config, rngs=rngs)
    )


def split_model(model: nnx.Module) -> tuple[nnx.GraphDef, nnx.State, nnx.State]:
    """(graphdef, params, rest): the trainable ``nnx.Param`` leaves and everything else (any
    nnx.Module, e.g. the tiny test networks of the training tests)."""
    return nnx.split(model, nnx.Param, ...)


def apply(model: ComPose, batch: Mapping[str, jax.Array], *, key: jax.Array | None = None):
    """``model`` called on a batch dict: ``points`` (B, N, 3) float32 and ``category`` (B,)
    int32; for RGB-D also ``rgb`` (B, S, S, 3) float32 + ``choose`` (B, N) int32, or
    ``image_features`` (B, N, C_img) float32. Other keys (targets) are ignored. The module's
    train/eval mode is the caller's. ``key``: the random key of an ``AgPose`` training forward
    (its in-network augmentation); ComPose draws nothing and ignores it. Returns the network's
    output (``ComPoseOutput`` or ``AgPoseOutput``)."""
    # AgPose and TwoStage draw AG-Pose's training augmentation from ``key``; ComPose takes none
    extra = {"key": key} if isinstance(model, AgPose | TwoStage) else {}
    return model(
        batch["points"],
        batch["category"],
        rgb=batch.get("rgb"),
        choose=batch.get("choose"),
        image_features=batch.get("image_features"),
        **extra,
    )


def forward(
    graphdef: nnx.GraphDef,
    params: nnx.State,
    rest: nnx.State,
    batch: Mapping[str, jax.Array],
    *,
    train: bool,
    key: jax.Array | None = None,
) -> tuple[ComPoseOutput, nnx.State]:
    """Pure forward pass.

    Args:
      graphdef: from ``split_model``.
      params: from ``split_model``.
      rest: from ``split_model`` (BatchNorm statistics).
      batch: dict with ``points`` (B, N, 3) float32 and ``category`` (B,) int32; for RGB-D also
        ``rgb`` (B, S, S, 3) float32 and ``choose`` (B, N) int32, or ``image_features``
        (B, N, C_img) float32.
      train: BatchNorm uses batch statistics and updates ``rest`` when True.
      key: passed to ``apply`` (AG-Pose's training augmentation).

    Returns:
      (ComPoseOutput, new rest). In eval mode the returned rest equals the input.

    Raises:
      ValueError: bad shapes, a non-integer ``category`` dtype, or (when called outside jit, with
        concrete arrays) a category id outside ``[0, num_categories)``, naming the id and the
        range. Inside jit an out-of-range id gives NaN outputs for its example (see
        ``ComPose.__call__``).
    """
    model = nnx.merge(graphdef, params, rest, copy=True)
    if train:
        model.train()
    else:
        model.eval()
    out = apply(model, batch, key=key)
    _, _, new_rest = nnx.split(model, nnx.Param, ...)
    return out, new_rest


def count_params(params: nnx.State) -> int:
    """Number of scalar parameters in a params state."""
    return int(sum(x.size for x in jax.tree.leaves(params)))
