"""A tiny NNX model, loss and synthetic data iterator for testing the training machinery.

Only the tests use these; the real model, losses and data come from compose_jax.models /
compose_jax.losses / compose_jax.data.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec

IN, HIDDEN = 4, 8


class TinyNet(nnx.Module):
    """x (B, IN) -> (B,): Linear -> BatchNorm -> relu -> Linear."""

    def __init__(self, *, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(IN, HIDDEN, use_bias=False, rngs=rngs)  # a bias before BN gets only
        # rounding-noise gradients, which Adam amplifies into device-count-dependent steps
        self.bn = nnx.BatchNorm(HIDDEN, rngs=rngs)
        self.fc2 = nnx.Linear(HIDDEN, 1, rngs=rngs)

    def __call__(self, x):
        return self.fc2(jax.nn.relu(self.bn(self.fc1(x))))[:, 0]


def tiny_loss(model, batch, key):
    """Per-example squared error plus a key-dependent term (so the per-step key matters)."""
    pred = model(batch["x"])
    mse = (pred - batch["y"]) ** 2
    noise = 1e-3 * jax.random.normal(key, pred.shape) * pred
    return mse + noise, {"mse": mse, "abs": jnp.abs(pred - batch["y"])}


def tiny_eval(model, batch):
    pred = model(batch["x"])
    return {"loss": (pred - batch["y"]) ** 2}


class SyntheticIterator:
    """Deterministic batches: batch i depends only on (seed, i); position saved as {"index": i}."""

    def __init__(self, batch_size: int, *, seed: int = 0, nan_at: tuple[int, ...] = ()):
        self.batch_size, self.seed, self.index, self.nan_at = batch_size, seed, 0, set(nan_at)
        self.w = np.random.default_rng(123).normal(size=IN).astype(np.float32)

    def __iter__(self):
        return self

    def __next__(self):
        rng = np.random.default_rng([self.seed, self.index])
        x = rng.normal(size=(self.batch_size, IN)).astype(np.float32)
        y = np.tanh(x @ self.w).astype(np.float32)
        if self.index in self.nan_at:
            x[0, 0] = np.nan
        self.index += 1
        return {"x": x, "y": y}

    def get_state(self):
        return {"index": self.index}

    def set_state(self, state):
        self.index = int(state["index"])


def make_mesh(n: int):
    devices = np.array(jax.devices()[:n])
    return jax.sharding.Mesh(devices, ("data",), axis_types=(jax.sharding.AxisType.Auto,))


def placer(mesh):
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    return lambda batch: jax.device_put(batch, sharding)
