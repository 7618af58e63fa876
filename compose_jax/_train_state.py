"""Train state container, optimiser and learning-rate schedule (private; see compose_jax.train)."""

from __future__ import annotations

import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

__all__ = [
    "TrainState",
    "create_train_state",
    "make_optimizer",
    "make_schedule",
    "split_model",
    "state_from_tree",
    "state_to_tree",
]


@flax.struct.dataclass
class TrainState:
    """Everything that changes during training, as a pytree of arrays.

    Attributes:
      step: () int32, training steps taken (skipped non-finite steps included, so the data
        iterator and the per-step random key stay aligned with it).
      params: nnx.State of the model's `nnx.Param` leaves (float32).
      rest: nnx.State of every other model variable (BatchNorm statistics, ...).
      opt_state: the optax state for `params`.
      nonfinite_streak: () int32, consecutive steps skipped for a non-finite loss or gradient.
      nonfinite_total: () int32, skipped steps in the whole run.
    """

    step: jax.Array
    params: Any
    rest: Any
    opt_state: Any
    nonfinite_streak: jax.Array
    nonfinite_total: jax.Array


_FIELDS = ("step", "params", "rest", "opt_state", "nonfinite_streak", "nonfinite_total")


def state_to_tree(state: TrainState) -> dict:
    """A plain dict view of `state` (what Orbax saves)."""
    return {name: getattr(state, name) for name in _FIELDS}


def state_from_tree(tree: dict) -> TrainState:
    """Inverse of `state_to_tree`."""
    missing = [name for name in _FIELDS if name not in tree]
    if missing:
        raise ValueError(f"tree is missing train-state fields {missing}; got keys {sorted(tree)}")
    return TrainState(**{name: tree[name] for name in _FIELDS})


def split_model(model: nnx.Module) -> tuple[nnx.GraphDef, nnx.State, nnx.State]:
    """`nnx.split` into (graphdef, params, rest), rest = every non-Param variable."""
    return nnx.split(model, nnx.Param, ...)


def make_schedule(
    *, learning_rate: float, total_steps: int, warmup_steps: int, end_lr_factor: float = 0.0
) -> optax.Schedule:
    """Linear warm-up from 0 to `learning_rate`, then cosine decay to `end_lr_factor` * peak.

    The paper trains with Adam at 1e-3 and "a cosine annealing schedule" over 200k iterations; the
    warm-up is ours (short, a few hundred steps), because attention layers at lr 1e-3 with fresh
    BatchNorm statistics diverge now and then without one.
    """
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}")
    if not 0 <= warmup_steps < total_steps:
        raise ValueError(
            f"warmup_steps must be in [0, total_steps={total_steps}), got {warmup_steps}"
        )
    f32_max = float(np.finfo(np.float32).max)
    if not (math.isfinite(learning_rate) and 0 < learning_rate <= f32_max):  # 1e39: inf in f32
        raise ValueError(f"learning_rate must be finite (in float32) and > 0, got {learning_rate}")
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=learning_rate,
        warmup_steps=warmup_steps,
        decay_steps=total_steps,
        end_value=learning_rate * end_lr_factor,
    )


def make_optimizer(
    schedule: optax.Schedule,
    *,
    grad_clip_norm: float | None = None,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    weight_decay: float = 0.0,
) -> optax.GradientTransformation:
    """Adam (AdamW when `weight_decay` > 0) on `schedule`, after optional global-norm clipping."""
    parts = []
    if grad_clip_norm is not None and grad_clip_norm > 0:
        parts.append(optax.clip_by_global_norm(grad_clip_norm))
    if weight_decay > 0:
        parts.append(optax.adamw(schedule, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay))
    else:
        parts.append(optax.adam(schedule, b1=b1, b2=b2, eps=eps))
    return optax.chain(*parts)


def create_train_state(
    model: nnx.Module, tx: optax.GradientTransformation
) -> tuple[nnx.GraphDef, TrainState]:
    """Split `model` and build the step-0 state with a fresh optimiser state.

    Returns:
      (graphdef, state): the static structure for `nnx.merge` and the TrainState of arrays.
    """
    graphdef, params, rest = split_model(model)

    def zero():  # distinct buffers: the step donates every leaf, and a buffer may go only once
        return jnp.zeros((), jnp.int32)

    state = TrainState(
        step=zero(),
        params=params,
        rest=rest,
        opt_state=tx.init(params),
        nonfinite_streak=zero(),
        nonfinite_total=zero(),
    )
    return graphdef, state
