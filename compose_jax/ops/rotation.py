"""Rotation helpers: angles, uniform sampling, the 6-D representation, symmetric-yaw removal."""

import jax
import jax.numpy as jnp
from jax import lax

from compose_jax.ops._validate import safe_norm, safe_sqrt

_HI = lax.Precision.HIGHEST


def _check_rotations(name: str, r) -> None:
    if jnp.ndim(r) < 2 or tuple(jnp.shape(r)[-2:]) != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got shape {jnp.shape(r)}")


def geodesic_angle(r1: jax.Array, r2: jax.Array) -> jax.Array:
    """Angle of the relative rotation ``r1^T r2``, in radians in [0, pi].

    Computed as ``atan2(|skew part| / 2, (trace - 1) / 2)``, which is accurate near 0 and pi and
    differentiable there (zero derivative at the identity instead of the arccos's NaN).

    Args:
      r1: (..., 3, 3) float rotations.
      r2: (..., 3, 3) float rotations, broadcastable against r1.

    Returns:
      (...) float angles.
    """
    _check_rotations("r1", r1)
    _check_rotations("r2", r2)
    rel = jnp.einsum("...ji,...jk->...ik", r1, r2, precision=_HI)
    cos = 0.5 * (jnp.trace(rel, axis1=-2, axis2=-1) - 1.0)
    axis = jnp.stack(
        [
            rel[..., 2, 1] - rel[..., 1, 2],
            rel[..., 0, 2] - rel[..., 2, 0],
            rel[..., 1, 0] - rel[..., 0, 1],
        ],
        axis=-1,
    )
    return jnp.arctan2(0.5 * safe_norm(axis), cos)


def y_axis_angle(r1: jax.Array, r2: jax.Array) -> jax.Array:
    """Angle between the rotated y axes (second columns), in radians in [0, pi].

    The NOCS evaluation's rotation error for y-symmetric objects (docs/architecture.md §11).

    Args:
      r1: (..., 3, 3) float rotations.
      r2: (..., 3, 3) float rotations, broadcastable against r1.

    Returns:
      (...) float angles.
    """
    _check_rotations("r1", r1)
    _check_rotations("r2", r2)
    a, b = r1[..., :, 1], r2[..., :, 1]
    return jnp.arctan2(safe_norm(jnp.cross(a, b)), jnp.sum(a * b, axis=-1))


def random_rotation(key: jax.Array, shape: tuple[int, ...] = (), dtype=jnp.float32) -> jax.Array:
    """Rotations drawn uniformly (Haar measure) from SO(3).

    A standard normal 4-vector normalised is uniform on S^3; the unit quaternion's rotation matrix
    is then uniform on SO(3).

    Args:
      key: a PRNG key.
      shape: static batch shape.
      dtype: float dtype of the result.

    Returns:
      (*shape, 3, 3) rotations.
    """
    q = jax.random.normal(key, (*tuple(shape), 4), dtype)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _normalize(v, eps):
    return v / jnp.maximum(safe_norm(v)[..., None], eps)


ROTATION_6D_CONVENTIONS = ("zhou", "agpose")


def rotation_6d_to_matrix(
    d6: jax.Array, eps: float = 1e-8, *, convention: str = "zhou"
) -> jax.Array:
    """Zhou et al. (CVPR 2019) 6-D representation to a rotation matrix by Gram-Schmidt.

    ``convention="zhou"``: pytorch3d's convention, the 6 numbers are the first two ROWS of the
    matrix, so ``matrix_to_rotation_6d(rotation_6d_to_matrix(d6))`` is ``d6`` for an orthonormal
    pair. ``convention="agpose"``: AG-Pose's ``Ortho6d2Mat`` (``Leeiieeo/AG-Pose:
    utils/rotation_utils.py``), with u = d6[:3], v = d6[3:]: the SECOND vector fixes the y axis,
    y = v/|v|, z = (u x y)/|u x y|, x = y x z, and R has the COLUMNS [x, y, z].

    Args:
      d6: (..., 6) float.
      eps: norm floor (a zero vector maps to a finite matrix instead of NaN).
      convention: one of ``ROTATION_6D_CONVENTIONS``.

    Returns:
      (..., 3, 3) rotations.
    """
    if jnp.ndim(d6) < 1 or jnp.shape(d6)[-1] != 6:
        raise ValueError(f"d6 must have shape (..., 6), got shape {jnp.shape(d6)}")
    if convention not in ROTATION_6D_CONVENTIONS:
        raise ValueError(f"convention must be one of {ROTATION_6D_CONVENTIONS}, got {convention!r}")
    a1, a2 = d6[..., :3], d6[..., 3:]
    if convention == "agpose":
        y = _normalize(a2, eps)
        z = _normalize(jnp.cross(a1, y), eps)
        return jnp.stack([jnp.cross(y, z), y, z], axis=-1)
    b1 = _normalize(a1, eps)
    b2 = _normalize(a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1, eps)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-2)


def matrix_to_rotation_6d(r: jax.Array) -> jax.Array:
    """Rotation matrix to the 6-D representation (its first two rows, pytorch3d convention).

    Args:
      r: (..., 3, 3) float rotations.

    Returns:
      (..., 6) float.
    """
    _check_rotations("r", r)
    return jnp.reshape(r[..., :2, :], (*jnp.shape(r)[:-2], 6))


def remove_symmetric_yaw(rotation: jax.Array) -> jax.Array:
    """Removes the rotation about the object's y axis, as the peers do for bottle/bowl/can.

    AG-Pose/DPDN ``provider/nocs_dataset.py`` (docs/architecture.md §9): with ``a = R00 + R22`` and
    ``b = R02 - R20``, ``R <- R @ [[a, 0, -b], [0, 1, 0], [b, 0, a]] / sqrt(a^2 + b^2)``. For
    ``R = R' Ry(theta)`` this cancels theta's part, so all rotations that differ only by a yaw
    about y map to one canonical rotation. When ``a = b = 0`` the rotation is returned unchanged.
    Apply it only to symmetric categories, e.g. ``jnp.where(sym[:, None, None], remove(R), R)``.

    Args:
      rotation: (..., 3, 3) float rotations.

    Returns:
      (..., 3, 3) canonicalised rotations.
    """
    _check_rotations("rotation", rotation)
    a = rotation[..., 0, 0] + rotation[..., 2, 2]
    b = rotation[..., 0, 2] - rotation[..., 2, 0]
    norm = safe_sqrt(a * a + b * b)
    ok = norm > 0
    c = jnp.where(ok, a / jnp.where(ok, norm, 1.0), 1.0)
    s = jnp.where(ok, b / jnp.where(ok, norm, 1.0), 0.0)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    s_map = jnp.stack(
        [
            jnp.stack([c, zero, -s], -1),
            jnp.stack([zero, one, zero], -1),
            jnp.stack([s, zero, c], -1),
        ],
        axis=-2,
    )
    return jnp.einsum("...ij,...jk->...ik", rotation, s_map, precision=_HI)
