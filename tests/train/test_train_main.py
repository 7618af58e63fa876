"""End to end: train_and_evaluate + load_model in-process, and bin/train stopped by SIGTERM and
re-run with the same command, which must land on the same parameters bit for bit."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from _config_flags import parse_config as parse
from flax import nnx

from compose_jax import train

ROOT = pathlib.Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")
STEPS = 8
# one device: the multi-device path is tested on the tiny model (test_step.py); here compile time
# is what counts. eval_every=0: one validation, at the end.
ARGS = [
    f"--config={ROOT / 'configs' / 'default.py'}:runlocal",
    f"--config.train.num_steps={STEPS}",
    "--config.num_devices=1",
    "--config.train.eval_every=0",
    "--config.train.checkpoint_every=2",
    "--config.train.log_every=1",
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("run"))
    config = parse(ARGS + ["--config.train.progress=False"])
    state = train.train_and_evaluate(config, workdir)
    return workdir, jax.device_get(state)


def test_run_writes_everything_and_loads(trained):
    workdir, state = trained
    assert int(state.step) == STEPS
    steps = [n for n in os.listdir(os.path.join(workdir, "checkpoints")) if n.isdigit()]
    assert sorted(steps) == ["6", "8"]
    saved = json.load(open(os.path.join(workdir, "config.json")))
    assert saved["train"]["num_steps"] == STEPS and saved["model"]["feature_dim"] == 32
    rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
    train_rows = [r for r in rows if r["split"] == "train" and "loss" in r]
    val = [r for r in rows if r["split"] == "val"]
    assert [r["step"] for r in val] == [STEPS]
    assert {"com", "score", "corr", "geo", "lr", "grad_norm", "skipped", "step_time_s"} <= set(
        train_rows[0]
    )
    assert {"rot_err_deg", "trans_err_cm", "acc_5deg_2cm", "cd_x1e3"} <= set(val[0])
    # per-category rows: counts add up to the examples, and their weighted mean is the mean
    counts = {k[2:]: v for k, v in val[0].items() if k.startswith("n/")}
    assert set(counts) == {"bottle", "bowl", "camera", "can", "laptop", "mug"}
    assert sum(counts.values()) == val[0]["examples"] > 0
    seen = {c: n for c, n in counts.items() if n}
    mean = sum(val[0][f"rot_err_deg/{c}"] * n for c, n in seen.items()) / sum(seen.values())
    np.testing.assert_allclose(mean, val[0]["rot_err_deg"], rtol=1e-5)
    assert all(val[0][f"rot_err_deg/{c}"] is None for c, n in counts.items() if not n)
    counts = [r["skipped_instances"] for r in train_rows]  # data-side skips, cumulative
    assert all(isinstance(c, int) and c >= 0 for c in counts) and counts == sorted(counts)
    assert all(np.isfinite(r["loss"]) for r in train_rows)
    assert os.path.getsize(os.path.join(workdir, "training_curves.png")) > 1000

    model, config = train.load_model(workdir)
    assert config.train.num_steps == STEPS
    _, params, _ = nnx.split(model, nnx.Param, ...)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(state.params)):
        np.testing.assert_array_equal(np.asarray(a), b)
    norms = [m for _, m in nnx.iter_graph(model) if isinstance(m, nnx.BatchNorm)]
    assert norms and all(m.use_running_average for m in norms), "load_model returns eval mode"
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train.load_model(workdir, step=5)


def test_load_model_skips_a_corrupt_newest_checkpoint(trained, tmp_path, caplog):
    import logging
    import shutil

    workdir, _ = trained
    copy = tmp_path / "copy"
    shutil.copytree(workdir, copy)
    chunk = max(
        (p for p in (copy / "checkpoints" / "8" / "state").rglob("*") if p.is_file()),
        key=lambda p: p.stat().st_size,
    )
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit in the largest data file
    chunk.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        model, _ = train.load_model(str(copy))
    assert "checkpoint step 8" in caplog.text and "restored step 6" in caplog.text
    with pytest.raises(train.CorruptCheckpointError, match="checkpoint step 8"):
        train.load_model(str(copy), step=8)
    assert sorted(os.listdir(copy / "checkpoints"))[:2] == ["6", "8"]  # readers move nothing


def test_bin_train_sigterm_then_same_command_resumes_exactly(trained, tmp_path):
    workdir, reference = trained
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        JAX_NUM_CPU_DEVICES=str(len(jax.devices())),
        JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
    )
    # one loader worker: its processes re-import bin/train (a wrapper without a main guard
    # re-ran the whole training in each of them), and the resumed parameters must still equal
    # the in-process, worker-free reference bit for bit
    cmd = [sys.executable, str(ROOT / "bin" / "train"), *ARGS, "--config.data.num_workers=1",
           f"--workdir={tmp_path}"]  # fmt: skip
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    metrics = tmp_path / "metrics.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:  # wait for the first logged step
        if metrics.exists() and '"loss"' in metrics.read_text():
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    out = proc.communicate(timeout=240)[0].decode()
    assert proc.returncode == 0, out[-3000:]
    assert "received SIGTERM" in out, out[-3000:]
    stopped = max(int(p) for p in os.listdir(tmp_path / "checkpoints") if p.isdigit())
    assert 0 < stopped < STEPS
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert f"resumed from step {stopped}" in rerun.stderr
    resumed, _ = train.load_model(str(tmp_path))
    _, params, rest = nnx.split(resumed, nnx.Param, ...)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(reference.params)):
        np.testing.assert_array_equal(np.asarray(a), b)
    for a, b in zip(jax.tree.leaves(rest), jax.tree.leaves(reference.rest)):
        np.testing.assert_array_equal(np.asarray(a), b)


def test_batch_not_divisible_by_devices_is_a_clear_error():
    config = parse(ARGS + ["--config.num_devices=2", "--config.data.batch_size=3"])
    with pytest.raises(ValueError, match="batch_size=3 is not divisible by the 2 devices"):
        train.build_trainer(config)
