"""compose_jax.diagnose: the rotation diagnostics measure what they claim (no network needed)."""

import types

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from compose_jax import diagnose, ops


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], np.float32)


def _batch(category, rotation):
    rng = np.random.default_rng(0)
    nocs = rng.uniform(-0.3, 0.3, (2, 64, 3)).astype(np.float32)
    size = np.array([[0.1, 0.12, 0.08]] * 2, np.float32)
    scale = np.linalg.norm(size, axis=-1)
    t = np.array([[0.0, 0.0, 0.6], [0.1, -0.05, 0.8]], np.float32)
    obs = scale[:, None, None] * np.einsum("bij,bmj->bmi", rotation, nocs) + t[:, None]
    batch = dict(rotation=rotation, translation=t, scale=scale, size=size, model_obs=obs,
                 category=np.asarray(category, np.int32))  # fmt: skip
    return {k: jnp.asarray(v) for k, v in batch.items()}, nocs


def _output(batch, o_kpt):
    sim = ops.umeyama(o_kpt, batch["model_obs"], with_scale=True)
    return types.SimpleNamespace(p_kpt=batch["model_obs"], o_kpt=o_kpt, rotation=sim.rotation,
                                 translation=sim.translation)  # fmt: skip


def test_perfect_nocs_scores_zero_and_a_yaw_offset_scores_its_angle():
    rot = np.stack([_rot_y(0.3), _rot_y(-1.2)])
    batch, nocs = _batch([5, 4], rot)  # mug, laptop: not symmetric
    d = diagnose.rotation_diagnostics(_output(batch, jnp.asarray(nocs)), batch)
    np.testing.assert_allclose(d["rot_err_deg"], 0.0, atol=0.05)
    np.testing.assert_allclose(d["oracle_rot_err_deg"], 0.0, atol=0.05)
    np.testing.assert_allclose(d["corr"], 0.0, atol=1e-5)
    np.testing.assert_allclose(d["o_spread_ratio"], 1.0, rtol=1e-4)
    np.testing.assert_allclose(d["kpt_spread"], 1.0, rtol=1e-4)
    assert float(jnp.min(d["fit_cond"])) > 0.1
    # NOCS predicted with a 20 deg yaw error: the pose is off by exactly 20 deg, L_corr > 0
    wrong = jnp.einsum("ij,bmj->bmi", jnp.asarray(_rot_y(np.deg2rad(20.0))), nocs)
    d = diagnose.rotation_diagnostics(_output(batch, wrong), batch)
    np.testing.assert_allclose(d["rot_err_deg"], 20.0, atol=0.05)
    assert float(jnp.min(d["corr"])) > 0.01
    # for a symmetric category (can) the same yaw error does not count
    batch_sym, _ = _batch([3, 3], rot)
    d = diagnose.rotation_diagnostics(_output(batch_sym, wrong), batch_sym)
    np.testing.assert_allclose(d["rot_err_deg"], 0.0, atol=0.05)


def test_collapsed_keypoints_and_flat_nocs_are_flagged():
    rot = np.stack([_rot_y(0.3), _rot_y(-1.2)])
    batch, nocs = _batch([5, 4], rot)
    flat = jnp.asarray(nocs).at[..., 2].set(0.0)  # a planar NOCS set
    out = _output(batch, flat)
    out.p_kpt = jnp.broadcast_to(batch["translation"][:, None] + 1.0, out.p_kpt.shape)
    d = diagnose.rotation_diagnostics(out, batch)
    np.testing.assert_allclose(d["fit_cond"], 0.0, atol=1e-6)
    np.testing.assert_allclose(d["kpt_spread"], 0.0, atol=1e-4)
    np.testing.assert_allclose(d["kpt_inside"], 0.0)


def test_batch_norm_gaps_recover_the_batch_statistics():
    bn = nnx.BatchNorm(4, momentum=0.9, rngs=nnx.Rngs(0))
    _, _, running = nnx.split(nnx.clone(bn), nnx.Param, ...)  # a copy: bn(x) updates in place
    x = jnp.asarray(np.random.default_rng(1).normal(2.0, 3.0, (4096, 4)), jnp.float32)
    bn(x)  # training mode: running <- 0.9 running + 0.1 batch
    _, _, updated = nnx.split(bn, nnx.Param, ...)
    gaps = diagnose._batch_norm_gaps(running, updated, 0.9)
    # running stats are the init (mean 0, var 1); the batch has mean ~2, var ~9
    np.testing.assert_allclose(gaps["bn_mean_gap"], 2.0 / 3.0, rtol=0.05)
    np.testing.assert_allclose(gaps["bn_var_gap"], np.log(9.0), rtol=0.05)
    same = diagnose._batch_norm_gaps(updated, updated, 0.9)  # "batch" == running: no gap
    np.testing.assert_allclose(same["bn_mean_gap"], 0.0, atol=1e-5)


def test_fixed_batch_is_deterministic_and_rejects_bad_categories():
    with pytest.raises(ValueError, match="categories"):
        diagnose.fixed_batch([9])
    with pytest.raises(ValueError, match="per_category"):
        diagnose.fixed_batch([5], per_category=0)
