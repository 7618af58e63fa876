"""Shared argument checks: every op raises ValueError naming the argument and what it got."""

from collections.abc import Sequence

import jax.numpy as jnp


def check_array(name: str, x, shape: Sequence[int | None], *, floating: bool = False):
    """Checks rank and the fixed dimensions of ``x``; ``None`` in ``shape`` matches any size."""
    x_shape = tuple(jnp.shape(x))
    if len(x_shape) != len(shape) or any(s is not None and s != d for s, d in zip(shape, x_shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got shape {x_shape}")
    if floating and not jnp.issubdtype(jnp.result_type(x), jnp.floating):
        raise ValueError(f"{name} must be a floating array, got dtype {jnp.result_type(x)}")
    return x_shape


def check_points(name: str, x, batch: int | None = None, count: int | None = None):
    """Checks a (B, N, 3) floating point cloud, optionally against a known B and N."""
    return check_array(name, x, (batch, count, 3), floating=True)


def check_mask(name: str, mask, shape: tuple[int, ...]):
    """Checks an optional boolean mask of exactly ``shape``; returns an all-True mask for None."""
    if mask is None:
        return jnp.ones(shape, dtype=bool)
    if tuple(jnp.shape(mask)) != tuple(shape):
        raise ValueError(
            f"{name} must have shape {tuple(shape)}, got shape {tuple(jnp.shape(mask))}"
        )
    if jnp.result_type(mask) != jnp.bool_:
        raise ValueError(f"{name} must be a boolean array, got dtype {jnp.result_type(mask)}")
    return jnp.asarray(mask)


def check_positive_int(name: str, value, *, maximum: int | None = None) -> int:
    """Checks a static positive Python int (optionally <= maximum)."""
    if isinstance(value, bool) or not isinstance(value, int | jnp.integer) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be at most {maximum}, got {value}")
    return int(value)


def safe_sqrt(x):
    """sqrt with a zero (not infinite) derivative at 0: the double-``where`` shim."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm(x, axis=-1):
    """Euclidean norm along ``axis`` whose derivative at the zero vector is 0, not NaN."""
    return safe_sqrt(jnp.sum(x * x, axis=axis))


def pairwise_sq_dists(a, b):
    """(B, M, 3), (B, N, 3) -> (B, M, N) squared distances by the direct difference form.

    The difference form is exact for coincident points (0, never -1e-7) so ties and duplicates
    order like a numpy reference; XLA fuses it into one elementwise pass.
    """
    diff = a[:, :, None, :] - b[:, None, :, :]
    return jnp.sum(diff * diff, axis=-1)
