"""What the opt-in bfloat16 matmul mode changes: outputs, pose accuracy and speed of a trained run.

    bin/bench bf16 --workdir runs/demo [--instances 48] [--reps 5]

Loads the newest checkpoint of WORKDIR, runs the same procedural test instances through the
network with ``matmul_dtype="float32"`` and ``"bfloat16"`` (eval mode, jitted), and prints the
per-instance differences between the two (rotation angle, translation, scale, NOCS), the pose
errors of each against the ground truth, and the median inference time of each at that batch.
"""

import argparse
import dataclasses
import os
import statistics
import time

import compose_jax  # noqa: F401  (XLA CPU defaults, before any JAX computation)


def _instances(n, num_points):
    from compose_jax.data import ProceduralDataset, collate

    ds = ProceduralDataset(split="test", num_points=num_points, augment=False)
    samples, index = [], 0
    while len(samples) < n:
        got, _ = ds.load_item(index)
        samples.extend(got)
        index += 1
    return collate(samples[:n])


def main(argv=()):
    p = argparse.ArgumentParser(prog="bin/bench bf16", description=__doc__.splitlines()[0])
    p.add_argument("--workdir", required=True, help="a trained run (bin/train --workdir)")
    p.add_argument("--instances", type=int, default=48, help="test instances (one batch)")
    p.add_argument("--reps", type=int, default=5, help="timed calls per mode")
    a = p.parse_args(list(argv))
    if a.instances < 1 or a.reps < 1:
        p.error("--instances and --reps must be >= 1")
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from compose_jax.diagnose import rotation_error_deg
    from compose_jax.train import load_model

    model, config = load_model(a.workdir)
    batch = _instances(a.instances, model.config.num_points)
    pts, cat = jnp.asarray(batch["points"]), jnp.asarray(batch["category"])
    graphdef, state = nnx.split(model)
    outs, times = {}, {}
    for dtype in ("float32", "bfloat16"):
        cfg = dataclasses.replace(model.config, matmul_dtype=dtype)

        @jax.jit
        def run(state, pts, cat, cfg=cfg):
            m = nnx.merge(graphdef, state)
            m.config = cfg
            return m(pts, cat)

        out = jax.block_until_ready(run(state, pts, cat))
        ts = []
        for _ in range(a.reps):
            t0 = time.perf_counter()
            jax.block_until_ready(run(state, pts, cat))
            ts.append(time.perf_counter() - t0)
        outs[dtype], times[dtype] = jax.device_get(out), statistics.median(ts)

    f, h = outs["float32"], outs["bfloat16"]

    def angle(r1, r2):  # the validation's symmetry-aware rule
        return np.asarray(
            rotation_error_deg(
                jnp.asarray(r1),
                jnp.asarray(r2),
                jnp.asarray(batch["category"]),
                jnp.asarray(batch["handle_visible"]),
                tuple(config.data.symmetric_categories),
            )
        )

    def stats(x):
        x = np.asarray(x)
        return f"median {np.median(x):.3g}, max {np.max(x):.3g}"

    gt_r, gt_t = batch["rotation"], batch["translation"]
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, load {os.getloadavg()[0]:.1f}")
    print(f"{a.workdir}: {a.instances} procedural test instances, one batch")
    print(f"bf16 vs f32 rotation (deg):      {stats(angle(h.rotation, f.rotation))}")
    print(f"bf16 vs f32 translation (mm):    {stats(1e3 * np.linalg.norm(h.translation - f.translation, axis=-1))}")  # fmt: skip
    print(f"bf16 vs f32 scale (relative):    {stats(np.abs(h.scale / f.scale - 1))}")
    # the keypoint selection is a top-k over candidate scores: bf16 can pick other candidates,
    # so NOCS is compared only where both modes selected the same keypoints
    same = np.all(f.selected == h.selected, axis=1)
    print(f"same keypoints selected:         {int(same.sum())} of {a.instances} instances")
    if same.any():
        diff = np.abs(h.o_kpt - f.o_kpt)[same].max(axis=(1, 2))
        print(f"bf16 vs f32 NOCS |diff| (those): {stats(diff)}")
    for name, o in (("float32", f), ("bfloat16", h)):
        rot = angle(o.rotation, gt_r)
        tr = 100 * np.linalg.norm(o.translation - gt_t, axis=-1)
        acc = np.mean((rot <= 10) & (tr <= 5))
        print(
            f"{name:9s} vs GT: rotation mean {rot.mean():.2f} deg, translation mean "
            f"{tr.mean():.2f} cm, 10deg5cm {100 * acc:.1f} %; inference "
            f"{1e3 * times[name]:.0f} ms per batch of {a.instances}"
        )


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
