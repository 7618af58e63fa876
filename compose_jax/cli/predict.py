"""Pose and size of one object from a trained checkpoint; prints JSON, writes a picture.

    bin/predict --workdir runs/demo --category mug --points cloud.ply [--out mug.png]
    bin/predict --workdir runs/demo --category mug --depth d.png --mask m.png [--mask_id 3]
                --intrinsics 591.0125,590.16775,322.525,244.11084 [--color c.png] [--out mug.png]
    bin/predict --model pretrained/NAME [--dinov2_weights FILE] --category mug --points cloud.ply

The network comes from exactly one of --workdir (a training folder) and --model (an exported
folder, bin/export; docs/pretrained.md).

Exit status: 0 with the pose as strict JSON on stdout; 2 with a one-line "error: ..." on stderr
for bad input (unknown category, unreadable / too small / non-finite cloud, coordinates beyond
1000 m, bad intrinsics) or a missing or unreadable checkpoint; 1 when the network's output is
not finite (the JSON is still printed, with null for those numbers).
"""

import functools
import json
import logging
import sys

from absl import app, flags

from compose_jax.cli import prepare_process


@functools.cache
def _define_flags() -> None:
    """This command's flags, defined on first call (see `compose_jax.cli`)."""
    global _WORKDIR, _STEP, _CATEGORY, _POINTS, _DEPTH, _MASK, _MASK_ID, _COLOR, _K
    global _OUT, _SEED, _MODEL, _DINOV2
    _WORKDIR = flags.DEFINE_string("workdir", None, "training folder with checkpoints/")
    _MODEL = flags.DEFINE_string("model", None, "exported model folder (bin/export), not --workdir")
    _DINOV2 = flags.DEFINE_string(
        "dinov2_weights", None, "the DINOv2 file of a network with the frozen DINOv2"
    )
    _STEP = flags.DEFINE_integer("checkpoint", None, "checkpoint step (default: newest)")
    _CATEGORY = flags.DEFINE_string("category", None, "category name, e.g. mug")
    _POINTS = flags.DEFINE_string(
        "points", None, "point cloud: .npy (P, 3) or any file trimesh reads"
    )
    _DEPTH = flags.DEFINE_string("depth", None, "depth PNG (uint16 millimetres)")
    _MASK = flags.DEFINE_string("mask", None, "mask PNG (object = non-zero, or == --mask_id)")
    _MASK_ID = flags.DEFINE_integer("mask_id", None, "instance id of the object in --mask")
    _COLOR = flags.DEFINE_string("color", None, "colour image (for RGB-D models and the picture)")
    _K = flags.DEFINE_string("intrinsics", None, "fx,fy,cx,cy or camera25 / real275")
    _OUT = flags.DEFINE_string("out", None, "write a picture (PNG) here")
    _SEED = flags.DEFINE_integer("seed", 0, "seed of the point sampling")
    flags.mark_flags_as_required(["category"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if bool(_WORKDIR.value) == bool(_MODEL.value):
        raise app.UsageError("give exactly one of --workdir DIR or --model DIR")
    # ERROR: Orbax's restore chatter is not for this command's users; compose_jax warnings (a
    # skipped corrupt checkpoint step) still show
    logging.getLogger("absl").setLevel(logging.ERROR)

    from compose_jax.evaluators.scoring import one_line
    from compose_jax.inference.predict import non_finite_fields, predict

    prepare_process()

    try:
        result = predict(_WORKDIR.value, _CATEGORY.value, step=_STEP.value,
                         points_path=_POINTS.value, depth_path=_DEPTH.value, mask_path=_MASK.value,
                         color_path=_COLOR.value, intrinsics=_K.value, mask_id=_MASK_ID.value,
                         picture=_OUT.value, seed=_SEED.value, model_dir=_MODEL.value,
                         dinov2_weights=_DINOV2.value)  # fmt: skip
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=1, allow_nan=False))  # non-finite numbers are null
    bad = non_finite_fields(result)
    if bad:
        where = f"model {_MODEL.value!r}" if _MODEL.value else f"checkpoint in {_WORKDIR.value!r}"
        print(f"error: the network gave non-finite {', '.join(bad)} (null in the JSON); the "
              f"{where} may have diverged", file=sys.stderr)  # fmt: skip
        return 1
    return 0


def run() -> None:
    """Entry point of `compose-predict` (and `bin/predict`)."""
    _define_flags()
    app.run(lambda argv: sys.exit(main(argv)))


if __name__ == "__main__":
    run()
