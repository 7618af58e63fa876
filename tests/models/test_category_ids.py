"""Category ids: concrete ids are validated, traced out-of-range ids give NaN, never a wrong class."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from compose_jax import models


@pytest.mark.parametrize("bad", [6, 100, -1, -3])
def test_forward_rejects_out_of_range_concrete_ids(tiny_split, tiny_batch, bad):
    graphdef, params, rest = tiny_split
    batch = dict(tiny_batch, category=jnp.array([0, bad, 5, 1], jnp.int32))
    with pytest.raises(ValueError, match=rf"id {bad} is out of range.*0\.\.5"):
        models.forward(graphdef, params, rest, batch, train=False)


def test_model_call_rejects_float_and_bool_ids(tiny_cfg, tiny_batch):
    model = models.create_model(tiny_cfg, 0)
    for ids in (jnp.array([0.0, 1.0, 2.0, 5.0]), np.array([1.5, 0, 0, 0]), np.ones(4, bool)):
        with pytest.raises(ValueError, match="integer category ids in \\[0, 6\\)"):
            model(tiny_batch["points"], ids)
    with pytest.raises(ValueError, match="id 7 is out of range"):  # numpy ids are concrete too
        model(tiny_batch["points"], np.array([0, 7, 0, 0], np.int64))


def test_float_ids_are_rejected_under_jit_too(tiny_split, tiny_batch):
    graphdef, params, rest = tiny_split
    batch = dict(tiny_batch, category=jnp.zeros(4, jnp.float32))
    fn = jax.jit(lambda p, r, b: models.forward(graphdef, p, r, b, train=False))
    with pytest.raises(ValueError, match="dtype float32"):
        fn(params, rest, batch)


@pytest.mark.parametrize("head", ["regression", "bins"])
def test_nocs_head_gives_nan_for_traced_out_of_range_ids(tiny_cfg, head):
    cfg = dataclasses.replace(tiny_cfg, nocs_head=head)
    nocs = models.NocsHead(cfg, rngs=nnx.Rngs(0))
    feats = jax.random.normal(jax.random.key(1), (5, 7, cfg.feature_dim))
    call = jax.jit(lambda f, c: nocs(f, c))
    got = np.asarray(call(feats, jnp.array([-1, 6, 5, 0, 100], jnp.int32)))
    ref = np.asarray(call(feats, jnp.array([5, 5, 5, 0, 0], jnp.int32)))
    assert np.isnan(got[[0, 1, 4]]).all()  # -1 used to wrap to mug (5)
    np.testing.assert_array_equal(got[2:4], ref[2:4])
    assert np.isfinite(ref).all()


def test_traced_out_of_range_ids_give_nan_pose_only_for_their_example(
    eval_forward, tiny_split, tiny_batch
):
    _, params, rest = tiny_split
    good, _ = eval_forward(params, rest, dict(tiny_batch, category=jnp.array([5, 0, 5, 1])))
    bad, _ = eval_forward(params, rest, dict(tiny_batch, category=jnp.array([-1, 6, 5, 1])))
    for key in ("o_kpt", "rotation", "translation", "scale", "size"):
        got, want = np.asarray(getattr(bad, key)), np.asarray(getattr(good, key))
        assert np.isnan(got[:2]).all(), key
        np.testing.assert_allclose(got[2:], want[2:], rtol=1e-6, atol=1e-7, err_msg=key)
        assert np.isfinite(want).all(), key
