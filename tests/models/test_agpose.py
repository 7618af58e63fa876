"""compose_jax's AG-Pose against the public PyTorch code (fixture from make_agpose_fixture.py).

The public model (``Leeiieeo/AG-Pose``, commit in fixtures/agpose/VERSIONS.txt) at its own widths
(D = 256, K = 96, 64 bins, 10 points per keypoint), N = 128 points, the tiny DINOv2 of
fixtures/dinov2/plain as its frozen encoder; parameters regenerated from their names
(agpose_fixture_weights.py, checked by their sums), BatchNorm statistics stored. Every compared
array must agree within 1e-4 of its largest magnitude, every loss term within 1e-4 relative.
"""

from __future__ import annotations

import json
import pathlib
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from compose_jax import models
from compose_jax.losses import agpose_loss
from compose_jax.losses.agpose import canonical_rotation, diversity_loss, inlier_mask
from compose_jax.models import AgPoseConfig, load_agpose
from compose_jax.models.agpose import Augmentation
from compose_jax.train.objective import agpose_loss_kwargs

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import agpose_fixture_weights as fw  # noqa: E402

FIX = HERE / "fixtures" / "agpose"
RTOL = 1e-4
COMPARED = (
    "rotation",
    "translation",
    "size",
    "keypoints",
    "keypoint_nocs",
    "heat_map",
    "reconstruction",
    "recon_delta",
)


# The training-mode NOCS (BatchNorm on batch statistics, then the 64-bin soft-argmax) is
# ill-conditioned in float32 at these random weights: against the same JAX network run in
# float64, JAX float32 is off by 4.3e-4 of the largest value and the public PyTorch float32 by
# 4.9e-4 (measured once, docs/agpose.md). The two float32 results agree to 3.6e-4, i.e. as well
# as either agrees with the exact value, so that one array gets 1e-3; everything else 1e-4.
TRAIN_NOCS_RTOL = 1e-3


def close(name, got, want, rtol=RTOL):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, (name, got.shape, want.shape)
    err = np.max(np.abs(got - want))
    assert err <= rtol * max(np.max(np.abs(want)), 1e-12), f"{name}: max error {err:.3g}"


@pytest.fixture(scope="module")
def fixture():
    meta = json.loads((FIX / "params.json").read_text())
    shapes = {k: tuple(v) for k, v in meta["shapes"].items()}
    params = fw.generate_all(shapes)
    # to a tolerance, not by SHA-256: libm's log under the normals may differ in a last bit on
    # another CPU, which changes no output beyond RTOL but would break a digest
    bad = fw.moments_close(fw.moments(params), meta["generated_moments"])
    assert not bad, f"regenerated parameters differ from the fixture's: {bad[:5]}"
    state = {**params, **dict(np.load(FIX / "buffers.npz"))}
    inputs = dict(np.load(FIX / "inputs.npz"))
    outputs = dict(np.load(FIX / "outputs.npz"))
    config = AgPoseConfig(
        use_rgb=True,
        num_points=inputs["points"].shape[1],
        sa_centers=tuple(meta["centers"]),
        image_size=meta["image_size"],
        dinov2_weights=str(HERE.parents[1] / meta["dinov2"]),
        dinov2_variant="file",
    )
    return load_agpose(state, config=config), state, inputs, outputs


def batch_of(inputs):
    keys = ("points", "category", "rgb", "choose", "rotation", "translation", "size")
    return {k: jnp.asarray(inputs[k]) for k in (*keys, "model_points")}


def test_eval_forward_equals_public(fixture):
    model, _, inputs, outputs = fixture
    graphdef, params, rest = models.split_model(model)
    out, _ = jax.jit(lambda p, r, b: models.forward(graphdef, p, r, b, train=False))(
        params, rest, batch_of(inputs)
    )
    for name in COMPARED:
        close(f"eval {name}", getattr(out, name), outputs[f"eval_{name}"])
    chex.assert_trees_all_close(out.scale, np.linalg.norm(outputs["eval_size"], axis=-1), rtol=1e-5)


def test_training_forward_and_losses_equal_public(fixture):
    model, _, inputs, outputs = fixture
    aug = Augmentation(*(jnp.asarray(inputs[f"aug_{k}"]) for k in ("rotation", "shift", "scale")))
    batch = batch_of(inputs)
    graphdef, params, rest = models.split_model(model)

    def run(p, r, b):
        net = nnx.merge(graphdef, p, r, copy=True)
        net.train()
        out = net(b["points"], b["category"], rgb=b["rgb"], choose=b["choose"], augmentation=aug)
        return out, agpose_loss(out, b, **agpose_loss_kwargs())

    out, (total, terms) = jax.jit(run)(params, rest, batch)
    for name in COMPARED:
        rtol = TRAIN_NOCS_RTOL if name == "keypoint_nocs" else RTOL
        close(f"train {name}", getattr(out, name), outputs[f"train_{name}"], rtol)
    for name, value in terms.items():
        close(f"loss {name}", jnp.mean(value), outputs[f"loss_{name}"])
    close("loss all", jnp.mean(total), outputs["loss_all"])
    # the loss built the public loader's inlier mask from model_points (not given pc_mask)
    rot = canonical_rotation(batch["rotation"], batch["category"])
    mask = inlier_mask(
        batch["points"], batch["model_points"], rot, batch["translation"], batch["size"]
    )
    np.testing.assert_array_equal(np.asarray(mask), inputs["pc_mask"])
    assert not inputs["pc_mask"].all()  # the outliers are masked out


def test_loader_names_bad_keys(fixture):
    model, state, _, _ = fixture
    config = model.config
    bad = dict(state)
    bad.pop("IAKD.kpt_query")
    bad["estimator.extra.weight"] = np.zeros((2, 2), np.float32)
    bad["GAFA.GAFA_blocks.0.out_mlp.0.weight"] = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError) as err:
        load_agpose(bad, config=config)
    msg = str(err.value)
    for name in ("IAKD.kpt_query", "estimator.extra.weight", "GAFA.GAFA_blocks.0.out_mlp.0.weight"):
        assert name in msg


def test_diversity_gradient_is_finite_with_coincident_keypoints():
    kpt = jnp.asarray(np.random.default_rng(0).normal(0, 0.01, (2, 6, 3)), jnp.float32)
    kpt = kpt.at[:, 1].set(kpt[:, 0])  # a pair at distance 0, as PyTorch's norm sees it
    grad = jax.grad(lambda k: jnp.sum(diversity_loss(k, threshold=0.01)))(kpt)
    assert np.all(np.isfinite(np.asarray(grad)))
    naive = jax.grad(lambda k: jnp.sum(jnp.linalg.norm(k[:, :, None] - k[:, None], axis=-1)))(kpt)
    assert not np.all(np.isfinite(np.asarray(naive)))  # the trap the safe norm avoids
