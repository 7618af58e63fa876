"""The size rules of `models.compose.size_from_outputs` on synthetic shapes with a known box."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compose_jax.models.compose import size_from_outputs
from compose_jax.models.config import SIZE_SOURCES, ComPoseConfig


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _box_case(extents, *, seed=0, n=4000, outlier=None):
    """Points on the surface of an axis-aligned box (object frame), posed by (R, t)."""
    rng = np.random.default_rng(seed)
    ext = np.asarray(extents, np.float64)
    u = rng.uniform(-0.5, 0.5, size=(n, 3)) * ext
    axis = rng.integers(0, 3, size=n)
    u[np.arange(n), axis] = np.sign(rng.normal(size=n)) * ext[axis] / 2  # onto a face
    if outlier is not None:
        u[0] = outlier
    r, t = _rotation(seed), np.array([0.1, -0.2, 0.7])
    p_com = u @ r.T + t  # camera = R x + t
    s = np.linalg.norm(ext)
    o_kpt = u[:64] / s  # NOCS of 64 of the points: unit box diagonal
    return [jnp.asarray(x[None], jnp.float32) for x in (r, t, np.array(s), p_com, o_kpt)]


def test_every_rule_recovers_a_clean_box():
    ext = np.array([0.08, 0.20, 0.12])
    r, t, s, p_com, o_kpt = _box_case(ext)
    for rule in ("completion", "completion_scaled"):
        got = np.asarray(size_from_outputs(rule, r, t, s, p_com, o_kpt))[0]
        np.testing.assert_allclose(got, ext, rtol=5e-3, err_msg=rule)
    # the trimmed range loses a little of each side but keeps the proportions and the diagonal
    got = np.asarray(size_from_outputs("trimmed_scaled", r, t, s, p_com, o_kpt))[0]
    np.testing.assert_allclose(np.linalg.norm(got), np.linalg.norm(ext), rtol=1e-5)
    np.testing.assert_allclose(got, ext, rtol=0.05)
    # 64 keypoints reach the box's faces only roughly: "nocs" is shorter, never longer
    got = np.asarray(size_from_outputs("nocs", r, t, s, p_com, o_kpt))[0]
    assert np.all(got <= ext * (1 + 1e-5)) and np.all(got > 0.5 * ext)


def test_scaled_rules_take_the_diagonal_from_the_umeyama_scale():
    ext = np.array([0.10, 0.10, 0.25])
    r, t, _, p_com, o_kpt = _box_case(ext)
    s = jnp.asarray([0.5])  # a scale unlike the shape's own diagonal (0.287)
    for rule in ("completion_scaled", "nocs_scaled", "trimmed_scaled"):
        got = np.asarray(size_from_outputs(rule, r, t, s, p_com, o_kpt))[0]
        np.testing.assert_allclose(np.linalg.norm(got), 0.5, rtol=1e-5, err_msg=rule)
    plain = np.asarray(size_from_outputs("completion", r, t, s, p_com, o_kpt))[0]
    np.testing.assert_allclose(plain, ext, rtol=5e-3)  # the plain rule ignores s


def test_one_stray_point_stretches_the_extent_but_not_the_trimmed_rule():
    ext = np.array([0.08, 0.20, 0.12])
    r, t, s, p_com, o_kpt = _box_case(ext, outlier=[0.0, 0.6, 0.0])  # 0.5 m past the top face
    plain = np.asarray(size_from_outputs("completion", r, t, s, p_com, o_kpt))[0]
    assert plain[1] > 0.6  # the whole box stretched to the stray point
    scaled = np.asarray(size_from_outputs("completion_scaled", r, t, s, p_com, o_kpt))[0]
    assert abs(scaled[1] / np.linalg.norm(scaled) - ext[1] / np.linalg.norm(ext)) > 0.1
    trimmed = np.asarray(size_from_outputs("trimmed_scaled", r, t, s, p_com, o_kpt))[0]
    np.testing.assert_allclose(trimmed, ext, rtol=0.05)


def test_collapsed_shape_is_finite_with_finite_gradients():
    r = jnp.eye(3)[None]
    t, s = jnp.zeros((1, 3)), jnp.asarray([0.3])
    p_com = jnp.zeros((1, 32, 3))  # every point at the centre: zero extents
    o_kpt = jnp.zeros((1, 8, 3))
    for rule in ("completion_scaled", "nocs_scaled", "trimmed_scaled"):
        got = np.asarray(size_from_outputs(rule, r, t, s, p_com, o_kpt))[0]
        np.testing.assert_allclose(got, np.full(3, 0.3 / np.sqrt(3.0)), rtol=1e-6, err_msg=rule)
        grads = jax.grad(
            lambda p, o, rule=rule: size_from_outputs(rule, r, t, s, p, o).sum(), argnums=(0, 1)
        )(p_com, o_kpt)
        assert all(np.all(np.isfinite(g)) for g in grads), rule


def test_unknown_rule_is_a_value_error_naming_it():
    r, t, s, p_com, o_kpt = _box_case([0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="rule.*'extent'"):
        size_from_outputs("extent", r, t, s, p_com, o_kpt)
    with pytest.raises(ValueError, match="size_from"):
        ComPoseConfig(size_from="extent")
    for rule in SIZE_SOURCES:
        ComPoseConfig(size_from=rule)  # every rule is a valid config value
