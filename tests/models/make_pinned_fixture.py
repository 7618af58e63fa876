"""Writes tests/models/data/pinned_compose.npz: the tiny ComPose network's outputs, losses and
gradients on a fixed batch, computed by the implementation as it was before the speed work
(commit c29d07c: einsum attention, running-count ball query, unflattened MLPs).

test_pinned.py checks every later implementation against it, so an optimisation that changes
the network's function (not just its rounding) fails. Run once by hand:

    python tests/models/make_pinned_fixture.py
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from model_synthetic import make_batch  # noqa: E402

from compose_jax import models  # noqa: E402
from compose_jax.losses import compose_loss  # noqa: E402
from compose_jax.train.objective import loss_kwargs  # noqa: E402

OUT = HERE / "data" / "pinned_compose.npz"


def flat(prefix, tree):
    leaves = jax.tree_util.tree_flatten_with_path(nnx.to_pure_dict(tree))[0]
    return {prefix + jax.tree_util.keystr(p): np.asarray(v) for p, v in leaves}


def main():
    cfg = dataclasses.replace(models.tiny_config(), attention_impl="einsum", size_from="completion")
    graphdef, params, rest = models.split_model(models.create_model(cfg, 0))
    batch = {k: jnp.asarray(v) for k, v in make_batch(4, num_points=cfg.num_points).items()}
    kw = loss_kwargs(cfg)

    def loss(p):
        out, new_rest = models.forward(graphdef, p, rest, batch, train=True)
        total, terms = compose_loss(out, batch, **kw)
        return total.mean(), (out, terms, new_rest)

    (value, (out_train, terms, new_rest)), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(
        params
    )
    out_eval, _ = jax.jit(lambda p, r: models.forward(graphdef, p, r, batch, train=False))(
        params, rest
    )
    arrays = {}
    arrays.update(flat("params", params))
    arrays.update(flat("rest", rest))
    arrays.update(flat("grads", grads))
    arrays.update(flat("new_rest", new_rest))
    arrays.update({f"batch/{k}": np.asarray(v) for k, v in batch.items()})
    arrays.update({f"train/{k}": np.asarray(v) for k, v in out_train._asdict().items()})
    arrays.update({f"eval/{k}": np.asarray(v) for k, v in out_eval._asdict().items()})
    arrays.update({f"terms/{k}": np.asarray(v) for k, v in terms.items()})
    arrays["loss"] = np.asarray(value)
    OUT.parent.mkdir(exist_ok=True)
    np.savez_compressed(OUT, **arrays)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e6:.2f} MB, {len(arrays)} arrays)")


if __name__ == "__main__":
    main()
