"""Exported weights: a trained run as a folder that loads without the checkpoint.

    DIR/model.safetensors   the network's trainable parameters and BatchNorm statistics, one
                            tensor per NNX state path ("backbone.fp.0.mlp.linears.0.kernel");
                            with `max_file_mb`, shards model-00001-of-0000N.safetensors
    DIR/config.json         the network config, the evaluation settings, where it came from
                            and the sha256 of each weights file

    export_run("runs/long", "pretrained/compose_procedural")            # bin/export
    model, config, step = pretrained.load_pretrained("pretrained/compose_procedural")

No optimiser state, step counter or data-iterator position is stored. A frozen DINOv2
(`model.image_encoder="dinov2"`) is not copied: config.json keeps its sha256
(`model.dinov2_sha256`) and loading needs the user's weights file, verified against it.
The file format is Hugging Face's safetensors (https://github.com/huggingface/safetensors).
docs/pretrained.md describes the format.
"""

from __future__ import annotations

import datetime
import glob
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
]


def split_state(model) -> tuple:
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

    _, params, _, rest = split_state(model)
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


def bfloat16():
    import jax.numpy as jnp

    return jnp.bfloat16  # numpy's dtype from ml_dtypes (a jax dependency)


def sha256_of(data: bytes) -> str:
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


def export_run(workdir: str, out_dir: str, *, step: int | None = None, dtype: str = "float32",
               dinov2_weights: str | None = None, max_file_mb: float | None = None) -> dict[str, Any]:  # fmt: skip
    """Writes `out_dir/model.safetensors` and `out_dir/config.json` of `workdir` at `step`.

    Args:
      workdir: training folder (`checkpoints/` inside).
      out_dir: the export folder (created; the files of an earlier export in it are replaced).
      step: checkpoint step; default the newest that reads and verifies.
      dtype: "float32" (exact) or "bfloat16" (floating tensors rounded to bfloat16: lossy,
        half the size; loading casts them back to float32).
      dinov2_weights: where the run's DINOv2 file is now, if it has moved (RGB-D runs).
      max_file_mb: split the tensors over several files of at most this many MB each (a
        tensor larger than that gets a file of its own); None: one model.safetensors.

    Returns:
      the config.json dict.

    Raises:
      FileNotFoundError / ValueError: as `open_run`; a `dtype` not in DTYPES, a
        `max_file_mb` that is not positive.
    """
    from compose_jax.inference.runs import open_run

    _check_options(dtype, max_file_mb)
    run = open_run(workdir, step, dinov2_weights=dinov2_weights)
    return export_model(run, out_dir, dtype=dtype, max_file_mb=max_file_mb)


def _check_options(dtype: str, max_file_mb: float | None) -> None:
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    if max_file_mb is not None and not max_file_mb > 0:
        raise ValueError(f"max_file_mb must be > 0 (or None for one file), got {max_file_mb!r}")


def export_model(run, out_dir: str, *, dtype: str = "float32",
                 max_file_mb: float | None = None) -> dict[str, Any]:  # fmt: skip
    """`export_run` of a `Run` already open (`open_run`): writes the files of `out_dir` and
    returns the config.json dict."""
    from safetensors.numpy import save

    _check_options(dtype, max_file_mb)
    tensors = flat_weights(run.model)
    if dtype == "bfloat16":
        tensors = {k: v.astype(bfloat16()) if v.dtype.kind == "f" else v
                   for k, v in tensors.items()}  # fmt: skip
    model = _exported_model_section(run.config)
    metadata = {"format": FORMAT, "format_version": str(FORMAT_VERSION),
                "model": json.dumps(model, sort_keys=True)}  # fmt: skip
    parts = _shards(tensors, None if max_file_mb is None else max_file_mb * 1e6)
    blobs = {_shard_name(i, len(parts)): save(part, metadata=metadata)
             for i, part in enumerate(parts)}  # fmt: skip
    config = _config_json(run, blobs, tensors, dtype)
    os.makedirs(out_dir, exist_ok=True)
    for stale in glob.glob(os.path.join(out_dir, "model*.safetensors")):
        if os.path.basename(stale) not in blobs:  # an earlier export's other file layout
            os.remove(stale)
    for name, blob in blobs.items():
        _write_atomic(os.path.join(out_dir, name), blob)
    text = json.dumps(config, indent=1, sort_keys=True, allow_nan=False) + "\n"
    _write_atomic(os.path.join(out_dir, CONFIG_FILE), text.encode())
    return config


def _shards(tensors: dict[str, np.ndarray], max_bytes: float | None) -> list[dict]:
    """The tensors in key order, cut into consecutive groups of at most `max_bytes` of data."""
    parts: list[dict] = [{}]
    size = 0
    for key in sorted(tensors):
        nbytes = tensors[key].nbytes
        if max_bytes is not None and parts[-1] and size + nbytes > max_bytes:
            parts.append({})
            size = 0
        parts[-1][key] = tensors[key]
        size += nbytes
    return parts


def _shard_name(index: int, count: int) -> str:
    """model.safetensors, or Hugging Face's shard names model-00001-of-00003.safetensors."""
    return WEIGHTS_FILE if count == 1 else f"model-{index + 1:05d}-of-{count:05d}.safetensors"


def _exported_model_section(run_config) -> dict[str, Any]:
    """The run's `model` section as exported: every field, `dinov2_weights` emptied (a path of
    the exporting machine; `dinov2_sha256` identifies the file)."""
    model = json.loads(run_config.to_json())["model"]
    model["dinov2_weights"] = ""
    return model


def _config_json(run, blobs: dict[str, bytes], tensors: dict, dtype: str) -> dict[str, Any]:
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
            **_files_entry(blobs),
            "bytes": sum(len(b) for b in blobs.values()),
            "dtype": dtype,
            "tensors": len(tensors),
            "values": int(sum(v.size for v in tensors.values())),
        },
    }


def _files_entry(blobs: dict[str, bytes]) -> dict[str, Any]:
    """`file` and `sha256` of a single weights file, or `files`: [{file, sha256, bytes}]."""
    files = [{"file": n, "sha256": sha256_of(b), "bytes": len(b)} for n, b in blobs.items()]
    if len(files) == 1:
        return {"file": files[0]["file"], "sha256": files[0]["sha256"]}
    return {"files": files}
