"""The two-stage completion-then-pose pipeline: P_com feeds AG-Pose; separate (frozen stage 1)
and joint (end to end) training."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from compose_jax import ops
from compose_jax.losses import LossWeights
from compose_jax.losses.two_stage import two_stage_loss
from compose_jax.models import ComPose, FrozenParam, agpose_tiny_config, apply, tiny_config
from compose_jax.models.two_stage import (
    TwoStage,
    TwoStageConfig,
    completion_points,
    load_completion_weights,
    save_completion_weights,
)

FRONT = tiny_config(relation_encoding=False, relation_consistency=False)
POSE = agpose_tiny_config()  # N = 128 < P_com = 32 x 8 = 256: FPS-reduced


def _batch(b=2, n=FRONT.num_points, seed=0):
    k = jax.random.split(jax.random.key(seed), 4)
    rot = ops.random_rotation(k[0], (b,))
    t = jnp.array([[0.0, 0.0, 0.7]] * b) + 0.02 * jax.random.normal(k[1], (b, 3))
    size = jnp.full((b, 3), 0.1)
    scale = jnp.linalg.norm(size, axis=-1)
    model = jax.random.uniform(k[2], (b, 256, 3), minval=-0.3, maxval=0.3)
    obs = scale[:, None, None] * jnp.einsum("bij,bnj->bni", rot, model) + t[:, None]
    front = obs[:, :, 2] <= jnp.median(obs[:, :, 2], axis=1, keepdims=True)  # visible half
    idx = jnp.argsort(~front, axis=1)[:, :n]
    points = jnp.take_along_axis(obs, idx[..., None], axis=1)
    return dict(points=points, category=jnp.array([0, 4][:b], jnp.int32), rotation=rot,
                translation=t, size=size, scale=scale, model_points=model, model_obs=obs)  # fmt: skip


@pytest.fixture(scope="module")
def joint():
    return TwoStage(TwoStageConfig(FRONT, POSE, mode="joint"), rngs=nnx.Rngs(0))


@pytest.fixture(scope="module")
def stage1_file(tmp_path_factory):
    stage1 = ComPose(FRONT, rngs=nnx.Rngs(7))
    return stage1, save_completion_weights(stage1, str(tmp_path_factory.mktemp("s1") / "c.npz"))


def _jit(model, fn):
    """``fn(merged model, *args)`` under one jax.jit (eager op-by-op calls are slow)."""
    graphdef, state = nnx.split(model)

    @jax.jit
    def run(state, *args):
        return fn(nnx.merge(graphdef, state, copy=True), *args)

    return lambda *args: run(state, *args)


def _reference(m, batch):
    m.eval()
    out = apply(m, batch)
    centroid, _, _, comp = m.completion.complete(batch["points"])
    p_com = comp.p_com + centroid[:, None]
    _, fps = ops.sample_farthest_points(p_com, POSE.num_points)
    direct = m.pose(fps, batch["category"])
    return out, p_com, fps, direct.rotation, direct.translation


def test_pcom_replaces_the_partial_input_of_agpose(joint):
    out, p_com, fps, rot, trans = _jit(joint, _reference)(_batch())
    chex.assert_shape(out.p_com, (2, completion_points(FRONT), 3))
    np.testing.assert_allclose(out.p_com, p_com, atol=1e-6)
    np.testing.assert_allclose(out.pose_points, fps, atol=1e-6)  # AG-Pose's input is P_com
    np.testing.assert_allclose(out.rotation, rot, atol=1e-5)
    np.testing.assert_allclose(out.translation, trans, atol=1e-5)
    chex.assert_shape(out.size, (2, 3))
    np.testing.assert_allclose(out.scale, np.linalg.norm(out.size, axis=-1), rtol=1e-6)
    chex.assert_shape(out.pose.heat_map, (2, POSE.kpt_num, POSE.num_points))


def test_joint_gradients_reach_the_completion_through_pcom(joint):
    batch = _batch(seed=1)
    graphdef, params, rest = nnx.split(joint, nnx.Param, ...)

    def loss(params, joint_terms):
        m = nnx.merge(graphdef, params, rest, copy=True)
        m.train()
        out = apply(m, batch, key=jax.random.key(3))
        total, terms = two_stage_loss(out, batch, joint=joint_terms, weights=LossWeights())
        return total.mean(), terms

    @jax.jit  # one compile: AG-Pose's objective alone (with gradients) and the joint terms
    def run(params):
        (_, pose_terms), grads = jax.value_and_grad(lambda p: loss(p, False), has_aux=True)(params)
        return grads, pose_terms, loss(params, True)[1]

    grads, pose_terms, joint_terms = run(params)
    assert "com" not in pose_terms and {"com", "score", "agpose/recon"} <= set(joint_terms)
    np.testing.assert_allclose(joint_terms["agpose/pose"], pose_terms["agpose/pose"], rtol=1e-6)
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))
    # AG-Pose's objective alone trains the completion end to end: its gradient reaches the
    # completion's first layers through P_com
    backbone = jax.tree.leaves(grads["completion"]["backbone"])
    assert max(float(jnp.max(jnp.abs(g))) for g in backbone) > 0


@pytest.mark.parametrize("detach", [True, False])
def test_agpose_targets_built_from_pcom_are_constants(joint, detach):
    # AG-Pose's cd and recon terms use its input cloud as a target. With AG-Pose's outputs held
    # fixed, the loss may depend on P_com only through those targets: detached (the default)
    # that dependence has no gradient, so the completion cannot be pulled onto AG-Pose's
    # reconstruction; undetached it has one.
    batch = _batch(seed=2)

    def train_forward(m, b):
        m.train()
        return apply(m, b, key=jax.random.key(5))

    out = _jit(joint, train_forward)(batch)

    @jax.jit
    def grad(points):
        def total(p):
            value, _ = two_stage_loss(out._replace(pose_points=p), batch, joint=True,
                                      weights=LossWeights(), detach_input_targets=detach)  # fmt: skip
            return value.sum()

        return jax.grad(total)(points), total(points)

    g, total = grad(out.pose_points)
    assert np.isfinite(np.asarray(total)).all() and np.isfinite(np.asarray(g)).all()
    if detach:
        np.testing.assert_array_equal(g, 0.0)
    else:
        assert float(jnp.max(jnp.abs(g))) > 1e-3


def _batch_norms(module):
    return [n for _, n in nnx.iter_graph(module) if isinstance(n, nnx.BatchNorm)]


def test_separate_loads_and_freezes_stage1(stage1_file):
    stage1, path = stage1_file
    cfg = TwoStageConfig(FRONT, POSE, mode="separate", stage1_weights=path)
    model = TwoStage(cfg, rngs=nnx.Rngs(0))
    assert not jax.tree.leaves(nnx.state(model.completion, nnx.Param))  # nothing to train
    frozen = nnx.state(model.completion, FrozenParam)
    for a, b in zip(jax.tree.leaves(frozen), jax.tree.leaves(nnx.state(stage1, nnx.Param))):
        np.testing.assert_array_equal(a, b)
    model.train()  # AG-Pose trains, the frozen completion runs as trained (BatchNorm statistics)
    assert all(bn.use_running_average for bn in _batch_norms(model.completion))
    assert not any(bn.use_running_average for bn in _batch_norms(model.pose))
    batch = _batch(seed=2)

    def stage1_pcom(m, points):
        m.eval()
        return m.complete(points)[3].p_com + points.mean(1)[:, None]

    def train_pcom(m, batch, key):
        m.train()
        return apply(m, batch, key=key).p_com

    ref = _jit(stage1, stage1_pcom)(batch["points"])
    np.testing.assert_allclose(_jit(model, train_pcom)(batch, jax.random.key(0)), ref, atol=1e-5)


def test_bad_configs_and_stage1_files(stage1_file, tmp_path):
    _, path = stage1_file
    with pytest.raises(ValueError, match="two_stage_mode"):
        TwoStageConfig(FRONT, POSE, mode="cascade")
    with pytest.raises(ValueError, match="needs stage1_weights"):
        TwoStageConfig(FRONT, POSE, mode="separate")
    with pytest.raises(ValueError, match="P_com has 64 points"):
        TwoStageConfig(dataclasses.replace(FRONT, points_per_keypoint=2), POSE)
    with pytest.raises(ValueError, match="depth-only"):
        TwoStageConfig(FRONT, dataclasses.replace(POSE, use_rgb=True, image_encoder="small_cnn"))
    wider = ComPose(dataclasses.replace(FRONT, score_hidden=16), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match=r"stage1_weights .*shape"):
        load_completion_weights(wider, path)
    with pytest.raises(ValueError, match="no file"):
        load_completion_weights(wider, str(tmp_path / "missing.npz"))
