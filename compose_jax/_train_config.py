"""Building blocks of the config files in configs/ (private; see configs/default.py).

A run's config is an `ml_collections.ConfigDict` with the sections

- `model`: every field of `compose_jax.models.ComPoseConfig` (so `--config.model.x=...` reaches
  any width or switch, and an unknown name is an error);
- `data`: dataset name and settings, the global batch size, loader workers;
- `optim`: Adam, the warm-up + cosine schedule, optional gradient clipping;
- `train`: run length, logging / validation / checkpoint intervals, the non-finite stop;
- `seed`, `num_devices` (0 = all).

Config files call `base_config()`, set their fields, then `apply_variants(config, arg)` for the
`--config file.py:variant[,variant...]` suffix.
"""

from __future__ import annotations

import dataclasses

import ml_collections

from compose_jax.models import ABLATIONS, ComPoseConfig, ablation_config, tiny_config

__all__ = ["VARIANTS", "apply_variants", "base_config", "model_config", "to_tuples"]

# Variants understood by every config file, besides the ablation names of the model (ABLATIONS).
VARIANTS = ("depth", "rgbd", "runlocal")


def to_tuples(value):
    """Lists (from JSON or ConfigDict round trips) back to the tuples ComPoseConfig expects."""
    if isinstance(value, (list, tuple)):
        return tuple(to_tuples(v) for v in value)
    return value


def _model_dict(cfg: ComPoseConfig) -> dict:
    out = {}
    for field in dataclasses.fields(cfg):
        value = getattr(cfg, field.name)
        if value is None:  # overridable placeholder of the annotated type (only ffn_dim today)
            value = ml_collections.config_dict.placeholder(int)
        out[field.name] = value
    return out


def model_config(config: ml_collections.ConfigDict) -> ComPoseConfig:
    """The ComPoseConfig of a run config (raises ValueError for inconsistent fields)."""
    fields = {f.name for f in dataclasses.fields(ComPoseConfig)}
    given = dict(config.model)
    unknown = sorted(set(given) - fields)
    if unknown:
        raise ValueError(f"config.model has fields ComPoseConfig does not know: {unknown}")
    return ComPoseConfig(**{k: to_tuples(v) for k, v in given.items()})


def base_config() -> ml_collections.ConfigDict:
    """The paper's depth-only REAL275 training setup on the procedural data (see configs/)."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.num_devices = 0  # 0: every device of every host
    c.model = _model_dict(ComPoseConfig())

    c.data = ml_collections.ConfigDict()
    c.data.dataset = "procedural"  # procedural | camera25 | real275 | housecat6d
    c.data.root = ""  # dataset folder for the real benchmarks
    c.data.batch_size = 24  # global batch (paper: 24 on one GPU)
    c.data.num_workers = 2  # loader processes per host
    c.data.prefetch = 4
    c.data.seed = 0
    c.data.intrinsics = "camera25"
    c.data.max_objects = 4
    c.data.val_split = "val"
    c.data.val_frames = 16  # procedural validation frames (fixed, same at every validation)
    c.data.symmetric_categories = (0, 1, 3)  # bottle, bowl, can (HouseCat6D overrides)

    c.optim = ml_collections.ConfigDict()
    c.optim.learning_rate = 1e-3  # paper: Adam, 1e-3, cosine annealing
    c.optim.warmup_steps = 1000
    c.optim.end_lr_factor = 0.0
    c.optim.grad_clip_norm = 0.0  # 0: off (the paper does not clip)
    c.optim.b1 = 0.9
    c.optim.b2 = 0.999
    c.optim.weight_decay = 0.0

    c.train = ml_collections.ConfigDict()
    c.train.num_steps = 200_000  # paper: 200k iterations
    c.train.log_every = 50
    c.train.plot_every = 10  # refresh the PNG every this many log rows (and at each validation)
    c.train.eval_every = 5000
    c.train.eval_batches = 0  # 0: the whole validation set
    c.train.checkpoint_every = 5000
    c.train.keep_checkpoints = 3
    c.train.max_nonfinite_streak = 20
    # a step leaving any parameter above this in absolute value is skipped as diverged (0: off)
    c.train.max_abs_param = 1e6
    c.train.restore_step = -1  # -1: resume from the newest good checkpoint; K: from step K
    c.train.progress = True
    return c


def _runlocal(c: ml_collections.ConfigDict) -> None:
    """Tiny widths and a few steps: smoke runs and tests (compiles in seconds on a CPU)."""
    use_rgb = c.model.use_rgb
    tiny = tiny_config(use_rgb=use_rgb, num_categories=c.model.num_categories)
    c.model = _model_dict(tiny)
    c.data.batch_size = 4
    c.data.num_workers = 0
    c.data.max_objects = 2
    c.data.val_frames = 2
    c.optim.warmup_steps = 2
    c.train.num_steps = 6
    c.train.log_every = 2
    c.train.plot_every = 1
    c.train.eval_every = 3
    c.train.eval_batches = 1
    c.train.checkpoint_every = 3
    c.train.keep_checkpoints = 2


def apply_variants(c: ml_collections.ConfigDict, arg: str | None) -> ml_collections.ConfigDict:
    """Apply the comma-separated variants of `--config file.py:arg`.

    `depth` / `rgbd` pick the input setting (RGB-D: D = 256, image branch on); `runlocal` shrinks
    widths, batch and run length for a smoke run; an ablation name from
    `compose_jax.models.ABLATIONS` then switches the model to that row of the paper's tables
    (applied last, so `real275.py:no_dense,runlocal` is the tiny network without dense completion).
    """
    names = [a.strip() for a in (arg or "").split(",") if a.strip()]
    unknown = [n for n in names if n not in VARIANTS + ABLATIONS]
    if unknown:
        raise ValueError(
            f"unknown config variant(s) {unknown}; expected from {VARIANTS + ABLATIONS}"
        )
    if "depth" in names and "rgbd" in names:
        raise ValueError(f"config variants 'depth' and 'rgbd' exclude each other, got {arg!r}")
    if "depth" in names:
        c.model.use_rgb, c.model.feature_dim = False, 128
    if "rgbd" in names:
        c.model.use_rgb, c.model.feature_dim = True, 256
    if "runlocal" in names:
        _runlocal(c)
    for name in names:
        if name in ABLATIONS:
            c.model = _model_dict(ablation_config(model_config(c), name))
    return c
