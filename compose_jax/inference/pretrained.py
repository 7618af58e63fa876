"""Loading exported weights (written by `compose_jax.inference.export`, docs/pretrained.md).

    model, config, step = load_pretrained("pretrained/compose_procedural")
    run = compose_jax.inference.open_pretrained(DIR)        # the same Run as open_run

Every weights file is checked against the sha256 in config.json, and config.json's network
against the file (keys, shapes, dtypes, and the model section recorded in the file's header);
each failure is one ValueError line naming the folder.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from compose_jax.inference.export import (
    CONFIG_FILE,
    DTYPES,
    FORMAT,
    FORMAT_VERSION,
    bfloat16,
    sha256_of,
    split_state,
)

__all__ = ["load_pretrained", "pretrained_run_config", "read_pretrained_config", "weight_files"]


def _fail(folder: str, message: str) -> ValueError:
    return ValueError(f"pretrained model {folder!r}: {message}")


def read_pretrained_config(folder: str) -> dict[str, Any]:
    """The config.json dict of an export folder, checked for its format and sections (the
    weights are not read).

    Raises:
      FileNotFoundError: no such folder, or no config.json / weights file in it.
      ValueError: config.json is not JSON, not this format or version, or lacks a section.
    """
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"no pretrained model folder {folder!r}")
    if not os.path.isfile(os.path.join(folder, CONFIG_FILE)):
        raise FileNotFoundError(f"{folder!r} holds no {CONFIG_FILE} (export one: bin/export)")
    try:
        with open(os.path.join(folder, CONFIG_FILE)) as f:
            config = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _fail(folder, f"{CONFIG_FILE} does not read as JSON: {e}") from e
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        got = config.get("format") if isinstance(config, dict) else type(config).__name__
        raise _fail(folder, f"{CONFIG_FILE} has format {got!r}, expected {FORMAT!r}")
    if config.get("format_version") != FORMAT_VERSION:
        raise _fail(folder, f"{CONFIG_FILE} has format_version {config.get('format_version')!r};"
                            f" this version of compose_jax reads {FORMAT_VERSION}")  # fmt: skip
    for section, fields in (("model", ()), ("data", ("dataset",)), ("source", ("step",)),
                            ("weights", ("dtype",))):  # fmt: skip
        value = config.get(section)
        if not isinstance(value, dict) or any(k not in value for k in fields):
            raise _fail(folder, f"{CONFIG_FILE} lacks the section {section!r} with {fields}")
    if config["weights"]["dtype"] not in DTYPES:
        raise _fail(folder, f"weights.dtype {config['weights']['dtype']!r} not in {DTYPES}")
    for name, _ in weight_files(folder, config["weights"]):
        if not os.path.isfile(os.path.join(folder, name)):
            raise FileNotFoundError(f"{folder!r} holds no {name} (export one: bin/export)")
    return config


def weight_files(folder: str, weights: dict) -> list[tuple[str, str]]:
    """[(file name, sha256)] of config.json's `weights` section: `files` (a sharded export) or
    the single `file` / `sha256`."""
    files = weights.get("files") or [{"file": weights.get("file"), "sha256": weights.get("sha256")}]
    out = []
    for entry in files:
        name, sha = (entry.get("file"), entry.get("sha256")) if isinstance(entry, dict) else (0, 0)
        if not isinstance(name, str) or not isinstance(sha, str) or os.path.basename(name) != name:
            raise _fail(folder, f"{CONFIG_FILE}: weights entry {entry!r} needs a file name and a "
                                "sha256")  # fmt: skip
        out.append((name, sha))
    return out


def pretrained_run_config(config: dict):
    """The run ConfigDict (sections model, data, loss defaults, seed) of a config.json dict, in
    the layout `open_run` gives, so evaluation and prediction read it the same way."""
    import ml_collections

    from compose_jax.train import to_tuples, upgrade_config_dict

    run = {"model": config["model"], "data": config["data"], "seed": config.get("seed", 0)}
    out = ml_collections.ConfigDict(upgrade_config_dict(run))
    out.data.symmetric_categories = to_tuples(out.data.get("symmetric_categories", ()))
    return out


def _with_dinov2(folder: str, run_config, dinov2_weights: str | None) -> None:
    """Points the run config at the user's DINOv2 file after checking it is the one the
    network was trained with (its sha256); no-op for a network without the frozen DINOv2."""
    from compose_jax.models import dinov2_encoder
    from compose_jax.train.checks import _uses_dinov2

    model = dict(run_config.model)
    if not _uses_dinov2(model):
        return
    want = model.get("dinov2_sha256") or ""
    if not dinov2_weights:
        raise _fail(folder, f"this network uses the frozen DINOv2 ({model['dinov2_variant']}, "
                            f"sha256 {want}), which is not stored: pass dinov2_weights=PATH "
                            "(--dinov2_weights PATH)")  # fmt: skip
    got = dinov2_encoder.cached_weights_sha256(dinov2_weights)
    if got != want:
        raise _fail(folder, f"--dinov2_weights {dinov2_weights!r} has sha256 {got}, but the "
                            f"network was trained with sha256 {want}")  # fmt: skip
    run_config.model.dinov2_weights = os.path.abspath(os.fspath(dinov2_weights))


def load_pretrained(folder: str, *, dinov2_weights: str | None = None):
    """The network of an export folder, in eval mode, with the config it was exported with.

    Args:
      folder: written by `export_run` (bin/export).
      dinov2_weights: the DINOv2 file of an RGB-D network with the frozen DINOv2 (required
        there; verified against config.json's model.dinov2_sha256).

    Returns:
      (model, run ConfigDict (see `pretrained_run_config`), the step it was exported from).

    Raises:
      FileNotFoundError: see `read_pretrained_config`.
      ValueError: one line naming the folder: model.safetensors is not the file config.json
        records (sha256), a missing / wrong DINOv2 file, or a config.json network whose
        variables differ from the file's (the key and both shapes or dtypes).
    """
    from flax import nnx

    from compose_jax.models import create_model
    from compose_jax.train import model_config

    config = read_pretrained_config(folder)
    paths = []
    for name, want in weight_files(folder, config["weights"]):
        paths.append(os.path.join(folder, name))
        with open(paths[-1], "rb") as f:
            got = sha256_of(f.read())
        if got != want:
            raise _fail(folder, f"{name} has sha256 {got}, but {CONFIG_FILE} records {want}: "
                                "the file is damaged or not this model's")  # fmt: skip
    run_config = pretrained_run_config(config)
    _with_dinov2(folder, run_config, dinov2_weights)
    try:
        model = create_model(model_config(run_config), nnx.Rngs(run_config.seed))
        tensors = _read_tensors(folder, paths)
    except Exception as e:  # a bad config field, an unreadable safetensors header
        from compose_jax.evaluators.scoring import one_line

        raise _fail(folder, f"{type(e).__name__}: {one_line(e, 400)}") from e
    graphdef, params, frozen, rest = split_state(model)
    source = os.path.basename(paths[0]) if len(paths) == 1 else "the weights files"
    _fill(folder, (params, rest), tensors, stored_dtype=config["weights"]["dtype"], source=source)
    _same_network(folder, config["model"], paths[0])
    model = nnx.merge(graphdef, params, frozen, rest)
    model.eval()
    return model, run_config, int(config["source"]["step"])


def _read_tensors(folder: str, paths: list[str]) -> dict[str, np.ndarray]:
    """Every tensor of the weights files (safetensors' file reader: its bytes reader has no
    bfloat16); a key held by two files is an error."""
    from safetensors.numpy import load_file

    tensors: dict[str, np.ndarray] = {}
    for path in paths:
        part = load_file(path)
        twice = sorted(set(part) & set(tensors))
        if twice:
            raise _fail(folder, f"{twice[0]} is in two weights files (one is {path!r})")
        tensors.update(part)
    return tensors


def _same_network(folder: str, model: dict, path: str) -> None:
    """config.json's `model` section is the one exported (kept in the checksummed file's
    header): a field that changes no shape (e.g. num_keypoints) would change the outputs.
    `READOUT_FIELDS` are exempt (and still validated as config values when the model is built)."""
    from safetensors import safe_open

    from compose_jax.models.config import READOUT_FIELDS

    with safe_open(path, "numpy") as f:
        exported = json.loads((f.metadata() or {}).get("model", "null"))
    if not isinstance(exported, dict):
        raise _fail(folder, f"{os.path.basename(path)} does not record the network it was "
                            "exported with")  # fmt: skip
    for key in sorted(set(exported) | set(model)):
        if key == "dinov2_weights" or key in READOUT_FIELDS:
            continue
        if exported.get(key) != model.get(key):
            raise _fail(folder, f"{CONFIG_FILE} has model.{key}={model.get(key)!r}, but the "
                                f"weights were exported with {exported.get(key)!r}")  # fmt: skip


def _fill(folder: str, states: tuple, tensors: dict[str, np.ndarray], *, stored_dtype: str,
          source: str):  # fmt: skip
    """Sets every variable of `states` (in place) from `tensors`, after checking that the keys,
    shapes and dtypes agree; the first disagreement is the ValueError (with the count)."""
    from flax import nnx

    variables = {".".join(str(p) for p in path): var
                 for state in states for path, var in nnx.to_flat_state(state)}  # fmt: skip
    problems = []
    for key in sorted(set(variables) | set(tensors)):
        net = variables.get(key)
        net_shape = None if net is None else tuple(net.get_value().shape)
        if net is None:
            problems.append(f"{source} holds {key} with shape {tensors[key].shape}, which "
                            f"the network of {CONFIG_FILE} does not have")  # fmt: skip
        elif key not in tensors:
            problems.append(f"{source} lacks {key}, shape {net_shape} in the network of "
                            f"{CONFIG_FILE}")  # fmt: skip
        elif tensors[key].shape != net_shape:
            problems.append(f"{key} has shape {tensors[key].shape} in {source} but "
                            f"{net_shape} in the network of {CONFIG_FILE}")  # fmt: skip
        else:
            dtype = np.dtype(net.get_value().dtype)
            allowed = {dtype} | ({np.dtype(bfloat16())} if stored_dtype == "bfloat16"
                                 and dtype.kind == "f" else set())  # fmt: skip
            if tensors[key].dtype not in allowed:
                problems.append(f"{key} has dtype {tensors[key].dtype} in {source} but "
                                f"{dtype} in the network of {CONFIG_FILE}")  # fmt: skip
    if problems:
        more = f" (and {len(problems) - 1} more mismatches)" if len(problems) > 1 else ""
        raise _fail(folder, problems[0] + more)
    import jax.numpy as jnp

    for key, var in variables.items():
        var.set_value(jnp.asarray(np.asarray(tensors[key]).astype(var.get_value().dtype)))
