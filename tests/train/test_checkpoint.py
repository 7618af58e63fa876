"""Checkpointer: round trip onto shardings, retention, errors, and kill -9 mid-save."""

import os
import pathlib
import signal
import subprocess
import sys
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from _train_tiny import TinyNet, make_mesh
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec

from compose_jax._train_state import (
    create_train_state,
    make_optimizer,
    state_from_tree,
    state_to_tree,
)
from compose_jax.checkpoint import Checkpointer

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
        for step in ckpt.all_steps():  # every committed step restores whole and untorn
            tree, data, config = ckpt.restore(target, step=step)
            assert np.all(np.asarray(tree["a"]) == step) and np.all(np.asarray(tree["b"]) == step)
            assert data == {"index": step} and config == {"step": step}
        torn = [p for p in os.listdir(tmp_path) if "tmp" in p]  # the save the kill interrupted
        assert all(int(p.split(".")[0]) not in ckpt.all_steps() for p in torn)
        # a resumed run saves the next step again over the torn one
        ckpt.save(latest + 1, {"a": target["a"] + latest + 1, "b": target["b"]}, force=True)
        ckpt.wait()
        assert ckpt.latest_step() == latest + 1
