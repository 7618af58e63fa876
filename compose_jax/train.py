"""Training ComPose: `train_and_evaluate(config, workdir)` and `load_model(workdir, step=None)`.

The pieces (style.md "Framework decisions"): an NNX model split once into (graphdef, params,
rest); one `jax.jit` step over a `flax.struct` TrainState (compose_jax._train_step); the batch
sharded along "data" of an Auto-axis mesh, the state replicated and donated; Orbax checkpoints
with the data iterator's position (compose_jax.checkpoint); a resumable loop with SIGTERM/SIGINT
handling, metrics.jsonl, validation and a curve PNG (compose_jax._train_loop).

Several hosts: call `initialize_distributed(...)` (bin/train does, from its flags or the
environment) before anything touches a device; every process then builds the same mesh over all
devices and feeds `batch_size / process_count` examples of its own (a per-process data seed).
"""

from __future__ import annotations

import functools
import json
import logging
import os
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx
from jax.sharding import Mesh

from compose_jax import ops
from compose_jax._train_config import model_config, to_tuples
from compose_jax._train_data import make_iterators
from compose_jax._train_logging import write_config_json
from compose_jax._train_loop import NonFiniteLossError, run_training
from compose_jax._train_state import (
    TrainState,
    create_train_state,
    make_optimizer,
    make_schedule,
    state_from_tree,
    state_to_tree,
)
from compose_jax._train_step import make_eval_step, make_train_step, replicate
from compose_jax.checkpoint import Checkpointer
from compose_jax.losses import compose_loss
from compose_jax.models import create_model, loss_kwargs
from compose_jax.sharding import make_mesh, shard_batch

__all__ = [
    "NonFiniteLossError",
    "TrainState",
    "Trainer",
    "build_trainer",
    "initialize_distributed",
    "load_model",
    "make_optimizer_from_config",
    "train_and_evaluate",
]

log = logging.getLogger("compose_jax.train")


def initialize_distributed(
    coordinator_address: str = "", num_processes: int = 0, process_id: int = -1
) -> None:
    """`jax.distributed.initialize` for multi-host runs; a no-op for a single process.

    With explicit arguments they are used; otherwise, when `JAX_COORDINATOR_ADDRESS` or a cluster
    environment JAX detects (SLURM, Open MPI, Kubernetes/TPU pods) is present, JAX reads it.
    """
    explicit = bool(coordinator_address) or num_processes > 1
    from_env = any(
        k in os.environ
        for k in (
            "JAX_COORDINATOR_ADDRESS",
            "SLURM_JOB_ID",
            "OMPI_COMM_WORLD_SIZE",
            "TPU_WORKER_ID",
        )
    )
    if not explicit and not from_env:
        return
    kwargs = {}
    if coordinator_address:
        kwargs["coordinator_address"] = coordinator_address
    if num_processes > 0:
        kwargs["num_processes"] = num_processes
    if process_id >= 0:
        kwargs["process_id"] = process_id
    jax.distributed.initialize(**kwargs)
    log.info("process %d of %d", jax.process_index(), jax.process_count())


def make_optimizer_from_config(config: ml_collections.ConfigDict):
    """(tx, schedule) from `config.optim` and `config.train.num_steps`."""
    o, total = config.optim, config.train.num_steps
    warmup = o.warmup_steps
    if total > 1 and warmup >= total:
        warmup = total // 10
        log.warning(
            "optim.warmup_steps=%d >= train.num_steps=%d: using %d", o.warmup_steps, total, warmup
        )
    schedule = make_schedule(
        learning_rate=o.learning_rate,
        total_steps=total,
        warmup_steps=warmup,
        end_lr_factor=o.end_lr_factor,
    )
    tx = make_optimizer(
        schedule,
        grad_clip_norm=o.grad_clip_norm or None,
        b1=o.b1,
        b2=o.b2,
        weight_decay=o.weight_decay,
    )
    return tx, schedule


