"""Subprocess for test_checkpoint: save a ~16 MB state every step, forever, until killed.

Usage: python _ckpt_writer.py DIR. Prints "saving STEP" (flushed) as each save starts. Leaf values
equal the step, so a restored checkpoint can be checked for torn writes.
"""

import sys

import jax.numpy as jnp

from compose_jax.checkpoint import Checkpointer


def main(directory):
    ckpt = Checkpointer(directory, save_every=1, keep=3)
    step = ckpt.latest_step() or 0
    while True:
        step += 1
        state = {"a": jnp.full((1024, 1024), step, jnp.float32), "b": jnp.full((3000, 1024), step)}
        print(f"saving {step}", flush=True)
        ckpt.save(step, state, data_state={"index": step}, config={"step": step})


if __name__ == "__main__":
    main(sys.argv[1])
