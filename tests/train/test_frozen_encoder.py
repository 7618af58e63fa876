"""Training the RGB-D network with the frozen DINOv2 (the tiny fixture model, C = 32, 2 layers):
no gradient and no optimiser state for it, checkpoints without it, re-loading and sha256 check on
restore, and the errors that replace a random init; which image branch each config variant uses."""

import json
import os
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import load_file, save_file
from test_configs import CONFIGS, parse

from compose_jax import models, ops, train
from compose_jax.checkpoint import Checkpointer, checkpoint_dir
from compose_jax.models import dinov2
from compose_jax.train.checks import _with_weights_identity
from compose_jax.train.state import state_to_tree

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")

PLAIN = CONFIGS.parent / "tests" / "models" / "fixtures" / "dinov2" / "plain"
ARGS = [
    f"--config={CONFIGS / 'default.py'}:rgbd,runlocal",
    "--config.model.image_encoder=dinov2",
    f"--config.model.dinov2_weights={PLAIN}",
    "--config.model.dinov2_variant=file",
    "--config.model.image_size=28",
    "--config.num_devices=1",
    "--config.data.batch_size=2",
]


def _batch(cfg, b=2, seed=0):
    k = jax.random.split(jax.random.key(seed), 6)
    rot = ops.random_rotation(k[0], (b,))
    t = jnp.array([[0.0, 0.0, 0.6]] * b)
    scale = jnp.full((b,), 0.2)
    obs = scale[:, None, None] * jax.random.uniform(k[1], (b, 256, 3), minval=-0.5, maxval=0.5)
    obs = jnp.einsum("bij,bnj->bni", rot, obs) + t[:, None]
    s = cfg.image_size
    return dict(
        points=obs[:, : cfg.num_points], category=jnp.arange(b, dtype=jnp.int32), rotation=rot,
        translation=t, scale=scale, size=jnp.full((b, 3), 0.2), model_obs=obs,
        rgb=jax.random.normal(k[2], (b, s, s, 3)),
        choose=jax.random.randint(k[3], (b, cfg.num_points), 0, s * s),
    )  # fmt: skip


def _forward(graphdef):
    @jax.jit
    def fn(params, frozen, rest, batch):
        model = nnx.merge(graphdef, params, frozen, rest, copy=True)
        model.eval()
        return models.apply(model, batch)

    return fn


