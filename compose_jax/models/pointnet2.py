"""PointNet++ MSG backbone (the AG-Pose / DPDN depth branch, docs/architecture.md §2).

4 set-abstraction levels (FPS centres, two ball-query scales each, shared MLP on
[relative xyz, features], max-pool over neighbours, scales concatenated) and 4 feature-propagation
levels (3-NN inverse-distance interpolation, skip concat, shared MLP), giving per-point features.
Every 1x1 layer is Linear(no bias) -> BatchNorm -> ReLU, the last one of each MLP included.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from compose_jax.models._matmul import linear, matmul
from compose_jax.models.config import FP_MLPS, SA_CENTERS, SA_MLPS, SA_NSAMPLES, SA_RADII
from compose_jax.ops import (
    ball_query,
    gather_points,
    interpolate_with,
    sample_farthest_points,
    three_nn_weights,
)


@jax.custom_vjp
def batch_norm_relu(z: jax.Array, scale: jax.Array, bias: jax.Array, eps: float):
    """Training-mode BatchNorm followed by ReLU over the rows of z, as one op.

    Args:
      z: (R, C) float pre-activations; statistics are over the R rows.
      scale, bias: (C,) float BatchNorm affine parameters.
      eps: variance epsilon.

    Returns:
      (relu((z - mean) / sqrt(var + eps) * scale + bias), mean, var) with the batch mean and
      the biased variance ``max(E[z^2] - E[z]^2, 0)`` (flax's fast variance, so the running
      statistics match ``nnx.BatchNorm``); mean and var carry no gradient.

    The custom VJP keeps only z and per-channel vectors and recomputes the normalised values and
    the ReLU mask in the backward pass (the textbook BatchNorm gradient through the batch
    statistics), instead of autodiff's several saved (R, C) intermediates.
    """
    return _bn_relu_fwd(z, scale, bias, eps)[0]


def _bn_relu_fwd(z, scale, bias, eps):
    mean = jnp.mean(z, axis=0)
    var = jnp.maximum(jnp.mean(z * z, axis=0) - mean * mean, 0.0)
    inv = jax.lax.rsqrt(var + eps)
    y = jax.nn.relu((z - mean) * (inv * scale) + bias)
    return (y, mean, var), (z, mean, inv, scale, bias)


def _bn_relu_bwd(res, cts):
    z, mean, inv, scale, bias = res
    dy = cts[0]  # the statistics outputs are for the running averages only
    zhat = (z - mean) * inv
    dyh = jnp.where(zhat * scale + bias > 0, dy, 0.0)
    dbias = jnp.sum(dyh, axis=0)
    dscale = jnp.sum(dyh * zhat, axis=0)
    n = z.shape[0]
    dz = (scale * inv) * (dyh - dbias / n - zhat * (dscale / n))
    return dz, dscale, dbias, None


batch_norm_relu.defvjp(_bn_relu_fwd, _bn_relu_bwd)


def _bn_relu(norm: nnx.BatchNorm, z: jax.Array) -> jax.Array:
    """relu(norm(z)) for 2-D z; in training mode through ``batch_norm_relu`` with nnx.BatchNorm's
    running-average update."""
    if norm.use_running_average or not norm.use_fast_variance:
        return jax.nn.relu(norm(z))
    y, mean, var = batch_norm_relu(z, norm.scale[...], norm.bias[...], norm.epsilon)
    m = norm.momentum
    norm.mean[...] = jax.lax.stop_gradient(m * norm.mean[...] + (1 - m) * mean)
    norm.var[...] = jax.lax.stop_gradient(m * norm.var[...] + (1 - m) * var)
    return y


class SharedMLP(nnx.Module):
    """Per-point Linear(no bias) -> BatchNorm -> ReLU stack (PyTorch ``SharedMLP`` with bn=True).

    ``use_bias`` / ``final_activation=False`` give the Conv1d(bias) -> BN -> ReLU stacks of
    AG-Pose's GAFA and NOCS MLPs, whose last BN has no ReLU after it (models/agpose_modules.py).
    ``fast_variance=False``: training-mode statistics with the two-pass variance E[(z - mean)^2]
    as PyTorch computes it (through ``nnx.BatchNorm``), instead of the one-pass E[z^2] - E[z]^2
    of ``batch_norm_relu``, which loses float32 digits when |mean| >> std.
    """

    def __init__(
        self,
        in_features: int,
        widths: Sequence[int],
        *,
        bn_momentum: float,
        use_bias: bool = False,
        final_activation: bool = True,
        fast_variance: bool = True,
        rngs: nnx.Rngs,
    ):
        dims = (in_features, *widths)
        init = nnx.initializers.kaiming_normal()  # Kaiming-normal conv init as in §2
        self.linears = nnx.List(
            [
                nnx.Linear(a, b, use_bias=use_bias, kernel_init=init, rngs=rngs)
                for a, b in zip(dims[:-1], dims[1:])
            ]
        )
        self.norms = nnx.List(
            [
                nnx.BatchNorm(
                    b,
                    momentum=bn_momentum,
                    epsilon=1e-5,
                    use_fast_variance=fast_variance,
                    rngs=rngs,
                )
                for b in widths
            ]
        )
        self.use_bias = use_bias
        self.final_activation = final_activation

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (..., in_features) float -> (..., widths[-1]); BN statistics over all leading axes."""
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        last = len(self.linears) - 1
        for i, (layer, norm) in enumerate(zip(self.linears, self.norms)):
            z = linear(layer, x)
            x = norm(z) if i == last and not self.final_activation else _bn_relu(norm, z)
        return x.reshape(*lead, x.shape[-1])

    def after_first_product(self, z: jax.Array) -> jax.Array:
        """The MLP given its first layer's product z = x W1 (..., widths[0]): BN -> ReLU, then the
        remaining layers. ``mlp(x) == mlp.after_first_product(x @ W1)`` for the default bias-free
        MLP with a final ReLU (the PointNet++ levels)."""
        if self.use_bias or not self.final_activation:
            raise ValueError("after_first_product needs a bias-free SharedMLP with a final ReLU")
        lead = z.shape[:-1]
        x = _bn_relu(self.norms[0], z.reshape(-1, z.shape[-1]))
        for layer, norm in zip(self.linears[1:], self.norms[1:]):
            x = _bn_relu(norm, linear(layer, x))
        return x.reshape(*lead, x.shape[-1])


