"""Result containers of the ops (NamedTuples, so they are pytrees)."""

from typing import NamedTuple

import jax


class Neighbors(NamedTuple):
    """Neighbour lists of ``knn_points`` and ``ball_query``.

    Attributes:
      idx: (B, M, K) int32, indices into the searched cloud; padded slots repeat the first hit.
      dists: (B, M, K) float, squared distances to ``idx`` (padded slots: that of the repeated hit).
      mask: (B, M, K) bool, True for real neighbours, False for padding.
    """

    idx: jax.Array
    dists: jax.Array
    mask: jax.Array


class Similarity(NamedTuple):
    """A similarity transform ``y = scale * rotation @ x + translation`` (column vectors).

    Attributes:
      rotation: (B, 3, 3) float, proper rotation (det +1).
      translation: (B, 3) float.
      scale: (B,) float.
    """

    rotation: jax.Array
    translation: jax.Array
    scale: jax.Array


class Chamfer(NamedTuple):
    """Per-example Chamfer distance; ``distance == x_to_y + y_to_x``.

    Attributes:
      distance: (B,) float.
      x_to_y: (B,) float, mean over valid x of the (squared) distance to the nearest valid y.
      y_to_x: (B,) float, mean over valid y of the (squared) distance to the nearest valid x.
    """

    distance: jax.Array
    x_to_y: jax.Array
    y_to_x: jax.Array
