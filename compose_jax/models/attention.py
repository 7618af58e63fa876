"""Attention as pure functions: scaled dot-product and multi-head attention.

The NNX modules in ``layers.py`` only hold the parameters and call these functions, so the maths
can be tested and reused without Flax.

Shape letters: B batch (any number of leading batch dims is accepted), T query tokens, S key
tokens, H heads, C = H * Dh channels.

Implementation switch (jax_stack.md §6): on CPU a hand-written einsum + softmax is 1.4-1.7x faster
than ``jax.nn.dot_product_attention`` (fwd+bwd at B=24, T=1024, 4x32); on GPU the library kernel
is the right choice. ``implementation="auto"`` picks per backend at trace time.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

IMPLEMENTATIONS = ("auto", "einsum", "jax", "cudnn")


def resolve_implementation(implementation: str) -> str:
    """Maps ``"auto"`` to ``"einsum"`` on CPU and ``"jax"`` elsewhere; validates the name."""
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation must be one of {IMPLEMENTATIONS}, got {implementation!r}")
    if implementation == "auto":
        return "einsum" if jax.default_backend() == "cpu" else "jax"
    return implementation


def scaled_dot_product_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    key_mask: jax.Array | None = None,
    implementation: str = "auto",
) -> jax.Array:
    """softmax(q k^T / sqrt(Dh)) v per head.

    Args:
      q: (B, T, H, Dh) float queries.
      k: (B, S, H, Dh) float keys.
      v: (B, S, H, Dh) float values.
      key_mask: optional (B, S) bool, False marks keys to ignore. Every query must see at least
        one valid key.
      implementation: "auto", "einsum" (hand-written), "jax" (``jax.nn.dot_product_attention``,
        XLA) or "cudnn".

    Returns:
      (B, T, H, Dh) attended values, dtype of ``v``.
    """
    if q.ndim != 4 or k.ndim != 4 or v.ndim != 4:
        raise ValueError(
            f"q, k, v must be (B, T, H, Dh), got q {q.shape}, k {k.shape}, v {v.shape}"
        )
    if k.shape != v.shape or q.shape[0] != k.shape[0] or q.shape[2:] != k.shape[2:]:
        raise ValueError(f"incompatible q {q.shape}, k {k.shape}, v {v.shape}")
    if key_mask is not None and key_mask.shape != k.shape[:2]:
        raise ValueError(f"key_mask must be (B, S) = {k.shape[:2]}, got {key_mask.shape}")
    impl = resolve_implementation(implementation)
    if impl != "einsum":
        mask = None if key_mask is None else key_mask[:, None, None, :]
        return jax.nn.dot_product_attention(
            q, k, v, mask=mask, implementation=None if impl == "jax" else "cudnn"
        )
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = jnp.einsum("bthd,bshd->bhts", q, k) * scale
    if key_mask is not None:
        big_neg = jnp.finfo(logits.dtype).min
        logits = jnp.where(key_mask[:, None, None, :], logits, big_neg)
    weights = jax.nn.softmax(logits, axis=-1)
    return jnp.einsum("bhts,bshd->bthd", weights, v)


def multi_head_attention(
    x_q: jax.Array,
    x_kv: jax.Array,
    params: dict[str, jax.Array],
    *,
    num_heads: int,
    key_mask: jax.Array | None = None,
    implementation: str = "auto",
) -> jax.Array:
    """Multi-head attention with separate Q/K/V/output projections (biases included).

    Args:
      x_q: (..., T, C) float query tokens; any leading batch dims.
      x_kv: (..., S, Ckv) float key/value tokens with the same leading dims.
      params: ``wq`` (C, C), ``wk`` (Ckv, C), ``wv`` (Ckv, C), ``wo`` (C, C) and biases ``bq``,
        ``bk``, ``bv``, ``bo`` (C,).
      num_heads: H; C must be divisible by it.
      key_mask: optional (..., S) bool.
      implementation: see ``scaled_dot_product_attention``.

    Returns:
      (..., T, C) float.
    """
    if x_q.shape[:-2] != x_kv.shape[:-2]:
        raise ValueError(f"x_q {x_q.shape} and x_kv {x_kv.shape} leading dims differ")
    channels = params["wq"].shape[1]
    if channels % num_heads:
        raise ValueError(f"channels {channels} not divisible by num_heads={num_heads}")
    lead = x_q.shape[:-2]
    t, s = x_q.shape[-2], x_kv.shape[-2]
    xq = x_q.reshape((-1, t, x_q.shape[-1]))
    xkv = x_kv.reshape((-1, s, x_kv.shape[-1]))
    mask = None if key_mask is None else key_mask.reshape((-1, s))
    head_dim = channels // num_heads

    def project(x, w, b):
        y = x @ w + b
        return y.reshape(y.shape[:-1] + (num_heads, head_dim))

    q = project(xq, params["wq"], params["bq"])
    k = project(xkv, params["wk"], params["bk"])
    v = project(xkv, params["wv"], params["bv"])
    out = scaled_dot_product_attention(q, k, v, key_mask=mask, implementation=implementation)
    out = out.reshape(out.shape[:-2] + (channels,)) @ params["wo"] + params["bo"]
    return out.reshape(lead + (t, channels))
