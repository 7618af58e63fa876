"""Training ComPose: configs, data streams, the train state and optimiser, the jitted steps, the
resumable loop and its metrics files.

Modules (one-way: config -> data/optim/state/objective -> step -> loop -> trainer):
  config     the run config tree (`base_config`, `apply_variants`, `model_config`,
             `validate_config`, `ConfigError`, `upgrade_config_dict`, `LOSS_DEFAULTS`)
  data       the dataset of `config.data.dataset` and the train/validation iterators
  optim      Adam(W) on the warm-up + cosine schedule (`make_optimizer_from_config`)
  state      `TrainState` and its step-0 construction
  objective  `config.loss` -> `compose_loss` kwargs (`loss_kwargs`), the loss / eval functions
  step       the jitted, sharded train and eval steps
  loop       the resumable loop (signals, validation, checkpoints)
  metrics    metrics.jsonl, config.json, the training-curve PNG
  lock       one trainer per workdir (`WorkdirLock`, `WorkdirLockedError`)
  trainer    `train_and_evaluate`, `restore_run` / `load_model`, `check_run`, `build_trainer`

The names below are the public API; configs and applications import them from here.
"""

from compose_jax.checkpoint import CheckpointWriteError, CorruptCheckpointError
from compose_jax.train.config import (
    LOSS_DEFAULTS,
    VARIANTS,
    ConfigError,
    apply_variants,
    base_config,
    model_config,
    to_tuples,
    upgrade_config_dict,
    validate_config,
)
from compose_jax.train.data import make_dataset, make_iterators
from compose_jax.train.lock import WorkdirLock, WorkdirLockedError
from compose_jax.train.loop import NonFiniteLossError, run_training
from compose_jax.train.metrics import MetricsWriter, plot_curves, read_metrics
from compose_jax.train.objective import loss_kwargs
from compose_jax.train.optim import make_optimizer, make_optimizer_from_config, make_schedule
from compose_jax.train.state import TrainState, create_train_state
from compose_jax.train.step import make_eval_step, make_train_step
from compose_jax.train.trainer import (
    Trainer,
    build_trainer,
    check_run,
    initialize_distributed,
    load_model,
    restore_run,
    train_and_evaluate,
)

__all__ = [
    "LOSS_DEFAULTS",
    "VARIANTS",
    "CheckpointWriteError",
    "ConfigError",
    "CorruptCheckpointError",
    "MetricsWriter",
    "NonFiniteLossError",
    "TrainState",
    "Trainer",
    "WorkdirLock",
    "WorkdirLockedError",
    "apply_variants",
    "base_config",
    "build_trainer",
    "check_run",
    "create_train_state",
    "initialize_distributed",
    "load_model",
    "loss_kwargs",
    "make_dataset",
    "make_eval_step",
    "make_iterators",
    "make_optimizer",
    "make_optimizer_from_config",
    "make_schedule",
    "make_train_step",
    "model_config",
    "plot_curves",
    "read_metrics",
    "restore_run",
    "run_training",
    "to_tuples",
    "train_and_evaluate",
    "upgrade_config_dict",
    "validate_config",
]
