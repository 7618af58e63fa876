"""AG-Pose's in-network training augmentation and its inverse mapping (pure jax.numpy).

Public code: ``Leeiieeo/AG-Pose: utils/data_utils.py generate_augmentation`` and
``model/Net.py`` (forward). Per sample: a shift dt ~ U(-0.02, 0.02) m per axis, a rotation
dr = Rx(a0) Ry(a1) Rz(a2) with each angle ~ U(-20, 20) degrees, one isotropic factor
ds ~ U(0.8, 1.2). The centred cloud becomes, in row form, P' = ((P - dt) / ds) @ dr (column form
p' = dr^T (p - dt) / ds); predictions made in that frame map back as x = ds dr x' + dt (+ the
centroid), R = dr R', t = dt + ds dr t' (+ the centroid), s = ds s'. NOCS are unchanged.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

_HI = jax.lax.Precision.HIGHEST


class Augmentation(NamedTuple):
    """One draw per sample: rotation (B, 3, 3), shift (B, 3) metres, scale (B,)."""

    rotation: jax.Array
    shift: jax.Array
    scale: jax.Array


def euler_xyz_matrix(angles: jax.Array) -> jax.Array:
    """(B, 3) radians -> (B, 3, 3) Rx(a0) @ Ry(a1) @ Rz(a2), right-handed elementary rotations."""
    c, s = jnp.cos(angles), jnp.sin(angles)
    one, zero = jnp.ones_like(c[:, 0]), jnp.zeros_like(c[:, 0])

    def mat(rows):
        return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)

    rx = mat([[one, zero, zero], [zero, c[:, 0], -s[:, 0]], [zero, s[:, 0], c[:, 0]]])
    ry = mat([[c[:, 1], zero, s[:, 1]], [zero, one, zero], [-s[:, 1], zero, c[:, 1]]])
    rz = mat([[c[:, 2], -s[:, 2], zero], [s[:, 2], c[:, 2], zero], [zero, zero, one]])
    return jnp.einsum("bij,bjk,bkl->bil", rx, ry, rz, precision=_HI)


def sample_augmentation(
    key: jax.Array,
    batch: int,
    *,
    max_angle_deg: float = 20.0,
    max_shift: float = 0.02,
    scale_range: tuple[float, float] = (0.8, 1.2),
) -> Augmentation:
    """Draws ``batch`` independent augmentations (uniform distributions, module docstring)."""
    k_t, k_r, k_s = jax.random.split(key, 3)
    shift = jax.random.uniform(k_t, (batch, 3), minval=-max_shift, maxval=max_shift)
    lim = jnp.deg2rad(max_angle_deg)
    angles = jax.random.uniform(k_r, (batch, 3), minval=-lim, maxval=lim)
    lo, hi = scale_range
    scale = jax.random.uniform(k_s, (batch,), minval=lo, maxval=hi)
    return Augmentation(rotation=euler_xyz_matrix(angles), shift=shift, scale=scale)


def augment_points(points: jax.Array, aug: Augmentation) -> jax.Array:
    """(B, N, 3) centred cloud -> ((P - dt) / ds) @ dr, the frame the network works in."""
    p = (points - aug.shift[:, None, :]) / aug.scale[:, None, None]
    return jnp.einsum("bni,bij->bnj", p, aug.rotation, precision=_HI)


def unaugment_points(points: jax.Array, aug: Augmentation) -> jax.Array:
    """Inverse of ``augment_points``: (x' @ dr^T) * ds + dt, (B, P, 3) -> (B, P, 3)."""
    x = jnp.einsum("bnj,bij->bni", points, aug.rotation, precision=_HI)
    return x * aug.scale[:, None, None] + aug.shift[:, None, :]


def unaugment_pose(
    rotation: jax.Array, translation: jax.Array, size: jax.Array, aug: Augmentation
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A pose predicted in the augmented frame, in the centred input frame: R = dr R',
    t = dt + ds dr t', s = ds s'. rotation (B, 3, 3), translation (B, 3), size (B, 3)."""
    r = jnp.einsum("bij,bjk->bik", aug.rotation, rotation, precision=_HI)
    t = aug.shift + aug.scale[:, None] * jnp.einsum(
        "bij,bj->bi", aug.rotation, translation, precision=_HI
    )
    return r, t, size * aug.scale[:, None]


def check_augmentation(aug: Augmentation, batch: int) -> Augmentation:
    """ValueError unless the fields have shapes (B, 3, 3), (B, 3), (B,)."""
    want = {"rotation": (batch, 3, 3), "shift": (batch, 3), "scale": (batch,)}
    for name, shape in want.items():
        got = tuple(jnp.shape(getattr(aug, name)))
        if got != shape:
            raise ValueError(f"augmentation.{name} must have shape {shape}, got {got}")
    return aug