@jax.custom_vjp
def _max_over_neighbors(h: jax.Array) -> jax.Array:
    """(B, M, K, C) -> (B, M, C) max over K. The gradient goes to the first maximal slot (as
    PyTorch's max pooling does), so the backward pass keeps a (B, M, C) argmax instead of a
    (B, M, K, C) tie mask. Padded ball-query slots repeat the first hit, so their ties carry the
    same total gradient either way."""
    return jnp.max(h, axis=2)


def _max_fwd(h):
    out = jnp.max(h, axis=2)
    # first maximal slot as a min over the slots attaining the max: two plain reductions,
    # several times faster on CPU than the variadic argmax reduction
    slots = jax.lax.broadcasted_iota(jnp.int32, h.shape, 2)
    arg = jnp.min(jnp.where(h == out[:, :, None, :], slots, h.shape[2] - 1), axis=2)
    return out, (arg, h.shape[2])


def _max_bwd(res, g):
    arg, k = res
    slots = jax.lax.broadcasted_iota(arg.dtype, (*arg.shape[:2], k, arg.shape[2]), 2)
    return (jnp.where(slots == arg[:, :, None, :], g[:, :, None, :], 0.0).astype(g.dtype),)


_max_over_neighbors.defvjp(_max_fwd, _max_bwd)


