"""Basic NNX layers: MLP, learnable position embedding, multi-head attention and pre-LN blocks.

Attention settings follow AG-Pose's blocks (docs/architecture.md §4): 4 heads, FFN width = D with ReLU,
pre-LayerNorm, residual adds, no dropout, the cross-attention memory is not normalised.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from compose_jax.models import _matmul
from compose_jax.models.attention import multi_head_attention


class MLP(nnx.Module):
    """Per-token MLP: Linear -> ReLU -> ... -> Linear (no activation after the last layer
    unless ``final_activation``)."""

    def __init__(
        self,
        in_features: int,
        widths: Sequence[int],
        *,
        final_activation: bool = False,
        final_init_scale: float = 1.0,
        final_bias_std: float = 0.0,
        rngs: nnx.Rngs,
    ):
        if not widths:
            raise ValueError(f"widths must be non-empty, got {widths!r}")
        dims = (in_features, *widths)
        layers = [nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-2], dims[1:-1])]
        # Heads that output metres or NOCS start small: LeCun-normal scaled by final_init_scale.
        last_init = nnx.initializers.variance_scaling(
            final_init_scale**2, "fan_in", "truncated_normal"
        )
        last_bias = nnx.initializers.normal(final_bias_std) if final_bias_std else None
        layers.append(
            nnx.Linear(
                dims[-2],
                dims[-1],
                kernel_init=last_init,
                bias_init=last_bias or nnx.initializers.zeros_init(),
                rngs=rngs,
            )
        )
        self.layers = nnx.List(layers)
        self.final_activation = final_activation

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (..., in_features) float -> (..., widths[-1])."""
        # Rows flattened to 2-D: with 4-D activations XLA CPU picked transposed layouts for the
        # weight gradients in the backward pass (a strided copy per layer, several times slower).
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        for i, layer in enumerate(self.layers):
            x = _matmul.linear(layer, x)
            if i < len(self.layers) - 1 or self.final_activation:
                x = jax.nn.relu(x)
        return x.reshape(*lead, x.shape[-1])


class PositionEmbedding(nnx.Module):
    """Learnable position embedding PE(xyz) = MLP(xyz_scale * xyz) with widths (hidden, ..., D)
    (AdaPoinTr form 3 -> 128 -> D by default, docs/architecture.md §4).

    ``xyz_scale`` (default 10: decimetres) is a fixed rescaling of the metric input so the first
    layer sees O(1) values for objects of ~10-30 cm; it is the same function class as a raw-metre
    MLP, with a first-layer initialisation that is not 20x too small for the data.
    """

    def __init__(
        self,
        dim: int,
        *,
        hidden: int | Sequence[int] = 128,
        xyz_scale: float = 10.0,
        rngs: nnx.Rngs,
    ):
        hidden = (hidden,) if isinstance(hidden, int) else tuple(hidden)
        self.mlp = MLP(3, (*hidden, dim), rngs=rngs)
        self.xyz_scale = float(xyz_scale)

    def __call__(self, xyz: jax.Array) -> jax.Array:
        """xyz: (..., 3) float centred metres (or offsets) -> (..., D)."""
        if xyz.shape[-1] != 3:
            raise ValueError(f"xyz must end in 3 coordinates, got {xyz.shape}")
        return self.mlp(self.xyz_scale * xyz)


class MultiHeadAttention(nnx.Module):
    """Parameters for ``attention.multi_head_attention``."""

    def __init__(
        self,
        dim: int,
        *,
        kv_dim: int | None = None,
        num_heads: int = 4,
        implementation: str = "auto",
        rngs: nnx.Rngs,
    ):
        if dim % num_heads:
            raise ValueError(f"dim={dim} not divisible by num_heads={num_heads}")
        kv_dim = dim if kv_dim is None else kv_dim
        init = nnx.initializers.lecun_normal()
        shapes = {"wq": (dim, dim), "wk": (kv_dim, dim), "wv": (kv_dim, dim), "wo": (dim, dim)}
        for name, shape in shapes.items():
            setattr(self, name, nnx.Param(init(rngs.params(), shape, jnp.float32)))
            setattr(self, "b" + name[1], nnx.Param(jnp.zeros((dim,), jnp.float32)))
        self.num_heads = num_heads
        self.implementation = implementation

    def __call__(
        self, x_q: jax.Array, x_kv: jax.Array, *, key_mask: jax.Array | None = None
    ) -> jax.Array:
        """x_q: (..., T, D), x_kv: (..., S, Dkv), key_mask (..., S) bool -> (..., T, D)."""
        names = ("wq", "wk", "wv", "wo", "bq", "bk", "bv", "bo")
        params = {n: getattr(self, n)[...] for n in names}
        return multi_head_attention(
            x_q,
            x_kv,
            params,
            num_heads=self.num_heads,
            key_mask=key_mask,
            implementation=self.implementation,
        )


