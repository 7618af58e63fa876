"""Subprocess for test_reliability_proc: the tiny training loop whose disk "fills up" mid-run.

Usage: python _full_disk_run.py WORKDIR LIMIT_BYTES. Trains 6 steps, a checkpoint every 2. With
LIMIT_BYTES > 0, once step 2 is committed the file-size limit (RLIMIT_FSIZE, what `ulimit -f`
sets) drops to LIMIT_BYTES and SIGXFSZ is ignored, so the next save's large array file fails with
EFBIG ("File too large"), as on a full disk. Errors are reported the way bin/train reports them
(`logging.error` of the message, exit status 1).
"""

import logging
import os
import resource
import signal
import sys

import jax
from _train_tiny import SyntheticIterator, TinyNet, make_mesh, placer, tiny_loss
from flax import nnx

from compose_jax.checkpoint import Checkpointer, CheckpointWriteError
from compose_jax.train.loop import run_training
from compose_jax.train.optim import make_optimizer, make_schedule
from compose_jax.train.state import create_train_state
from compose_jax.train.step import make_train_step


class WideNet(TinyNet):
    """TinyNet plus a 1 MiB parameter, so a checkpoint holds a file larger than the limit."""

    def __init__(self, *, rngs):
        super().__init__(rngs=rngs)
        # random values: a run of zeros would compress to nothing in the checkpoint
        self.wide = nnx.Param(jax.random.normal(jax.random.key(1), (256 * 1024,)))


class LimitAfter(Checkpointer):
    """Lowers the file-size limit once step `after` is on disk."""

    def __init__(self, *args, after, limit, **kw):
        super().__init__(*args, **kw)
        self.after, self.limit = after, limit

    def save(self, step, *args, **kw):
        if self.limit and step > self.after and self.latest_step() == self.after:
            self.wait()
            resource.setrlimit(resource.RLIMIT_FSIZE, (self.limit, resource.RLIM_INFINITY))
            self.limit = 0
        return super().save(step, *args, **kw)


def main(workdir, limit):
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    logging.getLogger("compose_jax").setLevel(logging.INFO)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
    mesh = make_mesh(1)
    schedule = make_schedule(learning_rate=1e-2, total_steps=6, warmup_steps=1)
    tx = make_optimizer(schedule)
    graphdef, state = create_train_state(WideNet(rngs=nnx.Rngs(0)), tx)
    ckpt = LimitAfter(os.path.join(workdir, "checkpoints"), save_every=2, after=2, limit=limit)
    try:
        with ckpt:
            run_training(
                state=state,
                train_step=make_train_step(graphdef, tx, tiny_loss, schedule, seed=0, mesh=mesh),
                train_iter=SyntheticIterator(8),
                place_batch=placer(mesh),
                workdir=workdir,
                num_steps=6,
                checkpointer=ckpt,
                config_dict={"note": "wide"},
                log_every=1,
                progress=False,
            )
    except CheckpointWriteError as err:
        logging.error("%s", err)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2])))
