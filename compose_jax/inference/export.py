"""Exported weights: a trained run as a folder of two files that loads without the checkpoint.

    DIR/model.safetensors   the network's trainable parameters and BatchNorm statistics, one
                            tensor per NNX state path ("backbone.fp.0.mlp.linears.0.kernel")
    DIR/config.json         the network config, the evaluation settings, where it came from
                            and the sha256 of model.safetensors

    export_run("runs/long", "pretrained/compose_procedural")            # bin/export
    model, config, step = load_pretrained("pretrained/compose_procedural")

No optimiser state, step counter or data-iterator position is stored. A frozen DINOv2
(`model.image_encoder="dinov2"`) is not copied: config.json keeps its sha256
(`model.dinov2_sha256`) and loading needs the user's weights file, verified against it.
The file format is Hugging Face's safetensors (https://github.com/huggingface/safetensors).
docs/pretrained.md describes the format.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import subprocess
from typing import Any

import numpy as np

FORMAT = "compose-jax-pretrained"
FORMAT_VERSION = 1
WEIGHTS_FILE, CONFIG_FILE = "model.safetensors", "config.json"
DTYPES = ("float32", "bfloat16")

__all__ = [
    "CONFIG_FILE",
    "DTYPES",
    "FORMAT_VERSION",
    "WEIGHTS_FILE",
    "export_model",
    "export_run",
    "flat_weights",
    "load_pretrained",
    "read_pretrained_config",
]


def _split(model) -> tuple:
    """(graphdef, params, frozen, rest) of a ComPose model: what `train.state` splits."""
    from flax import nnx

    from compose_jax.models import FrozenParam

    return nnx.split(model, nnx.Param, FrozenParam, ...)


def flat_weights(model) -> dict[str, np.ndarray]:
    """{dotted NNX state path: host array} of the trainable parameters and every other stored
    variable (BatchNorm statistics) of `model`; frozen weights (`FrozenParam`) are left out.

    Raises:
      ValueError: a path element holding "." (the keys would be ambiguous) or a variable that
        is not a numeric array (e.g. an RNG key), naming its path.
    """
    from flax import nnx

    _, params, _, rest = _split(model)
    out: dict[str, np.ndarray] = {}
    for state in (params, rest):
        for path, var in nnx.to_flat_state(state):
            key = ".".join(str(p) for p in path)
            if any("." in str(p) for p in path):
                raise ValueError(f"state path {path} holds '.': it cannot be a flat key")
            value = np.asarray(var.get_value())
            if value.dtype.kind not in "fiub":
                raise ValueError(f"variable {key} has dtype {value.dtype}: not exportable")
            out[key] = value
    return out


def _bfloat16():
    import jax.numpy as jnp

    return jnp.bfloat16  # numpy's dtype from ml_dtypes (a jax dependency)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _commit() -> dict[str, Any]:
    """The git commit of the code doing the export (runs do not record one), or None."""
    here = os.path.dirname(os.path.abspath(__file__))

    def git(*args):
        proc = subprocess.run(["git", "-C", here, *args], capture_output=True, text=True,
                              timeout=30, check=False)  # fmt: skip
        return proc.stdout.strip() if proc.returncode == 0 else None

    try:
        head = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no")) if head else None
    except (OSError, subprocess.SubprocessError):
        head = dirty = None
    return {"commit": head, "dirty": dirty}


def _write_atomic(path: str, data: bytes) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def export_run(workdir: str, out_dir: str, *, step: int | None = None,
               dtype: str = "float32", dinov2_weights: str | None = None) -> dict[str, Any]:  # fmt: skip
    """Writes `out_dir/model.safetensors` and `out_dir/config.json` of `workdir` at `step`.

    Args:
      workdir: training folder (`checkpoints/` inside).
      out_dir: the export folder (created; the two files in it are replaced).
      step: checkpoint step; default the newest that reads and verifies.
      dtype: "float32" (exact) or "bfloat16" (floating tensors rounded to bfloat16: lossy,
        half the size; loading casts them back to float32).
      dinov2_weights: where the run's DINOv2 file is now, if it has moved (RGB-D runs).

    Returns:
      the config.json dict.

    Raises:
      FileNotFoundError / ValueError: as `open_run`; a `dtype` not in DTYPES.
    """
    from compose_jax.inference.runs import open_run

    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    return export_model(
        open_run(workdir, step, dinov2_weights=dinov2_weights), out_dir, dtype=dtype
    )


def export_model(run, out_dir: str, *, dtype: str = "float32") -> dict[str, Any]:
    """`export_run` of a `Run` already open (`open_run`): writes the two files of `out_dir`
    and returns the config.json dict."""
    from safetensors.numpy import save

    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    tensors = flat_weights(run.model)
    if dtype == "bfloat16":
        tensors = {k: v.astype(_bfloat16()) if v.dtype.kind == "f" else v
                   for k, v in tensors.items()}  # fmt: skip
    model = _exported_model_section(run.config)
    metadata = {"format": FORMAT, "format_version": str(FORMAT_VERSION),
                "model": json.dumps(model, sort_keys=True)}  # fmt: skip
    blob = save(tensors, metadata=metadata)
    config = _config_json(run, blob, tensors, dtype)
    os.makedirs(out_dir, exist_ok=True)
    _write_atomic(os.path.join(out_dir, WEIGHTS_FILE), blob)
    text = json.dumps(config, indent=1, sort_keys=True, allow_nan=False) + "\n"
    _write_atomic(os.path.join(out_dir, CONFIG_FILE), text.encode())
    return config


def _exported_model_section(run_config) -> dict[str, Any]:
    """The run's `model` section as exported: every field, `dinov2_weights` emptied (a path of
    the exporting machine; `dinov2_sha256` identifies the file)."""
    model = json.loads(run_config.to_json())["model"]
    model["dinov2_weights"] = ""
    return model


def _config_json(run, blob: bytes, tensors: dict, dtype: str) -> dict[str, Any]:
    from compose_jax.data import categories_of
    from compose_jax.inference.evaluate import dataset_preset

    cfg = json.loads(run.config.to_json())
    model = _exported_model_section(run.config)
    dataset = cfg["data"]["dataset"]
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": model,
        "data": cfg["data"],
        "seed": cfg.get("seed", 0),
        # what bin/evaluate applies to this network by default (docs/nocs_eval.md)
        "evaluation": {
            "dataset": dataset,
            "categories": list(categories_of(dataset)),
            "symmetric_categories": list(cfg["data"].get("symmetric_categories", [])),
            "preset": dataset_preset(dataset),
            "iou": "legacy",
            "tie_order": "stable",
        },
        "source": {
            "workdir": run.workdir,
            "step": int(run.step),
            **_commit(),
            "exported_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        },
        "weights": {
            "file": WEIGHTS_FILE,
            "sha256": _sha256(blob),
            "bytes": len(blob),
            "dtype": dtype,
            "tensors": len(tensors),
            "values": int(sum(v.size for v in tensors.values())),
        },
    }


def _fail(folder: str, message: str) -> ValueError:
    return ValueError(f"pretrained model {folder!r}: {message}")


def read_pretrained_config(folder: str) -> dict[str, Any]:
    """The config.json dict of an export folder, checked for its format and sections (the
    weights are not read).

    Raises:
      FileNotFoundError: no such folder, or no config.json / model.safetensors in it.
      ValueError: config.json is not JSON, not this format or version, or lacks a section.
    """
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"no pretrained model folder {folder!r}")
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        if not os.path.isfile(os.path.join(folder, name)):
            raise FileNotFoundError(f"{folder!r} holds no {name} (export one: bin/export)")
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
                            ("weights", ("sha256", "dtype"))):  # fmt: skip
        value = config.get(section)
        if not isinstance(value, dict) or any(k not in value for k in fields):
            raise _fail(folder, f"{CONFIG_FILE} lacks the section {section!r} with {fields}")
    if config["weights"]["dtype"] not in DTYPES:
        raise _fail(folder, f"weights.dtype {config['weights']['dtype']!r} not in {DTYPES}")
    return config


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
    from safetensors.numpy import load_file

    from compose_jax.models import create_model
    from compose_jax.train import model_config

    config = read_pretrained_config(folder)
    path = os.path.join(folder, WEIGHTS_FILE)
    with open(path, "rb") as f:
        got = _sha256(f.read())
    want = config["weights"]["sha256"]
    if got != want:
        raise _fail(folder, f"{WEIGHTS_FILE} has sha256 {got}, but {CONFIG_FILE} records "
                            f"{want}: the file is damaged or not this model's")  # fmt: skip
    run_config = pretrained_run_config(config)
    _with_dinov2(folder, run_config, dinov2_weights)
    try:
        model = create_model(model_config(run_config), nnx.Rngs(run_config.seed))
        tensors = load_file(path)  # the numpy reader of bytes has no bfloat16
    except Exception as e:  # a bad config field, an unreadable safetensors header
        from compose_jax.evaluators.scoring import one_line

        raise _fail(folder, f"{type(e).__name__}: {one_line(e, 400)}") from e
    graphdef, params, frozen, rest = _split(model)
    _fill(folder, (params, rest), tensors, stored_dtype=config["weights"]["dtype"])
    _same_network(folder, config["model"], path)
    model = nnx.merge(graphdef, params, frozen, rest)
    model.eval()
    return model, run_config, int(config["source"]["step"])


def _same_network(folder: str, model: dict, path: str) -> None:
    """config.json's `model` section is the one exported (kept in the checksummed file's
    header): a field that changes no shape (e.g. num_keypoints) would change the outputs."""
    from safetensors import safe_open

    with safe_open(path, "numpy") as f:
        exported = json.loads((f.metadata() or {}).get("model", "null"))
    if not isinstance(exported, dict):
        raise _fail(folder, f"{WEIGHTS_FILE} does not record the network it was exported with")
    for key in sorted(set(exported) | set(model)):
        if key != "dinov2_weights" and exported.get(key) != model.get(key):
            raise _fail(folder, f"{CONFIG_FILE} has model.{key}={model.get(key)!r}, but the "
                                f"weights were exported with {exported.get(key)!r}")  # fmt: skip


def _fill(folder: str, states: tuple, tensors: dict[str, np.ndarray], *, stored_dtype: str):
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
            problems.append(f"{WEIGHTS_FILE} holds {key} with shape {tensors[key].shape}, which "
                            f"the network of {CONFIG_FILE} does not have")  # fmt: skip
        elif key not in tensors:
            problems.append(f"{WEIGHTS_FILE} lacks {key}, shape {net_shape} in the network of "
                            f"{CONFIG_FILE}")  # fmt: skip
        elif tensors[key].shape != net_shape:
            problems.append(f"{key} has shape {tensors[key].shape} in {WEIGHTS_FILE} but "
                            f"{net_shape} in the network of {CONFIG_FILE}")  # fmt: skip
        else:
            dtype = np.dtype(net.get_value().dtype)
            allowed = {dtype} | ({np.dtype(_bfloat16())} if stored_dtype == "bfloat16"
                                 and dtype.kind == "f" else set())  # fmt: skip
            if tensors[key].dtype not in allowed:
                problems.append(f"{key} has dtype {tensors[key].dtype} in {WEIGHTS_FILE} but "
                                f"{dtype} in the network of {CONFIG_FILE}")  # fmt: skip
    if problems:
        more = f" (and {len(problems) - 1} more mismatches)" if len(problems) > 1 else ""
        raise _fail(folder, problems[0] + more)
    import jax.numpy as jnp

    for key, var in variables.items():
        var.set_value(jnp.asarray(np.asarray(tensors[key]).astype(var.get_value().dtype)))
