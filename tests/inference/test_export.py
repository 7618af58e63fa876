"""Exported weights (bin/export, `load_pretrained`, `Predictor.from_pretrained`, --model) on a
tiny depth-only checkpoint: bitwise the checkpoint's outputs, no optimiser state, one-line errors
for a config.json that does not fit its file and for a damaged file, and the CLI round trip.

The checkpoint is written the way training writes it (`Checkpointer.save` of the train state and
its config) from the runlocal network with perturbed parameters and BatchNorm statistics, so no
statistic is at its initial value; compiling a real train step would cost ~100 s on 2 cores.
"""

import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import load_file, save_file

from compose_jax import models, train
from compose_jax.checkpoint import Checkpointer, checkpoint_dir
from compose_jax.data import CATEGORIES
from compose_jax.inference import Predictor, open_model, open_run
from compose_jax.inference.export import export_model, flat_weights
from compose_jax.inference.predict import sample_cloud
from compose_jax.inference.pretrained import load_pretrained
from compose_jax.train.state import state_to_tree

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# the subprocesses share the tests' compilation cache, small eager kernels included
ENV = dict(os.environ, JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
           JAX_PLATFORMS="cpu", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
           JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")  # fmt: skip
STEP = 7


def _perturbed(state, seed):
    """Parameters + noise, BatchNorm means shifted and variances rescaled (all non-trivial);
    numpy noise, so no per-shape kernel is compiled."""
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(state)
    out = []
    for path, x in leaves:
        noise = rng.normal(size=x.shape).astype(np.float32)
        is_var = any(getattr(p, "key", None) == "var" for p in path)
        out.append(np.asarray(x) * np.exp(0.3 * noise) if is_var else np.asarray(x) + 0.05 * noise)
    return jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(x) for x in out])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    import importlib.util

    spec = importlib.util.spec_from_file_location("cfg", os.path.join(ROOT, "configs/default.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config("runlocal")
    config.num_devices = 1
    wd = str(tmp_path_factory.mktemp("run"))
    tx, _ = train.make_optimizer_from_config(config)
    model = models.create_model(train.model_config(config), nnx.Rngs(config.seed))
    _, state = train.create_train_state(model, tx)
    state = state.replace(params=_perturbed(state.params, 1), rest=_perturbed(state.rest, 2))
    with Checkpointer(checkpoint_dir(wd), save_every=1) as ckpt:
        ckpt.save(STEP, state_to_tree(state), data_state={"index": STEP},
                  config=json.loads(config.to_json()), force=True)  # fmt: skip
    return wd


@pytest.fixture(scope="module")
def ckpt(workdir):
    return open_run(workdir)


@pytest.fixture(scope="module")
def exported(ckpt, tmp_path_factory):
    """The checkpoint exported in float32 (`export_run` = `open_run` + `export_model`; the CLI
    test runs the former)."""
    out = str(tmp_path_factory.mktemp("export") / "tiny")
    return out, export_model(ckpt, out)


_rng = np.random.default_rng(0)
CLOUD = _rng.normal(size=(400, 3)) * [0.04, 0.05, 0.03] + [0.05, -0.02, 0.9]
# a fixed batch of two; row 0 is CLOUD sampled as bin/predict samples it (seed 0, 128 points)
INPUTS = [
    {"points": sample_cloud(CLOUD, 128, seed=0), "category": np.int32(CATEGORIES.index("mug"))},
    {"points": sample_cloud(CLOUD[::-1] * 1.2, 128, seed=1), "category": np.int32(0)},
]


@pytest.fixture(scope="module")
def reference(ckpt):
    """The checkpoint's outputs on INPUTS (`Predictor`: `models.forward` jitted, batch 2)."""
    return Predictor(ckpt.model, use_rgb=False, batch_size=2)(INPUTS)


def _rewrite(folder, tensors):
    """Replace model.safetensors and record its sha256 (so only the network check can fail)."""
    path = os.path.join(folder, "model.safetensors")
    save_file(tensors, path)
    cfg_path = os.path.join(folder, "config.json")
    cfg = json.load(open(cfg_path))
    from hashlib import sha256

    cfg["weights"]["sha256"] = sha256(open(path, "rb").read()).hexdigest()
    json.dump(cfg, open(cfg_path, "w"))


def test_export_holds_parameters_and_statistics_only(ckpt, exported):
    folder, config = exported
    tensors = load_file(os.path.join(folder, "model.safetensors"))
    want = flat_weights(ckpt.model)
    assert sorted(tensors) == sorted(want) and any(k.endswith(".var") for k in tensors)
    for key, value in want.items():
        np.testing.assert_array_equal(tensors[key], value, err_msg=key)
    params, rest = models.split_model(ckpt.model)[1:]
    num_values = models.count_params(params) + models.count_params(rest)
    assert config["weights"]["values"] == num_values
    # no Adam moments: the file is the values' bytes plus a header, a third of the train state
    size = os.path.getsize(os.path.join(folder, "model.safetensors"))
    assert 4 * num_values < size < 4 * num_values + 64_000
    tx, _ = train.make_optimizer_from_config(ckpt.config)
    assert models.count_params(tx.init(params)) >= 2 * models.count_params(params)
    assert config["source"]["step"] == STEP and config["evaluation"]["categories"] == list(
        CATEGORIES
    )
    assert config["model"]["feature_dim"] == 32 and config["data"]["dataset"] == "procedural"


def test_load_gives_bitwise_the_checkpoint_outputs(ckpt, exported, reference):
    folder, _ = exported
    run = open_model(model_dir=folder)
    assert run.step == STEP and run.workdir == os.path.abspath(folder)
    assert models.split_model(run.model)[0] == models.split_model(ckpt.model)[0]
    out = Predictor.from_pretrained(folder, batch_size=2)(INPUTS)
    assert sorted(out) == sorted(reference)
    for name, want in reference.items():
        assert np.isfinite(want).all() and want.tobytes() == out[name].tobytes(), name
    assert np.abs(reference["translation"][0] - reference["translation"][1]).max() > 1e-3


def test_config_that_does_not_fit_the_file_is_one_line(exported, tmp_path):
    folder, _ = exported
    cases = {}
    for name in ("feature_dim", "missing", "shape", "num_keypoints"):
        cases[name] = str(tmp_path / name)
        shutil.copytree(folder, cases[name])
    cfg_path = os.path.join(cases["feature_dim"], "config.json")
    cfg = json.load(open(cfg_path))
    cfg["model"]["feature_dim"] = 48
    json.dump(cfg, open(cfg_path, "w"))
    cfg_path = os.path.join(cases["num_keypoints"], "config.json")  # changes no shape
    cfg = json.load(open(cfg_path))
    cfg["model"]["num_keypoints"] = 16
    json.dump(cfg, open(cfg_path, "w"))
    tensors = load_file(os.path.join(folder, "model.safetensors"))
    key = "backbone.fp.0.mlp.linears.0.kernel"
    _rewrite(cases["missing"], {k: v for k, v in tensors.items() if k != key})
    _rewrite(cases["shape"], dict(tensors, **{key: tensors[key][:-1]}))
    shape = tensors[key].shape
    expected = {
        "feature_dim": r"has shape \((\d+, )*32(, \d+)*\) in model.safetensors but "
        r"\((\d+, )*48(, \d+)*\) in the network of config.json \(and \d+ more mismatches\)$",
        "missing": rf"model.safetensors lacks {key}, shape \({shape[0]}, {shape[1]}\) in the net",
        "shape": rf"{key} has shape \({shape[0] - 1}, {shape[1]}\) in model.safetensors but "
        rf"\({shape[0]}, {shape[1]}\) in the network of config.json$",
        "num_keypoints": r"config.json has model.num_keypoints=16, but the weights were exported "
        r"with 32$",
    }
    for name, pattern in expected.items():
        with pytest.raises(ValueError, match=pattern) as err:
            load_pretrained(cases[name])
        assert "\n" not in str(err.value) and cases[name] in str(err.value)


def test_the_size_rule_of_an_export_can_be_changed_in_its_config(exported, reference, tmp_path):
    # the size is read off the outputs after the fit (no loss sees it), so config.json may pick
    # another rule for the same weights; every other output stays bitwise, a bad rule is refused
    folder, _ = exported
    copy = str(tmp_path / "rule")
    shutil.copytree(folder, copy)
    cfg_path = os.path.join(copy, "config.json")
    cfg = json.load(open(cfg_path))
    before = cfg["model"]["size_from"]
    cfg["model"]["size_from"] = "completion" if before != "completion" else "nocs"
    json.dump(cfg, open(cfg_path, "w"))
    out = Predictor.from_pretrained(copy, batch_size=2)(INPUTS)
    for name, want in reference.items():
        if name == "size":
            assert not np.allclose(out[name], want, rtol=1e-3)
        else:
            assert want.tobytes() == out[name].tobytes(), name
    cfg["model"]["size_from"] = "box"
    json.dump(cfg, open(cfg_path, "w"))
    with pytest.raises(ValueError, match="size_from"):
        load_pretrained(copy)


def test_damaged_file_and_missing_dinov2_are_refused(exported, tmp_path):
    folder = str(tmp_path / "damaged")
    shutil.copytree(exported[0], folder)
    path = os.path.join(folder, "model.safetensors")
    blob = bytearray(open(path, "rb").read())
    blob[len(blob) // 2] ^= 1  # one bit of one float
    open(path, "wb").write(bytes(blob))
    with pytest.raises(ValueError, match=r"model.safetensors has sha256 \w{64}, but config.json"):
        load_pretrained(folder)
    shutil.copy(os.path.join(exported[0], "model.safetensors"), path)
    cfg_path = os.path.join(folder, "config.json")
    cfg = json.load(open(cfg_path))
    cfg["model"].update(use_rgb=True, image_encoder="dinov2", dinov2_sha256="ab" * 32)
    json.dump(cfg, open(cfg_path, "w"))
    with pytest.raises(ValueError, match="frozen DINOv2 .* pass dinov2_weights=PATH"):
        load_pretrained(folder)
    plain = os.path.join(ROOT, "tests/models/fixtures/dinov2/plain")
    with pytest.raises(ValueError, match=f"has sha256 \\w+, but the network was trained with "
                                         f"sha256 {'ab' * 32}"):  # fmt: skip
        load_pretrained(folder, dinov2_weights=plain)
    with pytest.raises(ValueError, match="exactly one of"):
        open_model(exported[0], model_dir=exported[0])
    with pytest.raises(FileNotFoundError, match="holds no config.json"):
        load_pretrained(str(tmp_path))


def test_bfloat16_export_is_half_the_size_and_loads_as_float32(ckpt, exported, reference):
    folder = exported[0] + "_bf16"
    config = export_model(ckpt, folder, dtype="bfloat16")
    assert config["weights"]["dtype"] == "bfloat16"
    assert config["weights"]["bytes"] < 0.55 * exported[1]["weights"]["bytes"]
    model, _, _ = load_pretrained(folder)
    assert {x.dtype for x in jax.tree.leaves(nnx.state(model))} == {np.dtype(np.float32)}
    loaded = flat_weights(model)
    for key, value in flat_weights(ckpt.model).items():  # float32(bfloat16(w)), every tensor
        want = value.astype(jax.numpy.bfloat16).astype(np.float32)
        assert loaded[key].tobytes() == want.tobytes(), key
    out = Predictor(model, use_rgb=False, batch_size=2)(INPUTS)
    # lossy: on this perturbed, untrained network the translation moves by ~4 cm (reported in
    # docs/pretrained.md); a trained network's effect is measured with bin/evaluate --model
    diff = float(np.max(np.abs(out["translation"] - reference["translation"])))
    assert np.isfinite(out["translation"]).all() and diff > 0, diff


def _run(*args):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=600,
                          env=ENV, cwd=ROOT, check=False)  # fmt: skip


def test_cli_export_then_predict_model(workdir, reference, tmp_path):
    out = str(tmp_path / "cli_export")
    proc = _run("bin/export", "--workdir", workdir, "--out", out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"step {STEP}" in proc.stdout and "sha256" in proc.stdout
    cloud = str(tmp_path / "mug.npy")
    np.save(cloud, CLOUD)
    proc = _run("bin/predict", "--model", out, "--category", "mug", "--points", cloud)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout)
    assert res["num_points"] == 128 and res["category"] == "mug"  # the sampled cloud
    # batch 1 there, batch 2 here: the same network, compiled for another shape
    np.testing.assert_allclose(res["translation"], reference["translation"][0], atol=1e-5)
    np.testing.assert_allclose(res["size"], reference["size"][0], rtol=1e-4)
    proc = _run("bin/predict", "--model", out, "--workdir", workdir, "--category", "mug",
                "--points", cloud)  # fmt: skip
    assert proc.returncode != 0 and "exactly one of --workdir DIR or --model DIR" in proc.stderr


def test_evaluate_model_writes_where_it_can(exported, tmp_path, monkeypatch):
    from compose_jax.evaluators import read_result_pickle
    from compose_jax.inference.evaluate import evaluate_checkpoint

    monkeypatch.chdir(tmp_path)  # --model's default output folder is runs/eval_NAME here
    summary = evaluate_checkpoint(model_dir=exported[0], num_frames=1, occlusion=0.0,
                                  batch_size=2, num_examples=0, progress=False)  # fmt: skip
    assert summary["out_dir"] == os.path.join("runs", "eval_tiny") and summary["step"] == STEP
    assert summary["model"] == os.path.abspath(exported[0])
    (res,) = read_result_pickle(tmp_path / "runs/eval_tiny/results_plain/results_test_0000.pkl")
    assert len(res["pred_RTs"]) > 0 and np.isfinite(res["pred_RTs"]).all()
    assert sorted(os.listdir(exported[0])) == ["config.json", "model.safetensors"]  # untouched


def test_sharded_export_loads_bitwise_and_checks_each_file(ckpt, reference, tmp_path):
    folder = str(tmp_path / "sharded")
    config = export_model(ckpt, folder, max_file_mb=0.2)  # 0.56 MB of tensors
    names = [f["file"] for f in config["weights"]["files"]]
    assert len(names) == 3 and names[0] == "model-00001-of-00003.safetensors"
    assert sorted(os.listdir(folder)) == sorted(["config.json", *names])
    keys = [set(load_file(os.path.join(folder, n))) for n in names]
    assert set().union(*keys) == set(flat_weights(ckpt.model)) and sum(map(len, keys)) == 358
    assert all(os.path.getsize(os.path.join(folder, n)) < 0.2e6 + 40_000 for n in names)
    out = Predictor.from_pretrained(folder, batch_size=2)(INPUTS)
    assert all(out[k].tobytes() == v.tobytes() for k, v in reference.items())
    path = os.path.join(folder, names[1])
    blob = bytearray(open(path, "rb").read())
    blob[-5] ^= 1
    open(path, "wb").write(bytes(blob))
    with pytest.raises(ValueError, match=rf"{names[1]} has sha256 \w+, but config.json"):
        load_pretrained(folder)
    os.remove(path)
    with pytest.raises(FileNotFoundError, match=f"holds no {names[1]}"):
        load_pretrained(folder)
    export_model(ckpt, folder)  # one file again: the shards of the earlier export are removed
    assert sorted(os.listdir(folder)) == ["config.json", "model.safetensors"]
