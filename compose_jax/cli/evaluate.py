"""Score NOCS-format result pickles, or evaluate a trained checkpoint.

```
bin/evaluate --results DIR [--preset dpdn|nocs2019|spd|housecat6d] [--iou legacy|aabb]
             [--tie_order numpy|stable] [--json FILE] [--plot FILE.png]
bin/evaluate --workdir runs/demo [--config configs/default.py] [--checkpoint STEP]
             [--num_frames 100] [--occlusion 0.25] [--split test|clutter] [--out_dir DIR]
             [--speed]
bin/evaluate --model pretrained/NAME [--dinov2_weights FILE] [--num_frames 100] [--out_dir DIR]
             (an exported model, bin/export; results go to runs/eval_NAME unless --out_dir)
```
"""

import errno
import functools
import logging
import sys

from absl import app, flags
from ml_collections import config_flags

from compose_jax.cli import prepare_process


@functools.cache
def _define_flags() -> None:
    """This command's flags, defined on first call (see `compose_jax.cli`)."""
    global _RESULTS, _CONFIG, _WORKDIR, _STEP, _OUT, _FRAMES, _OCC, _BATCH
    global _EXAMPLES, _SPEED, _PRESET, _IOU, _TIES, _JSON, _PLOT, _MODEL, _DINOV2, _SPLIT, _SIZE
    _RESULTS = flags.DEFINE_string("results", None, "folder of per-image result pickles (*.pkl)")
    _CONFIG = config_flags.DEFINE_config_file(
        "config", None, "run config whose data section picks the test set"
    )
    _WORKDIR = flags.DEFINE_string("workdir", None, "training folder with checkpoints/")
    _MODEL = flags.DEFINE_string("model", None, "exported model folder (bin/export), not --workdir")
    _DINOV2 = flags.DEFINE_string(
        "dinov2_weights", None, "the DINOv2 file of a network with the frozen DINOv2"
    )
    _STEP = flags.DEFINE_integer("checkpoint", None, "checkpoint step (default: newest)")
    _OUT = flags.DEFINE_string(
        "out_dir", None, "output folder (default: WORKDIR/eval_STEP, or runs/eval_NAME for --model)"
    )
    _FRAMES = flags.DEFINE_integer("num_frames", 100, "test frames (procedural) / cap (real data)")
    _OCC = flags.DEFINE_float("occlusion", 0.25, "OccAug fraction of the second pass; 0 skips it")
    _SPLIT = flags.DEFINE_enum(
        "split", "test", ["test", "clutter"], "test split; clutter: the harder procedural one"
    )
    _BATCH = flags.DEFINE_integer("batch_size", 8, "inference batch")
    _EXAMPLES = flags.DEFINE_integer("examples", 4, "instances in the example sheet")
    _SPEED = flags.DEFINE_bool("speed", False, "also time the network at batch 1 and --batch_size")
    _PRESET = flags.DEFINE_string(
        "preset",
        None,
        "dpdn (Self-DPDN/AG-Pose; default), nocs2019, spd, housecat6d (default for "
        "a HouseCat6D checkpoint)",
    )
    _IOU = flags.DEFINE_enum("iou", "legacy", ["legacy", "aabb"], "3-D IoU definition")
    _TIES = flags.DEFINE_enum(
        "tie_order",
        None,
        ["numpy", "stable"],
        "ranking of equal scores (default: numpy for --results, stable otherwise)",
    )
    _JSON = flags.DEFINE_string("json", None, "--results: write the metrics as JSON here")
    _PLOT = flags.DEFINE_string("plot", None, "--results: write AP-versus-threshold curves here")
    _SIZE = flags.DEFINE_string(
        "size_from",
        None,
        "ComPose only: read the size by this rule (completion, nocs, completion_scaled, "
        "nocs_scaled, trimmed_scaled) instead of the network's own (docs/evaluation.md)",
    )


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if sum(bool(v) for v in (_RESULTS.value, _WORKDIR.value, _MODEL.value)) != 1:
        raise app.UsageError("give exactly one of --results DIR, --workdir DIR or --model DIR")
    logging.getLogger("absl").setLevel(logging.WARNING)
    common = dict(preset=_PRESET.value, iou_mode=_IOU.value)
    try:
        if _RESULTS.value:
            from compose_jax.evaluators import score_results_dir

            common["preset"] = common["preset"] or "dpdn"
            _, table = score_results_dir(
                _RESULTS.value,
                tie_order=_TIES.value or "numpy",
                json_path=_JSON.value,
                plot_path=_PLOT.value,
                **common,
            )
            print(table)
            return 0
        import jax

        from compose_jax.inference.evaluate import evaluate_checkpoint

        prepare_process()

        print(f"jax {jax.__version__}, devices: {jax.devices()}", file=sys.stderr)
        summary = evaluate_checkpoint(
            _WORKDIR.value,
            model_dir=_MODEL.value,
            dinov2_weights=_DINOV2.value,
            config=_CONFIG.value,
            step=_STEP.value,
            out_dir=_OUT.value,
            num_frames=_FRAMES.value,
            occlusion=_OCC.value,
            split=_SPLIT.value,
            batch_size=_BATCH.value,
            num_examples=_EXAMPLES.value,
            speed=_SPEED.value,
            tie_order=_TIES.value or "stable",
            size_from=_SIZE.value,
            **common,
        )
    except (ValueError, FileNotFoundError) as e:
        from compose_jax.evaluators.scoring import one_line

        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:  # a read-only workdir, a full disk: one line naming the path
        print(f"error: {_write_error(e)}", file=sys.stderr)
        return 2
    print(summary["markdown"])
    print(f"wrote {summary['out_dir']}", file=sys.stderr)
    return 0


def _write_error(e: OSError) -> str:
    """One line for an OSError met while writing the evaluation's files."""
    path = e.filename or _OUT.value or _WORKDIR.value
    text = f"cannot write {path!s}: {e.strerror or e}"
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        text += " (a read-only workdir?); pass --out_dir DIR to write the evaluation elsewhere"
    return text


def run() -> None:
    """Entry point of `compose-evaluate` (and `bin/evaluate`)."""
    _define_flags()
    app.run(lambda argv: sys.exit(main(argv)))


if __name__ == "__main__":
    run()
