"""ops._reduce.first_argmin: jnp.argmin's index (ties: the first) by two plain reductions."""

import jax.numpy as jnp
import numpy as np

from compose_jax.ops._reduce import first_argmin


def test_first_argmin_equals_numpy_argmin_with_ties_and_infinities():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 4, size=(3, 5, 7)).astype(np.float32)  # many ties
    x[1, 2] = np.inf  # a row with no finite entry -> index 0, as argmin
    x[2, :, 3] = -np.inf
    for axis in (0, 1, 2, -1):
        got = np.asarray(first_argmin(jnp.asarray(x), axis=axis))
        np.testing.assert_array_equal(got, np.argmin(x, axis=axis))
        assert got.dtype == np.int32
    kept = first_argmin(jnp.asarray(x), axis=1, keepdims=True)
    np.testing.assert_array_equal(np.asarray(kept), np.argmin(x, axis=1)[:, None, :])