def _loss_fn(model, batch, key, *, kwargs):
    del key  # ComPose draws no randomness in training (no dropout; FPS starts at index 0)
    output = model(
        batch["points"], batch["category"], rgb=batch.get("rgb"), choose=batch.get("choose")
    )
    return compose_loss(output, batch, **kwargs)


# per-category validation rows: "<metric>/<category>", averaged over "n/<category>" examples
_PER_CATEGORY = ("rot_err_deg", "trans_err_cm", "acc_5deg_2cm", "acc_10deg_5cm")


def _eval_fn(model, batch, *, kwargs, symmetric, category_names=()):
    """Per-example validation metrics: losses, pose errors, accuracy at 5°2cm / 10°5cm, CD;
    with `category_names`, also each of `_PER_CATEGORY` masked to one category ("rot_err_deg/mug")
    and that category's indicator ("n/mug"), which `_train_loop._validate` turns into means over
    the category's examples."""
    out = model(
        batch["points"], batch["category"], rgb=batch.get("rgb"), choose=batch.get("choose")
    )
    total, terms = compose_loss(out, batch, **kwargs)
    cat = batch["category"]
    sym = jnp.isin(cat, jnp.asarray(symmetric, jnp.int32))
    if "handle_visible" in batch:  # NOCS rule: a mug whose handle is hidden counts as symmetric
        sym = sym | ((cat == 5) & ~batch["handle_visible"])
    rot = jnp.where(
        sym,
        ops.y_axis_angle(out.rotation, batch["rotation"]),
        ops.geodesic_angle(out.rotation, batch["rotation"]),
    )
    rot_deg = jnp.degrees(rot)
    trans_cm = 100.0 * jnp.linalg.norm(out.translation - batch["translation"], axis=-1)
    cd = ops.chamfer_distance(out.p_com, batch["model_obs"], squared=True).distance
    metrics = {
        "loss": total,
        **terms,
        "rot_err_deg": rot_deg,
        "trans_err_cm": trans_cm,
        "acc_5deg_2cm": ((rot_deg <= 5) & (trans_cm <= 2)).astype(jnp.float32),
        "acc_10deg_5cm": ((rot_deg <= 10) & (trans_cm <= 5)).astype(jnp.float32),
        "scale_rel_err": jnp.abs(out.scale / batch["scale"] - 1.0),
        "cd_x1e3": 1e3 * cd,
    }
    for c, name in enumerate(category_names):
        is_c = (cat == c).astype(jnp.float32)
        metrics[f"n/{name}"] = is_c
        for key in _PER_CATEGORY:
            metrics[f"{key}/{name}"] = metrics[key].astype(jnp.float32) * is_c
    return metrics


def _category_names(config: ml_collections.ConfigDict) -> tuple[str, ...]:
    """Names of the model's categories for the per-category validation rows."""
    from compose_jax.data._constants import CATEGORIES, HOUSECAT_CATEGORIES

    names = HOUSECAT_CATEGORIES if config.data.dataset == "housecat6d" else CATEGORIES
    n = int(config.model.num_categories)
    return tuple(names[:n]) if len(names) >= n else tuple(f"category{i}" for i in range(n))


def _json_config(config: ml_collections.ConfigDict) -> dict:
    return json.loads(config.to_json())


class Trainer(NamedTuple):
    """The compiled pieces of a run (see `build_trainer`)."""

    mesh: Mesh
    graphdef: nnx.GraphDef
    state: TrainState  # step 0, replicated on `mesh`
    train_step: Callable  # (state, batch) -> (state, metrics), jitted, state donated
    eval_step: Callable  # (state, batch) -> {name: sum over batch, "count"}, jitted