class SetAbstractionMSG(nnx.Module):
    """One multi-scale-grouping set-abstraction level."""

    def __init__(
        self,
        in_channels: int,
        num_centers: int,
        radii: Sequence[float],
        nsamples: Sequence[int],
        widths: Sequence[int],
        *,
        bn_momentum: float = 0.9,
        skip_small_norm: bool = False,
        rngs: nnx.Rngs,
    ):
        if len(radii) != len(nsamples):
            raise ValueError(f"radii {radii!r} and nsamples {nsamples!r} differ in length")
        self.num_centers = num_centers
        self.radii = tuple(float(r) for r in radii)
        self.nsamples = tuple(int(n) for n in nsamples)
        self.skip_small_norm = skip_small_norm
        self.mlps = nnx.List(
            [
                SharedMLP(in_channels + 3, widths, bn_momentum=bn_momentum, rngs=rngs)
                for _ in self.radii
            ]
        )
        self.out_channels = len(self.radii) * widths[-1]

    def __call__(self, xyz: jax.Array, features: jax.Array | None) -> tuple[jax.Array, jax.Array]:
        """Groups around FPS centres.

        Args:
          xyz: (B, N, 3) float32 centred point coordinates in metres.
          features: (B, N, C) float32 or None (the first level uses xyz only).

        Returns:
          centres (B, M, 3) float32 and their features (B, M, out_channels) float32.
        """
        with jax.named_scope("fps"):
            _, centers = sample_farthest_points(
                xyz, self.num_centers, skip_small_norm=self.skip_small_norm
            )
        outs = []
        for radius, nsample, mlp in zip(self.radii, self.nsamples, self.mlps):
            with jax.named_scope("ball_query"):
                nb = ball_query(xyz, centers, radius=radius, max_neighbors=nsample)
            with jax.named_scope("group"):
                # The MLP's first layer on [relative xyz, neighbour features] is computed as
                # rel @ W_xyz + (features @ W_feat)[neighbours]: the product with the features is
                # taken per point (N rows) and gathered, instead of gathering the C-wide features
                # and multiplying on M * K rows (docs/performance.md). Relative xyz is not divided
                # by the radius (docs/architecture.md §2).
                w1 = mlp.linears[0].kernel[...]
                rel = gather_points(xyz, nb.idx) - centers[:, :, None, :]
                z = matmul(rel, w1[:3])
                if features is not None:
                    z = z + gather_points(matmul(features, w1[3:]), nb.idx)
            with jax.named_scope("mlp"):
                h = mlp.after_first_product(z)  # (B, M, K, C)
            with jax.named_scope("pool"):
                # Unfilled slots repeat the first hit, so the max over all K slots is the max
                # over the hits; a centre with no hit (only possible with masked points) gets 0.
                pooled = _max_over_neighbors(h)
                outs.append(jnp.where(jnp.any(nb.mask, axis=2)[..., None], pooled, 0.0))
        return centers, jnp.concatenate(outs, axis=-1)


class FeaturePropagation(nnx.Module):
    """3-NN interpolation from a coarse level to a finer one, skip concat, shared MLP."""

    def __init__(
        self, in_channels: int, widths: Sequence[int], *, bn_momentum: float, rngs: nnx.Rngs
    ):
        self.mlp = SharedMLP(in_channels, widths, bn_momentum=bn_momentum, rngs=rngs)

    def __call__(
        self,
        fine_xyz: jax.Array,
        coarse_xyz: jax.Array,
        fine_features: jax.Array | None,
        coarse_features: jax.Array,
    ) -> jax.Array:
        """fine_xyz (B, N, 3), coarse_xyz (B, M, 3), fine_features (B, N, C1) or None,
        coarse_features (B, M, C2) -> (B, N, widths[-1])."""
        # MLP(concat[interp(F), skip]) with the first (bias-free) layer split and moved in front
        # of the interpolation, which is linear: interp(F) W_a = interp(F W_a). The product is
        # taken on the M coarse rows, and the interpolated tensor has the first layer's width.
        idx, w = three_nn_weights(fine_xyz, coarse_xyz)
        w1 = self.mlp.linears[0].kernel[...]
        c = coarse_features.shape[-1]
        z = interpolate_with(matmul(coarse_features, w1[:c]), idx, w)
        if fine_features is not None:
            z = z + matmul(fine_features, w1[c:])
        return self.mlp.after_first_product(z)


