"""Every op gives the eager result under jax.jit, under jax.vmap, and on a sharded batch."""

import jax
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec

from compose_jax import ops

B, N, M = 4, 16, 4  # B divisible by the 4 fake CPU devices of tests/conftest.py


def _inputs():
    rng = np.random.default_rng(0)
    f = lambda *s: rng.normal(size=s).astype(np.float32)  # noqa: E731
    return dict(
        p=f(B, N, 3),
        q=f(B, M, 3),
        feat=f(B, M, 5),
        mask=rng.random((B, N)) < 0.8,
        rot=np.asarray(ops.random_rotation(jax.random.key(1), (B,))),
        t=f(B, 3),
        size=np.abs(f(B, 3)),
        d6=f(B, 6),
    )


# Each case maps the dict of (B, ...) arrays to a pytree of (B, ...) outputs.
CASES = {
    "fps": lambda a: ops.sample_farthest_points(a["p"], M, mask=a["mask"]),
    "ball_query": lambda a: ops.ball_query(
        a["p"], a["q"], radius=1.0, max_neighbors=5, mask=a["mask"]
    ),
    "knn": lambda a: ops.knn_points(a["q"], a["p"], k=3, mask=a["mask"]),
    "gather": lambda a: ops.gather_points(a["p"], ops.knn_points(a["q"], a["p"], k=3).idx),
    "interp": lambda a: ops.three_nn_interpolate(a["p"], a["q"], a["feat"]),
    "chamfer": lambda a: ops.chamfer_distance(a["p"], a["q"], x_mask=a["mask"], block_size=5),
    "umeyama": lambda a: ops.umeyama(a["p"], a["p"] * 2.0 + 1.0, weights=a["mask"]),
    "angles": lambda a: (
        ops.geodesic_angle(a["rot"], a["rot"][::-1]),
        ops.y_axis_angle(a["rot"], a["rot"][::-1]),
    ),
    "rot6d": lambda a: (ops.rotation_6d_to_matrix(a["d6"]), ops.matrix_to_rotation_6d(a["rot"])),
    "yaw": lambda a: ops.remove_symmetric_yaw(a["rot"]),
    "boxes": lambda a: ops.box_corners(a["rot"], a["t"], a["size"]),
}


def _close(got, want):
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert g.shape == w.shape and g.dtype == w.dtype
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=2e-5, atol=1e-5)


@pytest.fixture(scope="module")
def arrays():
    return _inputs()


@pytest.fixture(scope="module")
def mesh():
    return jax.make_mesh((jax.device_count(),), ("data",), axis_types=(jax.sharding.AxisType.Auto,))


@pytest.mark.parametrize("name", list(CASES))
def test_jit_vmap_and_sharded_equal_eager(name, arrays, mesh):
    fn = CASES[name]
    eager = fn(arrays)  # op-by-op dispatch
    _close(jax.jit(fn)(arrays), eager)
    # vmap over a new leading axis: two copies of the batch, the second one permuted.
    perm = np.array([1, 0, 3, 2])
    stacked = jax.tree.map(lambda x: np.stack([x, x[perm]]), arrays)
    mapped = jax.jit(jax.vmap(fn))(stacked)
    _close(jax.tree.map(lambda x: x[0], mapped), eager)
    _close(jax.tree.map(lambda x: x[1], mapped), jax.tree.map(lambda x: x[perm], eager))
    # A batch sharded over the fake devices.
    assert jax.device_count() == 4
    sharded = jax.device_put(arrays, NamedSharding(mesh, PartitionSpec("data")))
    assert len(sharded["p"].sharding.device_set) == 4
    _close(jax.jit(fn)(sharded), eager)
