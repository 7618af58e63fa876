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

import dataclasses
import functools
import json
import logging
import math
import numbers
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
from compose_jax.checkpoint import Checkpointer, CorruptCheckpointError
from compose_jax.diagnose import rotation_error_deg
from compose_jax.losses import compose_loss
from compose_jax.models import ComPoseConfig, create_model, loss_kwargs
from compose_jax.sharding import make_mesh, shard_batch

__all__ = [
    "ConfigError",
    "CorruptCheckpointError",
    "NonFiniteLossError",
    "TrainState",
    "Trainer",
    "build_trainer",
    "check_run",
    "initialize_distributed",
    "load_model",
    "make_optimizer_from_config",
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


class ConfigError(ValueError):
    """The config or the workdir of a run cannot work; raised before anything is written."""


def _check_number(
    name, value, *, integer=False, low=None, high=None, low_open=False, high_open=False
):
    """Raise ConfigError unless `value` is a finite (integer) number in the given range."""
    kind = "an integer" if integer else "a finite number"
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    ok = ok and math.isfinite(value) and (not integer or int(value) == value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
        span = " and ".join(t for t in (lo, hi) if t)
        raise ConfigError(
            f"config.{name} must be {kind}{' ' + span if span else ''}, got {value!r}"
        )


def _validate_optim(config: ml_collections.ConfigDict) -> None:
    o = config.optim
    # Adam moves every parameter by about the learning rate per step: above 1 a run can only
    # diverge, and a value that overflows float32 (1e39) turns every update into NaN
    _check_number("optim.learning_rate", o.learning_rate, low=0, low_open=True, high=1.0)
    _check_number("optim.warmup_steps", o.warmup_steps, integer=True, low=0)
    _check_number("optim.end_lr_factor", o.end_lr_factor, low=0, high=1)
    _check_number("optim.grad_clip_norm", o.grad_clip_norm, low=0)
    _check_number("optim.b1", o.b1, low=0, high=1, high_open=True)
    _check_number("optim.b2", o.b2, low=0, high=1, high_open=True)
    _check_number("optim.weight_decay", o.weight_decay, low=0)
    _check_number("train.num_steps", config.train.num_steps, integer=True, low=1)


def validate_config(config: ml_collections.ConfigDict) -> None:
    """Check every run setting `train_and_evaluate` uses before anything is built or written.

    Raises:
      ConfigError: naming the first bad key and its value.
    """
    d, t = config.data, config.train
    _check_number("seed", config.seed, integer=True)
    _check_number("num_devices", config.num_devices, integer=True, low=0)
    _check_number("data.batch_size", d.batch_size, integer=True, low=1)
    _check_number("data.num_workers", d.num_workers, integer=True, low=0)
    _check_number("data.prefetch", d.prefetch, integer=True, low=0)
    _check_number("data.seed", d.seed, integer=True)
    _check_number("data.val_frames", d.val_frames, integer=True, low=0)
    _check_number("data.max_objects", d.max_objects, integer=True, low=1)
    if d.dataset not in ("procedural", "camera25", "real275", "housecat6d"):
        raise ConfigError(
            "config.data.dataset must be one of procedural, camera25, real275, housecat6d; "
            f"got {d.dataset!r}"
        )
    _validate_optim(config)
    for name, low in (
        ("log_every", 1),
        ("plot_every", 0),
        ("eval_every", 0),
        ("eval_batches", 0),
        ("checkpoint_every", 1),
        ("keep_checkpoints", 1),
        ("max_nonfinite_streak", 1),
    ):
        _check_number(f"train.{name}", t[name], integer=True, low=low)
    _check_number("train.max_abs_param", t.get("max_abs_param", 0.0), low=0)
    _check_number("train.restore_step", t.get("restore_step", -1), integer=True, low=-1)
    try:
        model_config(config)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"config.model: {err}") from err


def make_optimizer_from_config(config: ml_collections.ConfigDict):
    """(tx, schedule) from `config.optim` and `config.train.num_steps`.

    Raises:
      ConfigError: a non-finite, non-positive or above-1 learning rate, or another optim value
        out of range (the message names the key).
    """
    _validate_optim(config)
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
    rot_deg = rotation_error_deg(
        out.rotation, batch["rotation"], cat, batch.get("handle_visible"), symmetric
    )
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
        raise ConfigError(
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
        max_abs_param=float(config.train.get("max_abs_param", 0.0)) or None,
    )
    eval_fn = functools.partial(
        _eval_fn, kwargs=kwargs, symmetric=symmetric, category_names=_category_names(config)
    )
    eval_step = make_eval_step(graphdef, eval_fn, mesh=mesh)
    return Trainer(mesh, graphdef, state, train_step, eval_step)


def _check_workdir(workdir: str) -> None:
    """The workdir is (or can become) a folder: no regular file on the way, writable."""
    if os.path.exists(workdir) and not os.path.isdir(workdir):
        raise ConfigError(f"workdir {workdir!r} exists and is not a folder")
    parent = workdir
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ConfigError(f"workdir {workdir!r} cannot be created: {parent!r} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"workdir {workdir!r} is not writable ({parent!r})")


def _optim_structure(optim: dict) -> dict:
    """The optimiser settings that change the saved optimiser state's structure."""
    return {
        "grad_clip_norm > 0": bool(optim.get("grad_clip_norm") or 0),
        "weight_decay > 0": bool(optim.get("weight_decay") or 0),
    }


def _check_same_model(config_dict: dict, workdir: str) -> None:
    """A workdir holds one network: a changed model (or optimiser-state layout) is an error."""
    path = os.path.join(workdir, "config.json")
    if not os.path.exists(path):
        return
    try:
        with open(path) as f:
            saved = json.load(f)
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path} is unreadable ({err}); use another --workdir") from err
    old, new = saved.get("model", {}), config_dict["model"]
    # a field the saved run did not know yet (or one since removed) counts at its default
    defaults = json.loads(json.dumps(dataclasses.asdict(ComPoseConfig())))
    diff = [
        f"model.{k}: {old.get(k, defaults.get(k))!r} -> {new.get(k, defaults.get(k))!r}"
        for k in sorted(set(old) | set(new))
        if old.get(k, defaults.get(k)) != new.get(k, defaults.get(k))
    ]
    o_old, o_new = _optim_structure(saved.get("optim", {})), _optim_structure(config_dict["optim"])
    diff += [f"optim {k}: {o_old[k]} -> {o_new[k]}" for k in o_old if o_old[k] != o_new[k]]
    if diff:
        shown = ", ".join(diff[:4]) + (f" and {len(diff) - 4} more" if len(diff) > 4 else "")
        raise ConfigError(
            f"workdir {workdir!r} holds a run of a different network ({shown}); "
            "use a new --workdir, or the settings of config.json to resume it"
        )


def _check_restore_step(step: int, workdir: str) -> None:
    if step < 0:
        return
    directory = os.path.join(workdir, "checkpoints")
    steps = (
        sorted(int(n) for n in os.listdir(directory) if n.isdigit())
        if os.path.isdir(directory)
        else []
    )
    if step not in steps:
        raise ConfigError(
            f"config.train.restore_step={step}: no checkpoint of that step in {directory} "
            f"(steps: {steps})"
        )


def check_run(config: ml_collections.ConfigDict, workdir: str) -> None:
    """The checks of `train_and_evaluate` that need no device and write nothing: the config
    values, the workdir (a folder or creatable; same network as a run already in it) and
    `train.restore_step`.

    Raises:
      ConfigError: naming the bad key, value or path.
    """
    workdir = os.path.abspath(workdir)
    validate_config(config)
    _check_workdir(workdir)
    _check_same_model(_json_config(config), workdir)
    _check_restore_step(int(config.train.get("restore_step", -1)), workdir)


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> TrainState:
    """Train (or resume training) the model of `config` in `workdir`; returns the final state.

    Writes `workdir/config.json`, `metrics.jsonl`, `training_curves.png` (host 0) and
    `checkpoints/<step>/` (Orbax). Re-running with the same workdir continues from the newest
    checkpoint that reads and verifies (or `config.train.restore_step`), data position included.
    Everything is validated first: on a ConfigError nothing has been created or written.

    Raises:
      ConfigError: a bad config value, a workdir that is a file, a workdir trained with a
        different network, batches the devices do not divide, or a data set that cannot be
        opened.
      CorruptCheckpointError: no checkpoint of the workdir (or not `restore_step`) restores.
      NonFiniteLossError: `config.train.max_nonfinite_streak` steps in a row were non-finite.
    """
    workdir = os.path.abspath(workdir)
    check_run(config, workdir)
    config_dict = _json_config(config)
    t = config.train
    restore_step = int(t.get("restore_step", -1))
    trainer = build_trainer(config)
    try:
        train_iter, make_val_iter = make_iterators(config, model_config(config))
    except (ValueError, OSError) as err:
        raise ConfigError(f"data ({config.data.dataset}): {err}") from err
    try:
        os.makedirs(workdir, exist_ok=True)
        write_config_json(config_dict, workdir)
        with Checkpointer(
            os.path.join(workdir, "checkpoints"),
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


def load_model(workdir: str, step: int | None = None):
    """The trained network of `workdir` at `step` (default: the newest checkpoint that reads and
    verifies; a newer corrupt one is skipped with a warning), in eval mode.

    Returns:
      (model, config): a `ComPose` nnx.Module with the checkpoint's parameters and BatchNorm
      statistics, and the run's ConfigDict (as stored in the checkpoint).

    Raises:
      FileNotFoundError: no checkpoint (or not that step) in `workdir/checkpoints`.
      CorruptCheckpointError: that step (or, without `step`, every step) is unreadable or fails
        its checksums.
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
        tree, _, stored = ckpt.restore(state_to_tree(target), step)
    if stored:  # the config of the step restored (the same network: a workdir holds one)
        config = ml_collections.ConfigDict(stored)
        config.data.symmetric_categories = to_tuples(config.data.symmetric_categories)
    state = state_from_tree(tree)
    model = nnx.merge(graphdef, state.params, state.rest)
    model.eval()
    return model, config
