"""Checkpointer: round trip onto shardings, retention, errors, and kill -9 mid-save."""

import logging
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest
from _train_tiny import TinyNet, make_mesh
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec

from compose_jax.checkpoint import Checkpointer, CorruptCheckpointError
from compose_jax.train.optim import make_optimizer
from compose_jax.train.state import create_train_state, state_from_tree, state_to_tree

HERE = pathlib.Path(__file__).resolve().parent


def test_round_trip_keeps_types_shardings_and_items(tmp_path):
    mesh = make_mesh(2)
    repl = NamedSharding(mesh, PartitionSpec())
    tx = make_optimizer(optax.constant_schedule(1e-3))
    _, state = create_train_state(TinyNet(rngs=nnx.Rngs(0)), tx)
    state = jax.device_put(state, repl)
    with Checkpointer(str(tmp_path), save_every=5, keep=2) as ckpt:
        assert not ckpt.save(3, state_to_tree(state))  # not a multiple of save_every
        assert ckpt.save(5, state_to_tree(state), data_state={"index": 5}, config={"d": 128})
        assert ckpt.save(7, state_to_tree(state), force=True)
        ckpt.wait()
        assert ckpt.all_steps() == [5, 7] and ckpt.latest_step() == 7
        _, fresh = create_train_state(TinyNet(rngs=nnx.Rngs(1)), tx)
        tree, data, config = ckpt.restore(state_to_tree(jax.device_put(fresh, repl)), step=5)
        assert ckpt.read_config(5) == {"d": 128}
    restored = state_from_tree(tree)
    assert data == {"index": 5} and config == {"d": 128}
    chex.assert_trees_all_equal(jax.device_get(restored), jax.device_get(state))
    assert type(restored.params) is type(state.params)
    assert type(restored.opt_state[0][0]).__name__ == "ScaleByAdamState"
    leaf = jax.tree.leaves(restored.params)[0]
    assert leaf.sharding.is_equivalent_to(repl, leaf.ndim)


def test_missing_checkpoint_and_bad_arguments(tmp_path):
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        assert ckpt.latest_step() is None
        with pytest.raises(FileNotFoundError, match="no checkpoint"):
            ckpt.restore({"a": jnp.zeros(2)})
    with pytest.raises(ValueError, match="save_every"):
        Checkpointer(str(tmp_path), save_every=0)
    with pytest.raises(ValueError, match="keep"):
        Checkpointer(str(tmp_path), save_every=1, keep=0)


def test_kill_9_mid_save_leaves_a_restorable_checkpoint(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(HERE.parents[1]))
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "_ckpt_writer.py"), str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
    )
    try:
        deadline = time.time() + 120
        for line in proc.stdout:
            if line.strip() == "saving 6" or time.time() > deadline:
                break
        time.sleep(0.05)  # saves run back to back: this lands inside one (asynchronous) save
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    with Checkpointer(str(tmp_path), save_every=1, keep=3) as ckpt:
        latest = ckpt.latest_step()
        assert latest is not None and latest >= 4, ckpt.all_steps()
        target = {
            "a": jnp.zeros((1024, 1024), jnp.float32),
            "b": jnp.zeros((3000, 1024), jnp.int32),
        }
        # the newest committed step restores whole and untorn
        tree, data, config = ckpt.restore(target, step=latest)
        assert np.all(np.asarray(tree["a"]) == latest) and np.all(np.asarray(tree["b"]) == latest)
        assert data == {"index": latest} and config == {"step": latest}
        for step in ckpt.all_steps()[:-1]:
            # an older step restores whole too, unless the kill landed while Orbax was deleting it
            # (keep=3: its folder is removed file by file, not atomically); then it is reported
            # as corrupt, never restored torn
            try:
                tree, data, config = ckpt.restore(target, step=step)
            except CorruptCheckpointError as err:
                assert f"checkpoint step {step}" in str(err)
                continue
            assert np.all(np.asarray(tree["a"]) == step) and np.all(np.asarray(tree["b"]) == step)
            assert data == {"index": step} and config == {"step": step}
        torn = [p for p in os.listdir(tmp_path) if "tmp" in p]  # the save the kill interrupted
        assert all(int(p.split(".")[0]) not in ckpt.all_steps() for p in torn)
        # a resumed run saves the next step again over the torn one
        ckpt.save(latest + 1, {"a": target["a"] + latest + 1, "b": target["b"]}, force=True)
        ckpt.wait()
        assert ckpt.latest_step() == latest + 1


# --- corrupt checkpoints: detection by checksums, fallback, old checkpoints (issue 12, item 3) --


def _state(step):
    w = np.random.default_rng(step).normal(size=(256, 256)).astype(np.float32)  # a real data file
    return {"w": jnp.asarray(w), "b": jnp.full((8,), step, jnp.float32), "n": jnp.int32(step)}


def _largest_file(folder):
    files = [p for p in pathlib.Path(folder).rglob("*") if p.is_file()]
    return max(files, key=lambda p: p.stat().st_size)


def _flip_bit(path, where=0.5):
    data = bytearray(path.read_bytes())
    data[int(len(data) * where)] ^= 0x10
    path.write_bytes(bytes(data))


def _truncate(path):
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)


def _rm(path):
    shutil.rmtree(path) if path.is_dir() else path.unlink()


