"""Training ComPose: `train_and_evaluate(config, workdir)`, `restore_run` / `load_model`.

The pieces (docs/jax_idioms.md §11): an NNX model split once into (graphdef, params,
rest); one `jax.jit` step over a `flax.struct` TrainState (compose_jax.train.step); the batch
sharded along "data" of an Auto-axis mesh, the state replicated and donated; Orbax checkpoints
with the data iterator's position (compose_jax.checkpoint); a resumable loop with SIGTERM/SIGINT
handling, metrics.jsonl, validation and a curve PNG (compose_jax.train.loop).

Several hosts: call `initialize_distributed(...)` (bin/train does, from its flags or the
environment) before anything touches a device; every process then builds the same mesh over all
devices and feeds `batch_size / process_count` examples of its own (a per-process data seed).

Frozen weights (the RGB-D network's DINOv2, `models.FrozenParam`) stay out of the train state and
the checkpoints: they are loaded from `config.model.dinov2_weights` whenever the model is built,
and the file's sha256, recorded as `config.model.dinov2_sha256` in config.json and in every
checkpoint's config, is checked when a run resumes or is restored.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
from collections.abc import Callable
from typing import NamedTuple

import jax
import ml_collections
from flax import nnx
from jax.sharding import Mesh

from compose_jax.checkpoint import Checkpointer, CorruptCheckpointError, checkpoint_dir
from compose_jax.models import create_model
from compose_jax.sharding import make_mesh, replicate, shard_batch
from compose_jax.train.checks import (
    _json_config,
    _uses_dinov2,
    _with_weights_identity,
    check_run,
)
from compose_jax.train.config import (
    ConfigError,
    model_config,
    to_tuples,
    upgrade_config_dict,
    validate_config,
)
from compose_jax.train.data import make_iterators
from compose_jax.train.lock import WorkdirLock, WorkdirLockedError
from compose_jax.train.loop import NonFiniteLossError, _host0_flag, run_training
from compose_jax.train.objective import category_names, eval_fn, loss_fn, loss_kwargs
from compose_jax.train.optim import make_optimizer_from_config
from compose_jax.train.state import (
    TrainState,
    create_train_state,
    frozen_state,
    state_from_tree,
    state_to_tree,
)
from compose_jax.train.step import make_eval_step, make_train_step

__all__ = [
    "ConfigError",
    "CorruptCheckpointError",
    "NonFiniteLossError",
    "TrainState",
    "Trainer",
    "WorkdirLockedError",
    "build_trainer",
    "check_run",
    "initialize_distributed",
    "load_model",
    "restore_run",
    "train_and_evaluate",
    "validate_config",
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


class Trainer(NamedTuple):
    """The compiled pieces of a run (see `build_trainer`)."""

    mesh: Mesh
    graphdef: nnx.GraphDef
    state: TrainState  # step 0, replicated on `mesh`
    train_step: Callable  # (state, batch) -> (state, metrics), jitted, state donated
    eval_step: Callable  # (state, batch) -> {name: sum over batch, "count"}, jitted
    # the frozen weights (DINOv2), replicated on `mesh`; nnx.merge(graphdef, state.params,
    # frozen, state.rest) is the model (an empty State when there are none)
    frozen: object = None


def build_trainer(config: ml_collections.ConfigDict) -> Trainer:
    """Model, optimiser, mesh and the jitted steps of `config` (no data, no files).

    Raises:
      ValueError: inconsistent config (e.g. a batch the device count does not divide).
    """
    mcfg = model_config(config)
    mesh = make_mesh(config.num_devices or None)
    if config.data.batch_size % mesh.size:
        raise ConfigError(
            f"config.data.batch_size={config.data.batch_size} is not divisible by the "
            f"{mesh.size} devices of the mesh"
        )
    tx, schedule = make_optimizer_from_config(config)
    model = create_model(mcfg, nnx.Rngs(config.seed))
    graphdef, state = create_train_state(model, tx)
    state = replicate(state, mesh)
    frozen = replicate(frozen_state(model), mesh)
    del model
    symmetric = tuple(config.data.symmetric_categories)
    kwargs = dict(loss_kwargs(mcfg, config.loss), symmetric_categories=symmetric)
    train_step = make_train_step(
        graphdef,
        tx,
        functools.partial(loss_fn, kwargs=kwargs),
        schedule,
        seed=config.seed,
        mesh=mesh,
        max_abs_param=float(config.train.get("max_abs_param", 0.0)) or None,
        frozen=frozen,
    )
    evaluate = functools.partial(
        eval_fn, kwargs=kwargs, symmetric=symmetric, category_names=category_names(config)
    )
    eval_step = make_eval_step(graphdef, evaluate, mesh=mesh, frozen=frozen)
    return Trainer(mesh, graphdef, state, train_step, eval_step, frozen)


def train_and_evaluate(
    config: ml_collections.ConfigDict, workdir: str, *, break_lock: bool = False
) -> TrainState:
    """Train (or resume training) the model of `config` in `workdir`; returns the final state.

    Writes `workdir/config.json`, `metrics.jsonl`, `training_curves.png` (host 0) and
    `checkpoints/<step>/` (Orbax). Re-running with the same workdir continues from the newest
    checkpoint that reads and verifies (or `config.train.restore_step`), data position included.
    Everything is validated first: on a ConfigError nothing has been created or written.

    One trainer per workdir: host 0 holds `workdir/train.lock` (`WorkdirLock`, an flock the
    kernel drops with the process) from before the first write to the end; `break_lock` takes
    over a record left by a crashed machine on a shared filesystem (see compose_jax.train.lock).

    Raises:
      ConfigError: a bad config value, a workdir that is a file, a workdir trained with a
        different network, batches the devices do not divide, or a data set that cannot be
        opened.
      WorkdirLockedError: another trainer holds the workdir (naming its host, pid and start).
      CorruptCheckpointError: no checkpoint of the workdir (or not `restore_step`) restores.
      CheckpointWriteError: a checkpoint could not be written (e.g. a full disk).
      NonFiniteLossError: `config.train.max_nonfinite_streak` steps in a row were non-finite.
    """
    workdir = os.path.abspath(workdir)
    check_run(config, workdir)
    config = _with_weights_identity(config)
    config_dict = _json_config(config)
    t = config.train
    restore_step = int(t.get("restore_step", -1))
    with _trainer_lock(workdir, break_lock):
        log.info("jax %s, %d process(es), devices: %s", jax.__version__, jax.process_count(),
                 jax.devices())  # fmt: skip
        trainer = build_trainer(config)
        try:
            train_iter, make_val_iter = make_iterators(config, model_config(config))
        except (ValueError, OSError) as err:
            raise ConfigError(f"data ({config.data.dataset}): {err}") from err
        try:
            with Checkpointer(
                checkpoint_dir(workdir),
                save_every=t.checkpoint_every,
                keep=t.keep_checkpoints,
            ) as ckpt:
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
                    restore_step=None if restore_step < 0 else restore_step,
                )
        finally:
            train_iter.close()


@contextlib.contextmanager
def _trainer_lock(workdir: str, break_lock: bool):
    """Host 0 holds the workdir lock for the block; every process learns whether it got it."""
    lock, error = None, None
    if jax.process_index() == 0:
        try:
            lock = WorkdirLock(workdir, break_stale=break_lock).acquire()
        except WorkdirLockedError as err:
            error = err
    if not _host0_flag(error is None):
        raise error or WorkdirLockedError(f"workdir {workdir!r}: process 0 could not lock it")
    try:
        yield lock
    finally:
        if lock is not None:
            lock.release()


def _run_config(stored: dict) -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict(upgrade_config_dict(stored))
    config.data.symmetric_categories = to_tuples(config.data.symmetric_categories)
    return config


def restore_run(workdir: str, step: int | None = None, *, dinov2_weights: str | None = None):
    """The trained network of `workdir` at `step` (default: the newest checkpoint that reads and
    verifies; a newer corrupt one is skipped with a warning), in eval mode.

    Runs written by earlier versions load too: their config is brought to today's layout by
    `upgrade_config_dict` (loss settings that lived under `model`).

    An RGB-D run with the frozen DINOv2 re-loads it from the file its config names
    (`model.dinov2_weights`, or `dinov2_weights` here when the file has moved; the checkpoints do
    not hold it) and checks the file's sha256 against the one recorded at training time.

    Returns:
      (model, config, step): a `ComPose` nnx.Module with the checkpoint's parameters and
      BatchNorm statistics, the run's ConfigDict (as stored in the checkpoint), and the step
      actually restored.

    Raises:
      FileNotFoundError: no checkpoint (or not that step) in `workdir/checkpoints`.
      CorruptCheckpointError: that step (or, without `step`, every step) is unreadable or fails
        its checksums.
      ValueError: the DINOv2 weights are missing or are not the file the run was trained with
        (naming both sha256 values and the path).
    """
    directory = checkpoint_dir(workdir)
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"no checkpoints folder in {workdir!r} (train first: bin/train)")
    with Checkpointer(directory, save_every=1) as ckpt:
        config = _run_config(ckpt.read_config(step))
        _override_weights(config, dinov2_weights)
        tx, _ = make_optimizer_from_config(config)
        model = _build_restored(config, workdir)
        graphdef, target = create_train_state(model, tx)
        frozen = frozen_state(model)
        tree, _, stored = ckpt.restore(state_to_tree(target), step)
        restored = int(ckpt.restored_step)
    if stored:  # the config of the step restored (the same network: a workdir holds one)
        config = _run_config(stored)
        _override_weights(config, dinov2_weights)
    state = state_from_tree(tree)
    model = nnx.merge(graphdef, state.params, frozen, state.rest)
    model.eval()
    return model, config, restored


def _override_weights(config: ml_collections.ConfigDict, path: str | None) -> None:
    if path:
        config.model.dinov2_weights = os.path.abspath(os.fspath(path))


def _build_restored(config: ml_collections.ConfigDict, workdir: str):
    try:
        return create_model(model_config(config), nnx.Rngs(config.seed))
    except ValueError as err:
        if not _uses_dinov2(dict(config.model)):
            raise
        raise ValueError(
            f"restoring {workdir!r}: {err} (a moved weights file: restore_run(..., "
            "dinov2_weights=PATH))"
        ) from err


def load_model(workdir: str, step: int | None = None):
    """`restore_run` without the step: (model, config)."""
    model, config, _ = restore_run(workdir, step)
    return model, config