def build_trainer(config: ml_collections.ConfigDict) -> Trainer:
    """Model, optimiser, mesh and the jitted steps of `config` (no data, no files).

    Raises:
      ValueError: inconsistent config (e.g. a batch the device count does not divide).
    """
    mcfg = model_config(config)
    mesh = make_mesh(config.num_devices or None)
    if config.data.batch_size % mesh.size:
        raise ValueError(
            f"config.data.batch_size={config.data.batch_size} is not divisible by the "
            f"{mesh.size} devices of the mesh"
        )
    tx, schedule = make_optimizer_from_config(config)
    graphdef, state = create_train_state(create_model(mcfg, nnx.Rngs(config.seed)), tx)
    state = replicate(state, mesh)
    symmetric = tuple(config.data.symmetric_categories)
    kwargs = dict(loss_kwargs(mcfg), symmetric_categories=symmetric)
    train_step = make_train_step(
        graphdef,
        tx,
        functools.partial(_loss_fn, kwargs=kwargs),
        schedule,
        seed=config.seed,
        mesh=mesh,
    )
    eval_fn = functools.partial(
        _eval_fn, kwargs=kwargs, symmetric=symmetric, category_names=_category_names(config)
    )
    eval_step = make_eval_step(graphdef, eval_fn, mesh=mesh)
    return Trainer(mesh, graphdef, state, train_step, eval_step)


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> TrainState:
    """Train (or resume training) the model of `config` in `workdir`; returns the final state.

    Writes `workdir/config.json`, `metrics.jsonl`, `training_curves.png` (host 0) and
    `checkpoints/<step>/` (Orbax). Re-running with the same workdir continues from the newest
    checkpoint, data position included.

    Raises:
      NonFiniteLossError: `config.train.max_nonfinite_streak` steps in a row were non-finite.
      ValueError: inconsistent config (e.g. a batch the device count does not divide).
    """
    workdir = os.path.abspath(workdir)
    os.makedirs(workdir, exist_ok=True)
    trainer = build_trainer(config)
    config_dict = _json_config(config)
    write_config_json(config_dict, workdir)
    train_iter, make_val_iter = make_iterators(config, model_config(config))
    t = config.train
    with Checkpointer(
        os.path.join(workdir, "checkpoints"), save_every=t.checkpoint_every, keep=t.keep_checkpoints
    ) as ckpt:
        try:
            return run_training(
                state=trainer.state,
                train_step=trainer.train_step,
                train_iter=train_iter,
                place_batch=functools.partial(shard_batch, mesh=trainer.mesh),
                workdir=workdir,
                num_steps=t.num_steps,
                checkpointer=ckpt,
                config_dict=config_dict,
                eval_step=trainer.eval_step,
                make_val_iter=make_val_iter,
                log_every=t.log_every,
                eval_every=t.eval_every,
                eval_batches=t.eval_batches,
                max_nonfinite_streak=t.max_nonfinite_streak,
                plot_every=t.plot_every,
                progress=t.progress,
            )
        finally:
            train_iter.close()


def load_model(workdir: str, step: int | None = None):
    """The trained network of `workdir` at `step` (default: newest checkpoint), in eval mode.

    Returns:
      (model, config): a `ComPose` nnx.Module with the checkpoint's parameters and BatchNorm
      statistics, and the run's ConfigDict (as stored in the checkpoint).

    Raises:
      FileNotFoundError: no checkpoint (or not that step) in `workdir/checkpoints`.
    """
    directory = os.path.join(os.path.abspath(workdir), "checkpoints")
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"no checkpoints folder in {workdir!r} (train first: bin/train)")
    with Checkpointer(directory, save_every=1) as ckpt:
        config = ml_collections.ConfigDict(ckpt.read_config(step))
        config.data.symmetric_categories = to_tuples(config.data.symmetric_categories)
        mcfg = model_config(config)
        tx, _ = make_optimizer_from_config(config)
        model = create_model(mcfg, nnx.Rngs(config.seed))
        graphdef, target = create_train_state(model, tx)
        tree, _, _ = ckpt.restore(state_to_tree(target), step)
    state = state_from_tree(tree)
    model = nnx.merge(graphdef, state.params, state.rest)
    model.eval()
    return model, config