CORRUPTIONS = {
    "truncated_chunk": lambda s: _truncate(_largest_file(s / "state")),
    "deleted_chunk": lambda s: _rm(_largest_file(s / "state")),
    "bit_flip_in_chunk": lambda s: _flip_bit(_largest_file(s / "state")),
    "bit_flip_near_start": lambda s: _flip_bit(_largest_file(s / "state"), 0.1),
    "bit_flip_near_end": lambda s: _flip_bit(_largest_file(s / "state"), 0.9),
    "missing_state": lambda s: _rm(s / "state"),
    "missing_data_item": lambda s: _rm(s / "data"),
    "missing_manifest": lambda s: [_rm(p) for p in s.rglob("manifest.ocdbt")],
    "missing_checkpoint_metadata": lambda s: _rm(s / "_CHECKPOINT_METADATA"),
    "edited_data_item": lambda s: [
        p.write_text(p.read_text().replace("4", "5")) for p in (s / "data").glob("*") if p.is_file()
    ],
}


# a failed TensorStore read can leave a callback for Orbax's closed event loop: harmless noise
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_corrupt_newest_step_falls_back_to_the_newest_good_one(tmp_path, kind, caplog):
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        for step in (2, 4):
            ckpt.save(step, _state(step), data_state={"index": step}, config={"c": 1})
    CORRUPTIONS[kind](tmp_path / "4")
    target = _state(0)
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        with caplog.at_level(logging.WARNING, logger="compose_jax.checkpoint"):
            tree, data, config = ckpt.restore(target)
        assert ckpt.restored_step == 2 and data == {"index": 2} and config == {"c": 1}
        chex.assert_trees_all_equal(jax.device_get(tree), jax.device_get(_state(2)))
        assert "checkpoint step 4" in caplog.text and "restored step 2" in caplog.text
        with pytest.raises(CorruptCheckpointError, match="checkpoint step 4"):
            ckpt.restore(target, step=4)  # an explicit step never falls back
        assert ckpt.all_steps() == [2, 4]  # readers leave the folder alone


def test_every_step_corrupt_is_one_clear_error(tmp_path):
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        ckpt.save(2, _state(2))
    shutil.rmtree(tmp_path / "2" / "state")
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        with pytest.raises(CorruptCheckpointError, match="no restorable checkpoint.*step 2"):
            ckpt.restore(_state(0))


def test_set_aside_bad_renames_the_corrupt_step_so_its_number_is_saved_again(tmp_path):
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        for step in (2, 4):
            ckpt.save(step, _state(step))
    _flip_bit(_largest_file(tmp_path / "4" / "state"))
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        ckpt.restore(_state(0), set_aside_bad=True)
        assert ckpt.restored_step == 2 and ckpt.all_steps() == [2]
        assert (tmp_path / "4.corrupt").is_dir()
        assert ckpt.save(4, _state(4))
        ckpt.wait()
        tree, _, _ = ckpt.restore(_state(0))
        assert ckpt.restored_step == 4
    chex.assert_trees_all_equal(jax.device_get(tree), jax.device_get(_state(4)))


def test_checkpoints_written_without_checksums_still_restore(tmp_path):
    # what the Checkpointer wrote before checksums existed: the same three items, no metadata
    manager = ocp.CheckpointManager(
        str(tmp_path),
        options=ocp.CheckpointManagerOptions(create=True, max_to_keep=5),
        item_names=("state", "data", "config"),
    )
    manager.save(
        2,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave(_state(2)),
            data=ocp.args.JsonSave({"index": 2}),
            config=ocp.args.JsonSave({"c": 1}),
        ),
    )
    manager.wait_until_finished()
    manager.close()
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        tree, data, config = ckpt.restore(_state(0))
        assert ckpt.read_config() == {"c": 1} and data == {"index": 2}
        chex.assert_trees_all_equal(jax.device_get(tree), jax.device_get(_state(2)))
        ckpt.save(4, _state(4), force=True)  # a resumed run adds checksummed steps
        ckpt.wait()
    shutil.rmtree(tmp_path / "4" / "state")
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        ckpt.restore(_state(0))  # falls back onto the old, unverified step
        assert ckpt.restored_step == 2


def test_read_config_falls_back_past_a_corrupt_config_item(tmp_path):
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        ckpt.save(2, _state(2), config={"c": 2})
        ckpt.save(4, _state(4), config={"c": 4})
    for p in (tmp_path / "4" / "config").glob("*"):
        if p.is_file() and "commit" not in p.name:
            p.write_text(p.read_text().replace("4", "7"))
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        assert ckpt.read_config() == {"c": 2}
        with pytest.raises(CorruptCheckpointError, match="config"):
            ckpt.read_config(4)


def test_reading_a_step_logs_no_orbax_item_warnings(tmp_path, caplog):
    # Orbax warned 'Item "state" was found in the checkpoint, but could not be restored' once per
    # item on every metadata read when the manager knew only the item names
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        ckpt.save(1, _state(1), data_state={"index": 1}, config={"c": 1})
    with caplog.at_level(logging.WARNING):
        with Checkpointer(str(tmp_path), save_every=1) as ckpt:
            assert ckpt.read_config() == {"c": 1}
            _, data, _ = ckpt.restore(_state(0))
    assert data == {"index": 1}
    assert "could not be restored" not in caplog.text, caplog.text
