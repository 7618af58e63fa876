"""Attention as pure functions: scaled dot-product (plain and blockwise) and multi-head attention.

The NNX modules in ``layers.py`` only hold the parameters and call these functions, so the maths
can be tested and reused without Flax.

Shape letters: B batch (any number of leading batch dims is accepted), T query tokens, S key
tokens, H heads, C = H * Dh channels.

Implementations (``implementation=``):

- ``"einsum"``: softmax(q k^T / sqrt(Dh)) v written out; materialises the (B, H, T, S) logits, and
  its autodiff keeps the probabilities for the backward pass.
- ``"blockwise"``: ``blockwise_attention`` below, flash-attention style: heads are processed a few
  at a time (``lax.map``) and keys in blocks with an online softmax, and a ``jax.custom_vjp``
  saves only the output and the per-row log-sum-exp, recomputing each block's probabilities in
  the backward pass. On the project CPU at B=24, T=S=1024, 4x32 it measured 3.5x faster than
  "einsum" forward and 2.3x forward + backward (one layer; docs/performance.md).
- ``"jax"`` / ``"cudnn"``: ``jax.nn.dot_product_attention`` (the library kernel; cuDNN's fused
  flash attention on a GPU).
- ``"auto"`` (default): the library kernel on an accelerator; on CPU "blockwise" when the logits
  of one head reach ``BLOCKWISE_MIN_LOGITS`` entries and "einsum" for smaller problems (the
  decoder's 64 queries, the relation step's 16-32 neighbours), where loop overhead would win.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax

from compose_jax.models import _matmul

IMPLEMENTATIONS = ("auto", "einsum", "blockwise", "jax", "cudnn")

# "auto" on CPU: blockwise from this many logits per head (T * S) on.
BLOCKWISE_MIN_LOGITS = 256 * 256
# Blockwise defaults: logits entries per loop iteration (heads per group x query block x key
# block) in the forward and the backward pass; measured optimum on the project CPU (2 MB L2 per
# core) at T = S = 1024, Dh = 32.
FORWARD_BLOCK_ENTRIES = 2**20
BACKWARD_BLOCK_ENTRIES = 2**22
DEFAULT_KEY_BLOCK = 1024


def resolve_implementation(implementation: str, num_queries: int = 0, num_keys: int = 0) -> str:
    """Maps ``"auto"`` to a concrete implementation (see the module docstring); validates names."""
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation must be one of {IMPLEMENTATIONS}, got {implementation!r}")
    if implementation == "auto":
        if jax.default_backend() != "cpu":
            return "jax"
        return "blockwise" if num_queries * num_keys >= BLOCKWISE_MIN_LOGITS else "einsum"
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
      implementation: "auto", "einsum", "blockwise", "jax" (``jax.nn.dot_product_attention``)
        or "cudnn" (see the module docstring).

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
    impl = resolve_implementation(implementation, q.shape[1], k.shape[1])
    if impl == "blockwise":
        return blockwise_attention(q, k, v, key_mask=key_mask)
    if impl != "einsum":
        mask = None if key_mask is None else key_mask[:, None, None, :]
        return jax.nn.dot_product_attention(
            q, k, v, mask=mask, implementation=None if impl == "jax" else "cudnn"
        )
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = _matmul.einsum("bthd,bshd->bhts", q, k) * scale
    if key_mask is not None:
        big_neg = jnp.finfo(logits.dtype).min
        logits = jnp.where(key_mask[:, None, None, :], logits, big_neg)
    weights = jax.nn.softmax(logits, axis=-1)
    return _matmul.einsum("bhts,bshd->bthd", weights, v).astype(v.dtype)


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
        y = _matmul.matmul(x, w) + b
        return y.reshape(y.shape[:-1] + (num_heads, head_dim))

    q = project(xq, params["wq"], params["bq"])
    k = project(xkv, params["wk"], params["bk"])
    v = project(xkv, params["wv"], params["bv"])
    out = scaled_dot_product_attention(q, k, v, key_mask=mask, implementation=implementation)
    out = _matmul.matmul(out.reshape(out.shape[:-2] + (channels,)), params["wo"]) + params["bo"]
    return out.reshape(lead + (t, channels))


def _pick_group(num_heads: int, per_head: int, budget: int) -> int:
    """Largest divisor g of ``num_heads`` with g * per_head <= budget (at least 1)."""
    best = 1
    for g in range(1, num_heads + 1):
        if num_heads % g == 0 and g * per_head <= budget:
            best = g
    return best


def blockwise_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    key_mask: jax.Array | None = None,
    key_block: int = DEFAULT_KEY_BLOCK,
    query_block: int | None = None,
    forward_entries: int = FORWARD_BLOCK_ENTRIES,
    backward_entries: int = BACKWARD_BLOCK_ENTRIES,
) -> jax.Array:
    """softmax(q k^T / sqrt(Dh)) v computed block by block, with a recomputing backward pass.

    The same function as ``scaled_dot_product_attention(..., implementation="einsum")`` (equal to
    float32 rounding), but memory stays O(block) instead of O(T * S) per head in both passes:
    heads go through a ``lax.map`` a group at a time, queries in blocks of ``query_block`` and
    keys in blocks of ``key_block`` with an online (running max, running sum) softmax. The
    ``jax.custom_vjp`` keeps only q, k, v, the output and the per-query log-sum-exp; the backward
    pass recomputes each block's probabilities P and forms dV = P^T dO, dP = dO V^T,
    dS = P * (dP - rowsum(dO * O)), dQ = dS K, dK = dS^T Q (the flash-attention backward).

    Args:
      q: (B, T, H, Dh) float queries.
      k: (B, S, H, Dh) float keys.
      v: (B, S, H, Dh) float values.
      key_mask: optional (B, S) bool, False marks keys to ignore (every query needs one valid key).
      key_block: static int, keys per block (S is padded to a multiple, padding masked out).
      query_block: static int or None (all T queries at once, split further if a head's block
        exceeds ``forward_entries``).
      forward_entries, backward_entries: static ints, logits entries per loop iteration, which set
        how many heads share one iteration.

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
    for name, value in (("key_block", key_block), ("query_block", query_block)):
        if value is not None and (not isinstance(value, int) or value < 1):
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    b, t, h, d = q.shape
    s = k.shape[1]
    kb = min(key_block, s)
    s_pad = -(-s // kb) * kb
    if query_block is None:
        query_block = max(1, min(t, forward_entries // kb))
    qb = min(query_block, t)
    t_pad = -(-t // qb) * qb
    mask = jnp.ones((b, s), bool) if key_mask is None else key_mask
    # (B, T, H, D) -> (B * H, T, D): one row of the mapped axis per head
    qh = jnp.transpose(q, (0, 2, 1, 3)).reshape(b * h, t, d)
    kh = jnp.transpose(k, (0, 2, 1, 3)).reshape(b * h, s, d)
    vh = jnp.transpose(v, (0, 2, 1, 3)).reshape(b * h, s, d)
    mh = jnp.broadcast_to(mask[:, None, :], (b, h, s)).reshape(b * h, s)
    if t_pad != t:
        qh = jnp.pad(qh, ((0, 0), (0, t_pad - t), (0, 0)))
    if s_pad != s:
        kh = jnp.pad(kh, ((0, 0), (0, s_pad - s), (0, 0)))
        vh = jnp.pad(vh, ((0, 0), (0, s_pad - s), (0, 0)))
        mh = jnp.pad(mh, ((0, 0), (0, s_pad - s)))
    g_fwd = _pick_group(b * h, qb * kb, forward_entries)
    g_bwd = _pick_group(b * h, qb * kb, backward_entries)
    # the matmul dtype is fixed here: the backward pass is traced outside the caller's context
    out = _blockwise_core(qh, kh, vh, mh, (qb, kb, g_fwd, g_bwd, _matmul.current()))
    out = out[:, :t].reshape(b, h, t, d)
    return jnp.transpose(out, (0, 2, 1, 3)).astype(v.dtype)


def _in_dtype(fn, dtype):
    """fn traced with the given matmul dtype (the custom VJP's passes run outside the caller's
    ``matmul_dtype`` context)."""

    def wrapped(*args, **kwargs):
        with _matmul.matmul_dtype(dtype):
            return fn(*args, **kwargs)

    return wrapped


def _groups(x, g):
    return x.reshape(x.shape[0] // g, g, *x.shape[1:])


def _block_logits(q_blk, k_blk, m_blk):
    """(G, Tq, D) pre-scaled queries, (G, Sk, D), (G, Sk) bool -> (G, Tq, Sk) masked logits."""
    s = _matmul.einsum("gtd,gsd->gts", q_blk, k_blk)
    return jnp.where(m_blk[:, None, :], s, jnp.finfo(s.dtype).min)


def _forward_group(qg, kg, vg, mg, qb, kb):
    """One head group: (G, T, D), (G, S, D), (G, S, D), (G, S) -> out (G, T, D), lse (G, T)."""
    outs, lses = [], []
    for i in range(0, qg.shape[1], qb):
        q_blk = qg[:, i : i + qb]
        m_run = l_run = acc = None
        for j in range(0, kg.shape[1], kb):
            s = _block_logits(q_blk, kg[:, j : j + kb], mg[:, j : j + kb])
            m_blk = jnp.max(s, axis=-1)
            m_new = m_blk if m_run is None else jnp.maximum(m_run, m_blk)
            p = jnp.exp(s - m_new[..., None])
            pv = _matmul.einsum("gts,gsd->gtd", p, vg[:, j : j + kb])
            if m_run is None:
                l_run, acc = jnp.sum(p, axis=-1), pv
            else:
                corr = jnp.exp(m_run - m_new)
                l_run = l_run * corr + jnp.sum(p, axis=-1)
                acc = acc * corr[..., None] + pv
            m_run = m_new
        outs.append(acc / l_run[..., None])
        lses.append(m_run + jnp.log(l_run))
    return jnp.concatenate(outs, axis=1), jnp.concatenate(lses, axis=1)


def _backward_group(qg, kg, vg, mg, dog, lseg, deltag, qb, kb):
    """Gradients of one head group (the flash-attention backward, blocks recomputed)."""
    dq = [None] * (qg.shape[1] // qb)
    dks, dvs = [], []
    for j in range(0, kg.shape[1], kb):
        k_blk, v_blk, m_blk = kg[:, j : j + kb], vg[:, j : j + kb], mg[:, j : j + kb]
        dk = dv = None
        for n, i in enumerate(range(0, qg.shape[1], qb)):
            q_blk, do_blk = qg[:, i : i + qb], dog[:, i : i + qb]
            s = _block_logits(q_blk, k_blk, m_blk)
            p = jnp.exp(s - lseg[:, i : i + qb, None])
            dp = _matmul.einsum("gtd,gsd->gts", do_blk, v_blk)
            ds = p * (dp - deltag[:, i : i + qb, None])
            dv_i = _matmul.einsum("gts,gtd->gsd", p, do_blk)
            dk_i = _matmul.einsum("gts,gtd->gsd", ds, q_blk)
            dq_i = _matmul.einsum("gts,gsd->gtd", ds, k_blk)
            dv = dv_i if dv is None else dv + dv_i
            dk = dk_i if dk is None else dk + dk_i
            dq[n] = dq_i if dq[n] is None else dq[n] + dq_i
        dks.append(dk)
        dvs.append(dv)
    return jnp.concatenate(dq, axis=1), jnp.concatenate(dks, axis=1), jnp.concatenate(dvs, axis=1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def _blockwise_core(q, k, v, mask, blocks):
    return _blockwise_fwd(q, k, v, mask, blocks)[0]


def _blockwise_fwd(q, k, v, mask, blocks):
    qb, kb, g_fwd, _, dtype = blocks
    scale = 1.0 / math.sqrt(q.shape[-1])
    body = functools.partial(_in_dtype(_forward_group, dtype), qb=qb, kb=kb)
    out, lse = lax.map(
        lambda a: body(*a),
        (_groups(q * scale, g_fwd), _groups(k, g_fwd), _groups(v, g_fwd), _groups(mask, g_fwd)),
    )
    out = out.reshape(q.shape)
    return out, (q, k, v, mask, out, lse.reshape(q.shape[:2]))


def _blockwise_bwd(blocks, res, dout):
    qb, kb, _, g, dtype = blocks
    q, k, v, mask, out, lse = res
    scale = 1.0 / math.sqrt(q.shape[-1])
    delta = jnp.sum(dout * out, axis=-1)  # rowsum(dO * O) = rowsum(P * dP)
    body = functools.partial(_in_dtype(_backward_group, dtype), qb=qb, kb=kb)
    args = (q * scale, k, v, mask, dout, lse, delta)
    dq, dk, dv = lax.map(lambda a: body(*a), tuple(_groups(x, g) for x in args))
    # s = (scale q) k^T: dQ = scale * dS K, dK = dS^T (scale q)
    dq = dq.reshape(q.shape) * scale
    return dq, dk.reshape(k.shape), dv.reshape(v.shape), None


_blockwise_core.defvjp(_blockwise_fwd, _blockwise_bwd)
