"""Rotation diagnostic: overfit the network on a fixed batch of non-symmetric instances.

    bin/overfit --config configs/default.py --out runs/overfit --steps 300
    bin/overfit --config configs/default.py --out runs/overfit --categories mug,laptop,camera \
        --per_category 2 --config.optim.learning_rate=3e-4

Writes OUT/overfit.jsonl (per-example diagnostics every --log_every steps, see
compose_jax/diagnose.py) and OUT/overfit.png, and prints one line per logged step.
The network passes when every instance ends under 5 degrees.
"""

import functools
import logging
import os
import sys

from absl import app, flags
from ml_collections import config_flags

from compose_jax.cli import prepare_process


@functools.cache
def _define_flags() -> None:
    """This command's flags, defined on first call (see `compose_jax.cli`)."""
    global _CONFIG, _OUT, _STEPS, _LOG, _CATS, _PER, _SEED
    _CONFIG = config_flags.DEFINE_config_file("config", None, "Config file (file.py[:variant]).")
    _OUT = flags.DEFINE_string("out", None, "Output folder.")
    _STEPS = flags.DEFINE_integer("steps", 300, "Training steps on the fixed batch.")
    _LOG = flags.DEFINE_integer("log_every", 10, "Diagnostics interval (steps).")
    _CATS = flags.DEFINE_string("categories", "mug,laptop,camera", "Comma-separated categories.")
    _PER = flags.DEFINE_integer("per_category", 2, "Instances (views) per category.")
    _SEED = flags.DEFINE_integer("data_seed", 0, "Procedural seed of the fixed batch.")
    flags.mark_flags_as_required(["config", "out"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s")
    import numpy as np

    from compose_jax import diagnose
    from compose_jax.data._constants import CATEGORIES

    prepare_process()
    names = [c.strip() for c in _CATS.value.split(",") if c.strip()]
    unknown = [c for c in names if c not in CATEGORIES]
    if unknown:
        raise app.UsageError(f"--categories: unknown {unknown}; known: {list(CATEGORIES)}")
    batch = diagnose.fixed_batch(
        [CATEGORIES.index(c) for c in names],
        per_category=_PER.value,
        num_points=_CONFIG.value.model.num_points,
        seed=_SEED.value,
    )

    def show(row, cats):
        rot = np.round(row["rot_err_deg"], 1).tolist()
        print(
            f"step {row['step']:4d} lr {row['lr']:.2e} rot {rot} "
            f"corr {np.mean(row['corr']):.4f} (floor {np.mean(row['corr_floor']):.3f}) "
            f"oracle {np.max(row['oracle_rot_err_deg']):.2f} "
            f"o/gt {np.mean(row['o_spread_ratio']):.3f} inside {np.mean(row['kpt_inside']):.2f} "
            f"cond {np.min(row['fit_cond']):.3f} trainBN {np.round(row['rot_err_deg_trainbn'], 1).tolist()} "
            f"bn gaps {row.get('bn_mean_gap', float('nan')):.3f}/{row.get('bn_var_gap', float('nan')):.3f} "
            f"[{row['time_s']:.0f} s]",
            flush=True,
        )

    result = diagnose.overfit(
        _CONFIG.value, batch, num_steps=_STEPS.value, log_every=_LOG.value, log_fn=show
    )
    os.makedirs(_OUT.value, exist_ok=True)
    diagnose.write_rows(result.rows, result.categories, os.path.join(_OUT.value, "overfit.jsonl"))
    diagnose.plot_rows(result.rows, result.categories, os.path.join(_OUT.value, "overfit.png"))
    final = result.rows[-1]["rot_err_deg"]
    ok = max(final) < 5.0
    print(
        f"final rotation errors (deg): {np.round(final, 2).tolist()} -> "
        f"{'all under 5 deg' if ok else 'NOT all under 5 deg'}"
    )
    return 0 if ok else 1


def run() -> None:
    """Entry point of `compose-overfit` (and `bin/overfit`)."""
    _define_flags()
    app.run(lambda argv: sys.exit(main(argv)))


if __name__ == "__main__":
    run()
