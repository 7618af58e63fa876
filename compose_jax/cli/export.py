"""Export a trained checkpoint as a folder that loads without the training run.

    bin/export --workdir runs/long [--step STEP] --out pretrained/NAME
               [--dtype float32|bfloat16] [--max_file_mb MB] [--dinov2_weights PATH]

Writes OUT/model.safetensors (parameters and BatchNorm statistics; no optimiser state; with
--max_file_mb, shards OUT/model-0000K-of-0000N.safetensors) and
OUT/config.json (the network, the evaluation settings, the source run and the file's sha256);
docs/pretrained.md describes them. `bin/predict --model OUT` and `bin/evaluate --model OUT`
load the folder. Exit status: 0 with a one-line summary; 2 with a one-line "error: ..." on
stderr for a missing or unreadable checkpoint.
"""

import functools
import logging
import sys

from absl import app, flags

from compose_jax.cli import prepare_process


@functools.cache
def _define_flags() -> None:
    """This command's flags, defined on first call (see `compose_jax.cli`)."""
    global _WORKDIR, _STEP, _OUT, _DTYPE, _DINOV2, _MAX_MB
    _WORKDIR = flags.DEFINE_string("workdir", None, "training folder with checkpoints/")
    _STEP = flags.DEFINE_integer("step", None, "checkpoint step (default: newest)")
    flags.DEFINE_alias("checkpoint", "step")  # the name bin/evaluate and bin/predict use
    _OUT = flags.DEFINE_string("out", None, "export folder (model.safetensors, config.json)")
    _DTYPE = flags.DEFINE_enum(
        "dtype", "float32", ["float32", "bfloat16"],
        "stored dtype; bfloat16 halves the file and is lossy (loads back as float32)",
    )  # fmt: skip
    _DINOV2 = flags.DEFINE_string(
        "dinov2_weights", None, "RGB-D runs: the DINOv2 file, if it moved since training"
    )
    _MAX_MB = flags.DEFINE_float(
        "max_file_mb", None, "split the weights into files of at most this many MB (shards)"
    )
    flags.mark_flags_as_required(["workdir", "out"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.getLogger("absl").setLevel(logging.ERROR)  # Orbax's restore chatter

    from compose_jax.evaluators.scoring import one_line
    from compose_jax.inference.export import export_run

    prepare_process()  # the network is built (and its checkpoint restored) as for evaluation

    try:
        config = export_run(_WORKDIR.value, _OUT.value, step=_STEP.value, dtype=_DTYPE.value,
                            dinov2_weights=_DINOV2.value, max_file_mb=_MAX_MB.value)  # fmt: skip
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    w = config["weights"]
    files = f"sha256 {w['sha256']}" if "sha256" in w else f"{len(w['files'])} files"
    print(f"wrote {_OUT.value}: step {config['source']['step']}, {w['tensors']} tensors, "
          f"{w['values']:,} values, {w['bytes'] / 1e6:.2f} MB {w['dtype']}, {files}")  # fmt: skip
    return 0


def run() -> None:
    """Entry point of `compose-export` (and `bin/export`)."""
    _define_flags()
    app.run(lambda argv: sys.exit(main(argv)))


if __name__ == "__main__":
    run()