class FeedForward(nnx.Module):
    """LN -> Linear(D, F) -> ReLU -> Linear(F, D), used with a residual add."""

    def __init__(self, dim: int, hidden: int, *, layer_norm_epsilon: float = 1e-6, rngs: nnx.Rngs):
        self.norm = nnx.LayerNorm(dim, epsilon=layer_norm_epsilon, rngs=rngs)
        self.mlp = MLP(dim, (hidden, dim), rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.mlp(self.norm(x))


class SelfAttentionBlock(nnx.Module):
    """Pre-LN block: x + SA(LN x); then x + FFN(LN x)."""

    def __init__(
        self,
        dim: int,
        *,
        num_heads: int = 4,
        ffn_dim: int | None = None,
        implementation: str = "auto",
        layer_norm_epsilon: float = 1e-6,
        rngs: nnx.Rngs,
    ):
        eps = layer_norm_epsilon  # flax's default; AG-Pose's PyTorch blocks use 1e-5
        self.norm = nnx.LayerNorm(dim, epsilon=eps, rngs=rngs)
        self.attn = MultiHeadAttention(
            dim, num_heads=num_heads, implementation=implementation, rngs=rngs
        )
        self.ffn = FeedForward(dim, ffn_dim or dim, layer_norm_epsilon=eps, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (..., T, D) -> (..., T, D)."""
        with jax.named_scope("attention"):
            h = self.norm(x)
            x = x + self.attn(h, h)
        with jax.named_scope("ffn"):
            return x + self.ffn(x)


class CrossAttentionBlock(nnx.Module):
    """Pre-LN cross-attention block: x + CA(LN x, memory); then x + FFN(LN x).

    With ``with_self_attention`` it is the ComPose/AG-Pose decoder layer
    LN->CA->add, LN->SA->add, LN->FFN->add (docs/architecture.md §4). The memory is not normalised.
    """

    def __init__(
        self,
        dim: int,
        *,
        memory_dim: int | None = None,
        num_heads: int = 4,
        ffn_dim: int | None = None,
        with_self_attention: bool = True,
        implementation: str = "auto",
        layer_norm_epsilon: float = 1e-6,
        rngs: nnx.Rngs,
    ):
        eps = layer_norm_epsilon  # flax's default; AG-Pose's PyTorch blocks use 1e-5
        self.norm_ca = nnx.LayerNorm(dim, epsilon=eps, rngs=rngs)
        self.cross = MultiHeadAttention(
            dim,
            kv_dim=memory_dim,
            num_heads=num_heads,
            implementation=implementation,
            rngs=rngs,
        )
        self.with_self_attention = with_self_attention
        if with_self_attention:
            self.norm_sa = nnx.LayerNorm(dim, epsilon=eps, rngs=rngs)
            self.self_attn = MultiHeadAttention(
                dim, num_heads=num_heads, implementation=implementation, rngs=rngs
            )
        self.ffn = FeedForward(dim, ffn_dim or dim, layer_norm_epsilon=eps, rngs=rngs)

    def __call__(
        self, x: jax.Array, memory: jax.Array, *, memory_mask: jax.Array | None = None
    ) -> jax.Array:
        """x: (..., T, D) queries; memory: (..., S, Dm); memory_mask (..., S) bool."""
        with jax.named_scope("attention"):
            x = x + self.cross(self.norm_ca(x), memory, key_mask=memory_mask)
            if self.with_self_attention:
                h = self.norm_sa(x)
                x = x + self.self_attn(h, h)
        with jax.named_scope("ffn"):
            return x + self.ffn(x)
