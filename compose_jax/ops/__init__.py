"""Geometric point-cloud ops of ComPose in pure ``jax.numpy``.

No flax, optax, orbax or ml_collections here: every function takes explicit arrays and keyword
hyper-parameters, is batched with static shapes, and works under ``jax.jit``, ``jax.vmap`` and on
NamedSharding-placed batches. Padded clouds use boolean masks (True = real point), never ``-1``
index sentinels. Bad input raises ``ValueError`` naming the argument and the shape it got.

Shape letters, used in every docstring of the package:

- ``B``: batch (examples).
- ``N``: input points per cloud.
- ``M``: sampled centres / queries per cloud.
- ``K``: neighbours per centre.
- ``C``: channels (feature width).
- ``H``: attention heads.

Pose convention, column vectors: ``y = s R x + t`` with R (B, 3, 3), t (B, 3), s (B,).

Example:
  >>> import jax, jax.numpy as jnp
  >>> from compose_jax import ops
  >>> pts = jax.random.normal(jax.random.key(0), (2, 128, 3))
  >>> idx, centers = ops.sample_farthest_points(pts, 16)
  >>> nb = ops.ball_query(pts, centers, radius=0.5, max_neighbors=8)
  >>> ops.group_relative(pts, centers, nb.idx).shape
  (2, 16, 8, 3)
  >>> ops.chamfer_distance(pts, centers).distance.shape
  (2,)
"""

from compose_jax.ops._types import Chamfer, Neighbors, Similarity
from compose_jax.ops.boxes import box_corners
from compose_jax.ops.chamfer import chamfer_distance
from compose_jax.ops.grouping import (
    ball_query,
    gather_points,
    group_relative,
    interpolate_with,
    knn_points,
    three_nn_interpolate,
    three_nn_weights,
)
from compose_jax.ops.rotation import (
    geodesic_angle,
    matrix_to_rotation_6d,
    random_rotation,
    remove_symmetric_yaw,
    rotation_6d_to_matrix,
    y_axis_angle,
)
from compose_jax.ops.sampling import sample_farthest_points
from compose_jax.ops.umeyama import procrustes, umeyama

__all__ = [
    "Chamfer",
    "Neighbors",
    "Similarity",
    "ball_query",
    "box_corners",
    "chamfer_distance",
    "gather_points",
    "geodesic_angle",
    "group_relative",
    "knn_points",
    "matrix_to_rotation_6d",
    "procrustes",
    "random_rotation",
    "remove_symmetric_yaw",
    "rotation_6d_to_matrix",
    "sample_farthest_points",
    "interpolate_with",
    "three_nn_interpolate",
    "three_nn_weights",
    "umeyama",
    "y_axis_angle",
]