class PointNet2MSG(nnx.Module):
    """The 4-level MSG PointNet++; output (B, N, `fp_mlps[-1][-1]`) per-point features."""

    def __init__(
        self,
        *,
        centers: Sequence[int] = SA_CENTERS,
        radii: Sequence[Sequence[float]] = SA_RADII,
        nsamples: Sequence[int] = SA_NSAMPLES,
        sa_mlps: Sequence[Sequence[int]] = SA_MLPS,
        fp_mlps: Sequence[Sequence[int]] = FP_MLPS,
        bn_momentum: float = 0.9,
        skip_small_norm: bool = False,
        rngs: nnx.Rngs,
    ):
        if not (len(centers) == len(radii) == len(sa_mlps) == len(fp_mlps)):
            raise ValueError(
                f"centers/radii/sa_mlps/fp_mlps need equal lengths, got {len(centers)}, "
                f"{len(radii)}, {len(sa_mlps)}, {len(fp_mlps)}"
            )
        sa, channels, c_in = [], [], 0
        for m, r, widths in zip(centers, radii, sa_mlps):
            level = SetAbstractionMSG(
                c_in,
                m,
                r,
                nsamples,
                widths,
                bn_momentum=bn_momentum,
                skip_small_norm=skip_small_norm,
                rngs=rngs,
            )
            sa.append(level)
            c_in = level.out_channels
            channels.append(c_in)
        self.sa = nnx.List(sa)
        # FP deepest first; the skip at level i is SA level i-1's output (none at the input).
        skips = [*channels[:-1][::-1], 0]
        fp, c_in = [], channels[-1]
        for skip, widths in zip(skips, fp_mlps):
            fp.append(FeaturePropagation(c_in + skip, widths, bn_momentum=bn_momentum, rngs=rngs))
            c_in = widths[-1]
        self.fp = nnx.List(fp)
        self.out_channels = c_in

    @classmethod
    def from_config(cls, config, *, rngs: nnx.Rngs) -> PointNet2MSG:
        """The backbone a network config describes: its ``sa_centers``, ``sa_radii``,
        ``sa_nsamples``, ``sa_mlps``, ``fp_mlps``, ``bn_momentum`` and ``fps_skip_small_norm``
        (the fields ``ComPoseConfig`` and ``AgPoseConfig`` share)."""
        return cls(
            centers=config.sa_centers,
            radii=config.sa_radii,
            nsamples=config.sa_nsamples,
            sa_mlps=config.sa_mlps,
            fp_mlps=config.fp_mlps,
            bn_momentum=config.bn_momentum,
            skip_small_norm=config.fps_skip_small_norm,
            rngs=rngs,
        )

    def __call__(self, xyz: jax.Array) -> jax.Array:
        """xyz: (B, N, 3) float32 centred points in metres -> (B, N, out_channels) float32."""
        if xyz.ndim != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz must be (B, N, 3), got {xyz.shape}")
        level_xyz, level_feat = [xyz], [None]
        with jax.named_scope("pointnet2"):
            for i, level in enumerate(self.sa):
                with jax.named_scope(f"sa{i + 1}"):
                    c, f = level(level_xyz[-1], level_feat[-1])
                level_xyz.append(c)
                level_feat.append(f)
            h = level_feat[-1]
            for i, fp in enumerate(self.fp):  # fp1 is the deepest level
                fine = len(self.sa) - 1 - i
                with jax.named_scope(f"fp{i + 1}"):
                    h = fp(level_xyz[fine], level_xyz[fine + 1], level_feat[fine], h)
        return h
