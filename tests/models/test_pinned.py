"""The network's function is pinned: outputs, losses and gradients on a fixed batch agree with
the implementation before the speed work (data/pinned_compose.npz, make_pinned_fixture.py) to
float32 tolerance, for every attention implementation."""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from compose_jax import models
from compose_jax.losses import compose_loss
from compose_jax.train.objective import loss_kwargs

FIXTURE = pathlib.Path(__file__).resolve().parent / "data" / "pinned_compose.npz"


def _load_into(tree, data, prefix):
    pure = nnx.to_pure_dict(tree)
    paths = jax.tree_util.tree_flatten_with_path(pure)[0]
    values = [jnp.asarray(data[prefix + jax.tree_util.keystr(p)]) for p, _ in paths]
    pure = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(pure), values)
    nnx.replace_by_pure_dict(tree, pure)
    return tree


def _close(name, got, want, rtol=2e-4, floor=1e-6):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, name
    scale = max(float(np.max(np.abs(want))) if want.size else 0.0, floor)
    err = float(np.max(np.abs(got - want))) if want.size else 0.0
    assert err <= rtol * scale, f"{name}: max |diff| {err:.3g} > {rtol} x max |ref| {scale:.3g}"


@pytest.mark.parametrize("impl", ["auto", "blockwise"])
def test_outputs_losses_and_gradients_match_the_pinned_implementation(impl):
    data = np.load(FIXTURE)
    # the fixture was made with the size read off the completion (the default until 2026-12-22)
    cfg = dataclasses.replace(models.tiny_config(), attention_impl=impl, size_from="completion")
    graphdef, params, rest = models.split_model(models.create_model(cfg, 1))
    params = _load_into(params, data, "params")
    rest = _load_into(rest, data, "rest")
    batch = {k[6:]: jnp.asarray(data[k]) for k in data.files if k.startswith("batch/")}
    kw = loss_kwargs(cfg)

    def loss(p):
        out, new_rest = models.forward(graphdef, p, rest, batch, train=True)
        total, terms = compose_loss(out, batch, **kw)
        return total.mean(), (out, terms, new_rest)

    (value, (out, terms, new_rest)), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    out_eval, _ = jax.jit(lambda p, r: models.forward(graphdef, p, r, batch, train=False))(
        params, rest
    )
    _close("loss", value, data["loss"])
    for k, v in terms.items():
        _close(f"terms/{k}", v, data[f"terms/{k}"])
    for mode, o in (("train", out), ("eval", out_eval)):
        for k, v in o._asdict().items():
            if k == "selected":  # integer indices: must be identical
                np.testing.assert_array_equal(v, data[f"{mode}/{k}"])
            else:
                _close(f"{mode}/{k}", v, data[f"{mode}/{k}"])
    flat_g = jax.tree_util.tree_flatten_with_path(nnx.to_pure_dict(grads))[0]
    # a leaf whose gradient is ~0 is compared at the scale of the whole gradient
    g_scale = max(float(np.max(np.abs(data[k]))) for k in data.files if k.startswith("grads"))
    for p, g in flat_g:
        name = "grads" + jax.tree_util.keystr(p)
        _close(name, g, data[name], rtol=1e-3, floor=1e-3 * g_scale)
    flat_r = jax.tree_util.tree_flatten_with_path(nnx.to_pure_dict(new_rest))[0]
    for p, r in flat_r:
        name = "new_rest" + jax.tree_util.keystr(p)
        _close(name, r, data[name])