def _size(tree):
    return sum(x.size for x in jax.tree.leaves(tree))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Two train steps of the tiny RGB-D network (the first at the warm-up's learning rate 0),
    saved as step 2 of a workdir."""
    workdir = str(tmp_path_factory.mktemp("rgbd"))
    config = parse(ARGS)
    train.check_run(config, workdir)
    config = _with_weights_identity(config)  # what train_and_evaluate records
    config_dict = json.loads(config.to_json())
    trainer = train.build_trainer(config)
    head0 = np.asarray(trainer.state.params["image_encoder"]["head"]["kernel"][...]).copy()
    sizes = {"params": _size(trainer.state.params), "opt": _size(trainer.state.opt_state)}
    batch = _batch(train.model_config(config))
    state, _ = trainer.train_step(trainer.state, batch)
    state, metrics = trainer.train_step(state, batch)
    with open(os.path.join(workdir, "config.json"), "w") as f:
        json.dump(config_dict, f)
    with Checkpointer(checkpoint_dir(workdir), save_every=1) as ckpt:
        assert ckpt.save(2, state_to_tree(state), config=config_dict, force=True)
    return dict(workdir=workdir, config=config, trainer=trainer, state=state, metrics=metrics,
                head0=head0, sizes=sizes, batch=batch)  # fmt: skip


def test_no_gradient_and_no_optimizer_state_for_the_encoder(run):
    trainer, state = run["trainer"], run["state"]
    n_dino = _size(nnx.state(dinov2.load_dinov2(PLAIN)))
    assert _size(trainer.frozen) == n_dino
    assert "backbone" not in state.params["image_encoder"]  # only the 1x1 conv is trained
    # Adam: mu and nu for the trainable params, a count; nothing for the 45k frozen weights
    assert 0 < run["sizes"]["opt"] - 2 * run["sizes"]["params"] <= 4  # + the step counts
    assert float(run["metrics"]["skipped"]) == 0.0 and np.isfinite(float(run["metrics"]["loss"]))
    head = np.asarray(state.params["image_encoder"]["head"]["kernel"][...])
    assert np.abs(head - run["head0"]).max() > 0  # the head learns
    loaded = nnx.state(models.freeze(dinov2.load_dinov2(PLAIN)))
    for a, b in zip(jax.tree.leaves(trainer.frozen), jax.tree.leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # the encoder does not


def test_checkpoint_omits_the_encoder_and_restore_reloads_it(run):
    workdir, config = run["workdir"], run["config"]
    saved = json.load(open(os.path.join(workdir, "config.json")))
    assert saved["model"]["dinov2_sha256"] == dinov2.weights_sha256(PLAIN)
    meta = (pathlib.Path(checkpoint_dir(workdir)) / "2" / "state" / "_METADATA").read_text()
    assert "head" in meta and "position_embeddings" not in meta and "cls_token" not in meta

    model, restored_config, step = train.restore_run(workdir)
    assert step == 2 and restored_config.model.dinov2_sha256 == saved["model"]["dinov2_sha256"]
    trainer, state = run["trainer"], run["state"]
    fn = _forward(trainer.graphdef)
    _, params, frozen, rest = nnx.split(model, nnx.Param, models.FrozenParam, ...)
    got = fn(params, frozen, rest, run["batch"])
    want = fn(state.params, trainer.frozen, state.rest, run["batch"])
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert config.model.dinov2_weights == str(PLAIN)


def test_other_weights_are_refused_naming_both_hashes(run, tmp_path):
    workdir = run["workdir"]
    other = tmp_path / "other"
    shutil.copytree(PLAIN, other)
    tensors = load_file(str(PLAIN / "model.safetensors"))
    tensors["layernorm.bias"] = tensors["layernorm.bias"] + 1.0
    save_file(tensors, str(other / "model.safetensors"))
    good, bad = dinov2.weights_sha256(PLAIN), dinov2.weights_sha256(other)
    with pytest.raises(ValueError, match=rf"(?s){other}.*sha256 {bad}.*sha256 {good}"):
        train.restore_run(workdir, dinov2_weights=str(other))
    config = parse(ARGS + [f"--config.model.dinov2_weights={other}"])
    with pytest.raises(train.ConfigError, match=rf"sha256 {good}.*sha256 {bad}"):
        train.check_run(config, workdir)


def test_missing_weights_is_a_config_error_saying_where_to_get_them(tmp_path):
    config = parse([f"--config={CONFIGS / 'real275.py'}:rgbd"])
    for check in (train.validate_config, lambda c: train.check_run(c, str(tmp_path / "w"))):
        with pytest.raises(train.ConfigError, match=r"dinov2_weights.*facebook/dinov2-small"):
            check(config)
    config.model.dinov2_weights = str(tmp_path / "absent")
    with pytest.raises(train.ConfigError, match="do not exist"):
        train.validate_config(config)
    config.model.dinov2_weights = str(PLAIN)  # the fixture is not vits14
    with pytest.raises(train.ConfigError, match="not dinov2_variant='vits14'"):
        train.validate_config(config)


@pytest.mark.parametrize(
    "name, variant, encoder",
    [
        ("default.py", "rgbd", "small_cnn"),  # procedural: no downloads, the small CNN
        ("default.py", "rgbd,runlocal", "small_cnn"),
        ("real275.py", "rgbd", "dinov2"),
        ("camera25.py", "rgbd", "dinov2"),
        ("housecat6d.py", "rgbd", "dinov2"),
        ("real275.py", "rgbd,runlocal", "dinov2"),
    ],
)
def test_rgbd_variant_picks_the_image_branch(name, variant, encoder):
    m = train.model_config(parse([f"--config={CONFIGS / name}:{variant}"]))
    assert m.use_rgb and m.image_encoder == encoder
    if encoder == "dinov2":  # crops of a multiple of the patch size; ViT-S/14 unless overridden
        size = 56 if "runlocal" in variant else 224
        assert (m.image_size, m.dinov2_variant) == (size, "vits14")
