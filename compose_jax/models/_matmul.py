"""The network's matrix products, with an opt-in bfloat16 mode.

Every dense product of the network (linear layers, attention projections and logits, the
PointNet++ and relation-encoding products) goes through ``matmul`` / ``einsum`` / ``linear`` here.
By default they are plain float32. Inside ``with matmul_dtype("bfloat16"):`` (``ComPose`` enters
it when ``ComPoseConfig.matmul_dtype == "bfloat16"``) the operands are rounded to bfloat16 and
the products accumulate and return float32 (``preferred_element_type``), which XLA CPU runs on the
AMX / AVX-512-BF16 units where the CPU has them and GPUs run on tensor cores. Everything else
(BatchNorm and LayerNorm statistics, softmax, Umeyama, the losses) stays float32.

The setting is read when JAX traces the function, like ``jax.default_matmul_precision``; it does
not change a function that is already compiled.
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp

MATMUL_DTYPES = ("float32", "bfloat16")

_DTYPE: contextvars.ContextVar[str] = contextvars.ContextVar(
    "compose_jax_matmul_dtype", default="float32"
)


@contextlib.contextmanager
def matmul_dtype(name: str):
    """Traces the enclosed network code with ``name`` products ("float32" or "bfloat16")."""
    if name not in MATMUL_DTYPES:
        raise ValueError(f"matmul_dtype must be one of {MATMUL_DTYPES}, got {name!r}")
    token = _DTYPE.set(name)
    try:
        yield
    finally:
        _DTYPE.reset(token)


def current() -> str:
    """The matmul dtype in effect ("float32" or "bfloat16")."""
    return _DTYPE.get()


def _cast(*xs):
    if _DTYPE.get() == "float32":
        return xs, {}
    return tuple(x.astype(jnp.bfloat16) for x in xs), {"preferred_element_type": jnp.float32}


def matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """x (..., C) @ w (C, D) on 2-D rows (XLA CPU lays 2-D dots out best) -> (..., D) float32."""
    (a, b), kw = _cast(x.reshape(-1, x.shape[-1]), w)
    return jnp.matmul(a, b, **kw).reshape(*x.shape[:-1], w.shape[-1])


def einsum(spec: str, *operands: jax.Array) -> jax.Array:
    """``jnp.einsum`` with the operands in the current matmul dtype, float32 result."""
    ops, kw = _cast(*operands)
    return jnp.einsum(spec, *ops, **kw)


def linear(layer, x: jax.Array) -> jax.Array:
    """An ``nnx.Linear`` applied through ``matmul`` (its bias added in float32)."""
    y = matmul(x, layer.kernel[...])
    if layer.bias is not None:
        y = y + layer.bias[...]
    return y
