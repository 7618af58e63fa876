"""Validation of a run config (`validate_config` and its parts), raising `ConfigError`.

Split from `compose_jax.train.config`, which builds the config tree and re-exports these names;
every check runs before anything is built or written and names the first bad key.
"""

from __future__ import annotations

import math
import numbers

import ml_collections

from compose_jax.data.clutter import Clutter
from compose_jax.data.mixture import split_batch
from compose_jax.data.sample import INPUT_CLOUDS
from compose_jax.data.shapes import SHAPE_FAMILIES
from compose_jax.models import ComPoseConfig, canonical_image_encoder
from compose_jax.train.config import DATASETS, FILL_HOLES, LOSS_DEFAULTS, model_config

__all__ = [
    "ConfigError",
    "validate_config",
    "validate_data_sources",
    "validate_image_encoder",
    "validate_input_cloud",
    "validate_loss",
    "validate_optim",
]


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


def validate_optim(config: ml_collections.ConfigDict) -> None:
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
    if d.dataset not in DATASETS:
        raise ConfigError(
            f"config.data.dataset must be one of {', '.join(DATASETS)}; got {d.dataset!r}"
        )
    validate_data_sources(d)
    try:
        Clutter.from_mapping(d.get("clutter", {}))
    except ValueError as err:
        raise ConfigError(f"config.data.clutter.{err}") from err
    validate_input_cloud(config)
    family = d.get("shape_family", "base")
    if family not in SHAPE_FAMILIES:
        raise ConfigError(
            f"config.data.shape_family must be one of {SHAPE_FAMILIES}, got {family!r}"
        )
    validate_optim(config)
    validate_loss(config)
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
        mcfg = model_config(config)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"config.model: {err}") from err
    validate_image_encoder(mcfg)


def validate_image_encoder(mcfg: ComPoseConfig) -> None:
    """An RGB-D network with the frozen DINOv2 names weights that exist and are
    `dinov2_variant` (read from their config.json or file name; the weights are not loaded)."""
    if not mcfg.use_rgb or canonical_image_encoder(mcfg.image_encoder) != "dinov2":
        return
    from compose_jax.models import dinov2_encoder

    if not mcfg.dinov2_weights:
        raise ConfigError(
            "config.model.dinov2_weights is empty: "
            + dinov2_encoder.missing_weights_message(mcfg.dinov2_variant)
        )
    try:
        dinov2_encoder.check_weights_file(mcfg.dinov2_weights, mcfg.dinov2_variant)
    except ValueError as err:
        raise ConfigError(f"config.model.dinov2_weights: {err}") from err


def validate_data_sources(d: ml_collections.ConfigDict) -> None:
    """`data.sources`, `data.ratios`, `data.roots`, `data.fill_holes` (absent keys: a config
    written before they existed, read as one source, data.root and no hole filling)."""
    sources, ratios = tuple(d.get("sources", ()) or ()), tuple(d.get("ratios", ()) or ())
    bad = [s for s in sources if s not in DATASETS]
    if bad:
        raise ConfigError(f"config.data.sources: unknown source(s) {bad}; known: {DATASETS}")
    if len(set(sources)) != len(sources):
        raise ConfigError(f"config.data.sources: a source is named twice in {sources}")
    if "housecat6d" in sources + (d.dataset,) and len(set(sources + (d.dataset,))) > 1:
        raise ConfigError(
            f"config.data.sources={sources} with data.dataset={d.dataset!r}: HouseCat6D (10 "
            "categories) cannot be mixed with the NOCS-category data sets"
        )
    if len(ratios) != len(sources) and not (len(sources) <= 1 and not ratios):
        raise ConfigError(
            f"config.data.ratios must give one number per source of data.sources={sources}, "
            f"got {ratios}"
        )
    for name, r in zip(sources, ratios):
        _check_number(f"data.ratios[{name}]", r, low=0, low_open=True)
    if len(sources) > 1:
        try:
            split_batch(d.batch_size, ratios)
        except ValueError as err:
            raise ConfigError(f"config.data.batch_size / data.ratios: {err}") from err
    roots = dict(d.get("roots", {}) or {})
    unknown = sorted(set(roots) - set(DATASETS[1:]))
    if unknown:
        raise ConfigError(f"config.data.roots has unknown keys {unknown}; known: {DATASETS[1:]}")
    for name, root in roots.items():
        if not isinstance(root, str):
            raise ConfigError(f"config.data.roots.{name} must be a folder name, got {root!r}")
    fill = d.get("fill_holes", "off")
    if not isinstance(fill, bool) and fill not in FILL_HOLES:
        raise ConfigError(f"config.data.fill_holes must be one of {FILL_HOLES}, got {fill!r}")


def validate_input_cloud(config: ml_collections.ConfigDict) -> None:
    """`data.input_cloud`: "partial" or "complete"; the oracle ("complete") is depth-only and
    needs object surfaces (procedural or NOCS-layout data). Absent (older configs): "partial"."""
    d = config.data
    cloud = d.get("input_cloud", "partial")
    if cloud not in INPUT_CLOUDS:
        raise ConfigError(f"config.data.input_cloud must be one of {INPUT_CLOUDS}, got {cloud!r}")
    if cloud != "complete":
        return
    if config.model.get("use_rgb", False):
        raise ConfigError(
            "config.data.input_cloud='complete' (the complete-input oracle) is depth-only: its "
            "hidden points have no pixel, so no RGB-D `choose` index exists; set "
            "config.model.use_rgb=False (the `depth` variant)"
        )
    used = tuple(d.get("sources", ()) or ()) + (d.dataset,)
    if "housecat6d" in used:
        raise ConfigError(
            "config.data.input_cloud='complete' needs object surfaces: the procedural or "
            f"NOCS-layout data (camera25, real275), got data.dataset={d.dataset!r}, "
            f"data.sources={tuple(d.get('sources', ()) or ())}"
        )


def validate_loss(config: ml_collections.ConfigDict) -> None:
    """`config.loss`: four finite non-negative weights, a positive Chamfer factor and score
    temperature, and no unknown key (ConfigDict itself keeps `squared_chamfer` a bool)."""
    loss = config.get("loss")
    if loss is None:
        raise ConfigError("config has no `loss` section (start from base_config())")
    unknown = sorted(set(loss) - set(LOSS_DEFAULTS))
    if unknown:
        raise ConfigError(f"config.loss has unknown keys {unknown}; known: {sorted(LOSS_DEFAULTS)}")
    weights = tuple(loss.weights)
    if len(weights) != 4:
        raise ConfigError(
            f"config.loss.weights must be 4 numbers (com, score, corr, geo), got {weights!r}"
        )
    for name, w in zip(("com", "score", "corr", "geo"), weights):
        _check_number(f"loss.weights[{name}]", w, low=0)
    _check_number("loss.chamfer_factor", loss.chamfer_factor, low=0, low_open=True)
    _check_number("loss.score_temperature", loss.score_temperature, low=0, low_open=True)
