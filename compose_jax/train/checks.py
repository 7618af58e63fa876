"""The checks of a run that need no device and write nothing (`check_run`): the config values,
the workdir (a folder or creatable; the same network as a run already in it, DINOv2 weights
included) and `train.restore_step`."""

from __future__ import annotations

import dataclasses
import json
import logging
import os

import ml_collections

from compose_jax.checkpoint import checkpoint_dir, stored_config
from compose_jax.models import ComPoseConfig, canonical_image_encoder
from compose_jax.models.config import READOUT_FIELDS
from compose_jax.train.config import ConfigError, upgrade_config_dict, validate_config

__all__ = ["check_run"]

log = logging.getLogger("compose_jax.train")


def _json_config(config: ml_collections.ConfigDict) -> dict:
    return json.loads(config.to_json())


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


# model fields that name the frozen weights rather than shape the network: the file may move
# (dinov2_weights), and its identity, dinov2_sha256, is compared on its own
_WEIGHTS_IDENTITY = ("dinov2_weights", "dinov2_sha256")


def _uses_dinov2(model: dict) -> bool:
    return bool(model.get("use_rgb")) and (
        canonical_image_encoder(model.get("image_encoder", "")) == "dinov2"
    )


def _dinov2_sha(model: dict) -> str | None:
    """The sha256 of the DINOv2 weights file a model dict names (None without DINOv2); one given
    in the dict (dinov2_sha256) must be the file's."""
    if not _uses_dinov2(model):
        return None
    from compose_jax.models import dinov2_encoder

    path = model["dinov2_weights"]
    try:
        sha = dinov2_encoder.cached_weights_sha256(path)
    except ValueError as err:
        raise ConfigError(f"config.model.dinov2_weights: {err}") from err
    given = model.get("dinov2_sha256") or ""
    if given and given != sha:
        raise ConfigError(
            f"config.model.dinov2_sha256={given} but the DINOv2 weights {path!r} have sha256 "
            f"{sha}: not the file the setting names"
        )
    return sha


def _with_weights_identity(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """A copy of `config` whose DINOv2 weights path is absolute and whose dinov2_sha256 is the
    file's (what config.json and the checkpoints record); `config` itself when no DINOv2."""
    sha = _dinov2_sha(dict(config.model))
    if sha is None:
        return config
    config = config.copy_and_resolve_references()
    config.model.dinov2_weights = os.path.abspath(config.model.dinov2_weights)
    config.model.dinov2_sha256 = sha
    return config


def _canonical_model(model: dict) -> dict:
    out = {k: v for k, v in model.items() if k not in _WEIGHTS_IDENTITY}
    if "image_encoder" in out:  # "cnn" (runs before the rename) is "small_cnn"
        out["image_encoder"] = canonical_image_encoder(out["image_encoder"])
    return out


def _saved_config(workdir: str) -> tuple[dict, str | None] | None:
    """The config of the run already in `workdir`, upgraded, and where it came from: None for
    config.json; "checkpoint step N" when config.json is missing or unreadable and the newest
    checkpoint's own config item is used instead. None when the workdir holds no run."""
    path = os.path.join(workdir, "config.json")
    error = None
    if os.path.exists(path):
        try:
            with open(path) as f:
                return upgrade_config_dict(json.load(f)), None
        except (OSError, ValueError, AttributeError) as err:
            error = " ".join(str(err).split()) or type(err).__name__
    found = stored_config(checkpoint_dir(workdir))
    if found is None:
        if error is not None:
            raise ConfigError(
                f"{path} is unreadable ({error}) and no checkpoint in {checkpoint_dir(workdir)} "
                "holds a readable config: repair config.json, delete it to start a new run "
                "here, or use another --workdir"
            )
        return None
    step, stored = found
    if error is not None:
        log.warning(
            "%s is unreadable (%s); the checkpoints still hold the run's config: comparing with "
            "that of checkpoint step %d and resuming (config.json is rewritten once it restores)",
            path,
            error,
            step,
        )
    return upgrade_config_dict(stored), f"checkpoint step {step}"


def _check_same_model(config_dict: dict, workdir: str) -> None:
    """A workdir holds one network: a changed model (or optimiser-state layout) is an error, and
    so are DINOv2 weights other than those the run was trained with (sha256). The run's network
    is config.json's, or the newest checkpoint's when config.json is missing or unreadable."""
    found = _saved_config(workdir)
    if found is None:
        return
    saved, source = found
    old, new = _canonical_model(saved.get("model", {})), _canonical_model(config_dict["model"])
    # a field the saved run did not know yet (or one since removed) counts at its default
    defaults = _canonical_model(json.loads(json.dumps(dataclasses.asdict(ComPoseConfig()))))

    def change(name, was, now):
        if source is None:
            return f"{name}: {was!r} -> {now!r}"
        return f"{name}: {was!r} in {source}, {now!r} requested"

    diff = [
        change(f"model.{k}", old.get(k, defaults.get(k)), new.get(k, defaults.get(k)))
        for k in sorted(set(old) | set(new))
        if k not in READOUT_FIELDS and old.get(k, defaults.get(k)) != new.get(k, defaults.get(k))
    ]
    o_old, o_new = _optim_structure(saved.get("optim", {})), _optim_structure(config_dict["optim"])
    diff += [change(f"optim {k}", o_old[k], o_new[k]) for k in o_old if o_old[k] != o_new[k]]
    if diff:
        shown = ", ".join(diff[:4]) + (f" and {len(diff) - 4} more" if len(diff) > 4 else "")
        where = "config.json" if source is None else f"the config stored in {source}"
        raise ConfigError(
            f"workdir {workdir!r} holds a run of a different network ({shown}); "
            f"use a new --workdir, or the settings of {where} to resume it"
        )
    trained_with = saved.get("model", {}).get("dinov2_sha256") or ""
    if trained_with and _uses_dinov2(config_dict["model"]):
        sha = _dinov2_sha(config_dict["model"])
        if sha != trained_with:
            raise ConfigError(
                f"workdir {workdir!r} was trained with DINOv2 weights of sha256 {trained_with}, "
                f"but config.model.dinov2_weights={config_dict['model']['dinov2_weights']!r} has "
                f"sha256 {sha}: point it at the file the run used ({source or 'config.json'})"
            )


def _check_restore_step(step: int, workdir: str) -> None:
    if step < 0:
        return
    directory = checkpoint_dir(workdir)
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
    _dinov2_sha(dict(config.model))
    _check_same_model(_json_config(config), workdir)
    _check_restore_step(int(config.train.get("restore_step", -1)), workdir)
