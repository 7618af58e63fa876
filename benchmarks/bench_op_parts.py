"""Where the slow geometric ops spend their time: each op next to its parts, jitted, in one run.

    bin/bench op_parts [--reps 9]

Prints median milliseconds (B = 24, N = 1024, float32) of kNN with k = 32 and of its distance
block and `lax.top_k` alone, Chamfer next to a materialised distance block + min, and 3-NN
interpolation next to its search and its gather. Compare shares within one run
(docs/performance.md); the absolute figures move with the machine's load.
"""

import argparse
import os
import statistics
import time

import compose_jax  # noqa: F401  (XLA CPU defaults, before any JAX computation)


def main(argv=()):
    p = argparse.ArgumentParser(prog="bin/bench op_parts", description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=9)
    a = p.parse_args(list(argv))
    import jax
    import jax.numpy as jnp
    from jax import lax

    from compose_jax import ops
    from compose_jax.ops.grouping import pairwise_sq_dists

    B, N, M = 24, 1024, 64
    k0 = jax.random.key(0)
    pts = jax.random.uniform(k0, (B, N, 3), minval=-0.1, maxval=0.1)
    q = pts[:, :M]

    def med(f, *args, reps=a.reps):
        f = jax.jit(f)
        jax.block_until_ready(f(*args))
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            ts.append(time.perf_counter() - t)
        return 1e3 * statistics.median(ts)

    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, load {os.getloadavg()[0]:.1f}")
    rows = {}
    rows["knn k=32 (whole op)"] = med(lambda a, b: ops.knn_points(a, b, k=32).idx, q, pts)
    rows["  distance block only (B,64,1024)"] = med(lambda a, b: pairwise_sq_dists(a, b), q, pts)
    d2 = pairwise_sq_dists(q, pts)
    rows["  lax.top_k(k=32) on a given block"] = med(lambda d: lax.top_k(-d, 32)[1], d2)
    rows["  one min pass over the block"] = med(lambda d: jnp.argmin(d, -1), d2)
    x = jax.random.uniform(jax.random.key(1), (B, N, 3), minval=-0.1, maxval=0.1)
    rows["chamfer 1024x1024 fwd"] = med(lambda a, b: ops.chamfer_distance(a, b).distance, pts, x)
    rows["  distance + min only, both directions"] = med(
        lambda a, b: (jnp.min(pairwise_sq_dists(a, b), -1), jnp.min(pairwise_sq_dists(b, a), -1)),
        pts,
        x,
    )
    src = pts[:, :512]
    feat = jax.random.normal(k0, (B, 512, 256))
    rows["3-NN interp 512->1024 C=256 (whole op)"] = med(
        lambda s, p, f: ops.three_nn_interpolate(p, s, f), src, pts, feat
    )
    rows["  3-NN search only (knn k=3)"] = med(lambda s, p: ops.knn_points(p, s, k=3).idx, src, pts)
    idx = ops.knn_points(pts, src, k=3).idx
    rows["  gather (B,1024,3,256) + weighted sum only"] = med(
        lambda f, i: jnp.sum(ops.gather_points(f, i), axis=2), feat, idx
    )
    mm = jax.random.normal(k0, (2048, 2048))
    rows["matmul 2048^2"] = med(lambda m: m @ m, mm, reps=5)

    for name, ms in rows.items():
        print(f"{name:45s} {ms:8.2f} ms")
    print(f"load at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
