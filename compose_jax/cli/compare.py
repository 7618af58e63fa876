"""ComPose against the systems of its Fig. 2 and Tab. 4, at one budget, in one command.

```
bin/compare --out runs/compare [--steps 800] [--batch_size 24] [--num_frames 200]
            [--systems agpose,oracle,two_stage_separate,two_stage_joint,compose]
            [--base_config configs/default.py:compare] [--results_from DIR]
```

Trains each system with `train.train_and_evaluate` (one at a time, a workdir each under --out),
evaluates it on the same procedural test frames plain and with OccAug, times it at batch 1 and
--speed_batch, and writes OUT/compare.md and OUT/compare_fig2.png (docs/compare.md). Re-running
the command skips every system whose OUT/rows/<system>.json has the same budget and resumes an
interrupted training; --results_from DIR reuses the rows of DIR/rows/ (e.g. committed ones).
"""

import functools
import logging
import sys

from absl import app, flags
from ml_collections import config_flags

from compose_jax.cli import prepare_process


@functools.cache
def _define_flags() -> None:
    """This command's flags, defined on first call (see `compose_jax.cli`)."""
    global _OUT, _STEPS, _BATCH, _SEED, _FRAMES, _SYSTEMS, _BASE, _OCC, _SPEED_B, _FROM
    from compose_jax.compare import SYSTEMS

    _OUT = flags.DEFINE_string("out", None, "folder of the workdirs, rows/, compare.md")
    _STEPS = flags.DEFINE_integer("steps", 800, "training steps of every run (shared budget)")
    _BATCH = flags.DEFINE_integer("batch_size", 24, "batch size of every run (shared budget)")
    _SEED = flags.DEFINE_integer("seed", 0, "seed of every run (weights and data)")
    _FRAMES = flags.DEFINE_integer("num_frames", 200, "procedural test frames (the same for all)")
    _SYSTEMS = flags.DEFINE_list("systems", list(SYSTEMS), f"a subset of {','.join(SYSTEMS)}")
    _BASE = config_flags.DEFINE_config_file(
        "base_config",
        "configs/default.py:compare",
        "depth-only ComPose config every system starts from (its data section is the stream)",
    )
    _OCC = flags.DEFINE_float("occlusion", 0.25, "OccAug fraction of the second test pass")
    _SPEED_B = flags.DEFINE_integer("speed_batch", 24, "the larger batch of the speed rows")
    _FROM = flags.DEFINE_string("results_from", "", "folder with rows/*.json of finished systems")
    flags.mark_flags_as_required(["out"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("compose_jax").setLevel(logging.INFO)
    from compose_jax.compare import run_comparison
    from compose_jax.compare.runner import UnfinishedStage

    prepare_process()
    if min(_STEPS.value, _BATCH.value, _FRAMES.value, _SPEED_B.value) < 1:
        raise app.UsageError("--steps, --batch_size, --num_frames and --speed_batch must be >= 1")
    try:
        run_comparison(
            _OUT.value, _BASE.value, systems=_SYSTEMS.value, steps=_STEPS.value,
            batch_size=_BATCH.value, seed=_SEED.value, num_frames=_FRAMES.value,
            occlusion=_OCC.value, speed_batch=_SPEED_B.value, results_from=_FROM.value or None,
        )  # fmt: skip
    except ValueError as err:
        print(f"bin/compare: error: {err}", file=sys.stderr)
        return 2
    except UnfinishedStage as err:  # a SIGTERM'd training: resumable, so not an error of input
        print(f"bin/compare: stopped: {err}", file=sys.stderr)
        return 3
    print(f"wrote {_OUT.value}/compare.md")
    return 0


def run() -> None:
    """Entry point of `bin/compare`."""
    _define_flags()
    app.run(lambda argv: sys.exit(main(argv)))


if __name__ == "__main__":
    run()
