"""Rotation and box helpers against closed forms and numpy references."""

import jax
import numpy as np
import ops_reference as ref
import pytest

from compose_jax import ops


def _ry(theta):
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


def _rots(seed, n):
    return np.asarray(ops.random_rotation(jax.random.key(seed), (n,)))


def test_random_rotation_is_proper_and_uniform():
    r = _rots(0, 4000)
    assert r.shape == (4000, 3, 3)
    np.testing.assert_allclose(
        r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-5
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
    # Haar measure: E[R] = 0 and the rotation angle has density (1 - cos t) / pi, mean pi/2 + 2/pi.
    assert np.abs(r.mean(0)).max() < 0.05
    angle = np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert abs(angle.mean() - (np.pi / 2 + 2 / np.pi)) < 0.03
    assert ops.random_rotation(jax.random.key(0), (2, 5)).shape == (2, 5, 3, 3)


def test_geodesic_and_y_axis_angle():
    r1 = _rots(1, 64)
    theta = np.linspace(0.0, np.pi, 64)
    axis = np.random.default_rng(2).normal(size=(64, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    k = np.cross(np.eye(3)[None], axis[:, None])  # row i is e_i x axis: the skew matrix of axis
    rel = (
        np.eye(3) + np.sin(theta)[:, None, None] * k + (1 - np.cos(theta))[:, None, None] * (k @ k)
    )
    r2 = r1 @ rel
    np.testing.assert_allclose(ops.geodesic_angle(r1, r2), theta, atol=1e-5)
    np.testing.assert_allclose(ops.geodesic_angle(r1, r1), 0.0, atol=1e-5)
    want_y = np.arccos(np.clip(np.sum(r1[:, :, 1] * r2[:, :, 1], -1), -1, 1))
    np.testing.assert_allclose(ops.y_axis_angle(r1, r2), want_y, atol=1e-4)
    # A yaw about the object's y axis does not change the y axis.
    np.testing.assert_allclose(ops.y_axis_angle(r1, r1 @ _ry(theta)), 0.0, atol=1e-5)
    g = jax.grad(lambda a: ops.geodesic_angle(a, a).sum() + ops.y_axis_angle(a, a).sum())(r1)
    assert np.isfinite(g).all()  # atan2 form: finite at zero angle


def test_rotation_6d_round_trip():
    r = _rots(3, 16)
    d6 = ops.matrix_to_rotation_6d(r)
    np.testing.assert_array_equal(d6, r[:, :2].reshape(16, 6))
    np.testing.assert_allclose(ops.rotation_6d_to_matrix(d6), r, atol=1e-5)
    raw = np.random.default_rng(4).normal(size=(16, 6)).astype(np.float32)
    m = np.asarray(ops.rotation_6d_to_matrix(raw))
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-5)
    np.testing.assert_allclose(
        m[:, 0], raw[:, :3] / np.linalg.norm(raw[:, :3], axis=1, keepdims=True), atol=1e-6
    )


def test_remove_symmetric_yaw():
    r = _rots(5, 32)
    yaw = np.random.default_rng(6).uniform(-np.pi, np.pi, 32)
    canon = np.asarray(ops.remove_symmetric_yaw(r))
    np.testing.assert_allclose(ops.remove_symmetric_yaw(r @ _ry(yaw)), canon, atol=1e-5)
    np.testing.assert_allclose(canon[:, :, 1], r[:, :, 1], atol=1e-6)  # y axis kept
    np.testing.assert_allclose(np.linalg.det(canon), 1.0, atol=1e-5)
    np.testing.assert_allclose(
        ops.remove_symmetric_yaw(_ry(yaw)), np.broadcast_to(np.eye(3), (32, 3, 3)), atol=1e-5
    )
    # The peers' numpy formula, a = R00 + R22, b = R02 - R20.
    a, b = r[:, 0, 0] + r[:, 2, 2], r[:, 0, 2] - r[:, 2, 0]
    nrm = np.hypot(a, b)
    s_map = np.zeros((32, 3, 3))
    s_map[:, 0, 0], s_map[:, 0, 2], s_map[:, 1, 1] = a / nrm, -b / nrm, 1.0
    s_map[:, 2, 0], s_map[:, 2, 2] = b / nrm, a / nrm
    np.testing.assert_allclose(canon, r @ s_map, atol=1e-5)


def test_box_corners():
    r = _rots(7, 3)
    t = np.random.default_rng(8).normal(size=(3, 3)).astype(np.float32)
    size = np.random.default_rng(9).uniform(0.1, 1.0, size=(3, 3)).astype(np.float32)
    got = np.asarray(ops.box_corners(r, t, size))
    for b in range(3):
        np.testing.assert_allclose(got[b], ref.box_corners(r[b], t[b], size[b]), atol=1e-5)
    np.testing.assert_allclose(got.mean(1), t, atol=1e-5)
    np.testing.assert_allclose(
        np.linalg.norm(got[:, 0] - got[:, 7], axis=-1), np.linalg.norm(size, axis=-1), rtol=1e-5
    )


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: ops.geodesic_angle(np.eye(3)[:2], np.eye(3)), "r1 must have shape"),
        (lambda: ops.y_axis_angle(np.eye(3), np.ones(3)), "r2 must have shape"),
        (lambda: ops.rotation_6d_to_matrix(np.ones((2, 5))), "d6 must have shape"),
        (lambda: ops.remove_symmetric_yaw(np.ones((2, 3))), "rotation must have shape"),
        (
            lambda: ops.box_corners(np.ones((2, 3, 3)), np.ones((2, 3)), np.ones((2, 2))),
            "size must have shape",
        ),
        (
            lambda: ops.box_corners(np.ones((3, 3)), np.ones((2, 3)), np.ones((2, 3))),
            "rotation must have shape",
        ),
    ],
)
def test_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()
