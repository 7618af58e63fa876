"""``bin/bench ops``: compose_jax.ops at the paper's sizes against plain numpy/scipy baselines.

Prints the device and versions, then a markdown table of median wall times (jitted JAX vs a
numpy loop or scipy cKDTree doing the same job; the two are timed alternately in one run so that
machine noise hits both), and the 65,536-point Chamfer's memory: XLA's buffer assignment for the
compiled function plus the peak-RSS growth of a child process that runs it.
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy
from scipy.spatial import cKDTree

from compose_jax import ops

B, N = 24, 1024
RADIUS = 0.04  # metres: SA3/SA4-like radius on an object-sized cloud of +-0.1 m


def _block(x):
    return jax.block_until_ready(x)


def _median_pair(jax_fn, base_fn, repeats):
    """Compiles/warms both, then times them alternately; returns medians in ms and compile s."""
    t0 = time.perf_counter()
    _block(jax_fn())
    compile_s = time.perf_counter() - t0
    if base_fn is not None:
        base_fn()
    tj, tb = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(jax_fn())
        tj.append(time.perf_counter() - t0)
        if base_fn is not None:
            t0 = time.perf_counter()
            base_fn()
            tb.append(time.perf_counter() - t0)
    med_b = 1e3 * float(np.median(tb)) if tb else None
    return 1e3 * float(np.median(tj)), med_b, compile_s


# --- numpy / scipy baselines (one cloud at a time, like a user without the CUDA ops would) ---


def np_fps(points, m):
    out = np.zeros((len(points), m), np.int64)
    for b, p in enumerate(points):
        min_d = np.full(len(p), np.inf)
        far = 0
        for i in range(m):
            out[b, i] = far
            min_d = np.minimum(min_d, ((p - p[far]) ** 2).sum(-1))
            far = int(np.argmax(min_d))
    return out


def sp_ball_query(points, centers, radius, k):
    idx = np.zeros(centers.shape[:2] + (k,), np.int64)
    for b in range(len(points)):
        hits = cKDTree(points[b]).query_ball_point(centers[b], radius, return_sorted=True)
        for c, h in enumerate(hits):
            h = h[:k]
            if h:
                idx[b, c] = h[0]
                idx[b, c, : len(h)] = h
    return idx


def sp_knn(queries, points, k):
    return np.stack([cKDTree(p).query(q, k=k)[1] for q, p in zip(queries, points)])


def sp_three_nn(unknown, known, feats):
    out = []
    for u, kn, f in zip(unknown, known, feats):
        d, i = cKDTree(kn).query(u, k=3)
        w = 1.0 / (d + 1e-8)
        out.append(np.einsum("nk,nkc->nc", w / w.sum(1, keepdims=True), f[i]))
    return np.stack(out)


def sp_chamfer(x, y):
    return np.array(
        [
            (cKDTree(yb).query(xb)[0] ** 2).mean() + (cKDTree(xb).query(yb)[0] ** 2).mean()
            for xb, yb in zip(x, y)
        ]
    )


def np_umeyama(src, dst):
    out = []
    for s, d in zip(src, dst):
        ms, md = s.mean(0), d.mean(0)
        u, sig, vt = np.linalg.svd((d - md).T @ (s - ms) / len(s))
        dd = np.array([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt))])
        r = u @ np.diag(dd) @ vt
        scale = (dd * sig).sum() / ((s - ms) ** 2).sum(-1).mean()
        out.append((r, md - scale * r @ ms, scale))
    return out


def _cases(rng):
    pts = rng.uniform(-0.1, 0.1, size=(B, N, 3)).astype(np.float32)
    dev = jnp.asarray(pts)
    cases = []
    fps = jax.jit(lambda p, m: ops.sample_farthest_points(p, m)[0], static_argnums=1)
    for m in (64, 512):
        cases.append(
            (
                f"sample_farthest_points {N}->{m}",
                lambda m=m: fps(dev, m),
                "numpy loop",
                lambda m=m: np_fps(pts, m),
            )
        )
    ball = jax.jit(ops.ball_query, static_argnames=("radius", "max_neighbors"))
    knn = jax.jit(ops.knn_points, static_argnames=("k",))
    for m in (64, 512):
        c_np = pts[:, :m].copy()
        c = jnp.asarray(c_np)
        for k in (16, 32):
            cases.append(
                (
                    f"ball_query M={m} K={k}",
                    lambda c=c, k=k: ball(dev, c, radius=RADIUS, max_neighbors=k),
                    "cKDTree",
                    lambda c_np=c_np, k=k: sp_ball_query(pts, c_np, RADIUS, k),
                )
            )
            cases.append(
                (
                    f"knn_points M={m} K={k}",
                    lambda c=c, k=k: knn(c, dev, k=k),
                    "cKDTree",
                    lambda c_np=c_np, k=k: sp_knn(c_np, pts, k),
                )
            )
    feats_np = rng.normal(size=(B, 512, 256)).astype(np.float32)
    feats, known = jnp.asarray(feats_np), dev[:, :512]
    idx = jnp.asarray(rng.integers(0, N, size=(B, 512, 32)), jnp.int32)
    fvals = jnp.asarray(rng.normal(size=(B, N, 64)).astype(np.float32))
    gather = jax.jit(ops.gather_points)
    cases.append(
        (
            "gather_points (B,1024,64) at (B,512,32)",
            lambda: gather(fvals, idx),
            "numpy",
            lambda: np.take_along_axis(np.asarray(fvals)[:, None], np.asarray(idx)[..., None], 2),
        )
    )
    interp = jax.jit(ops.three_nn_interpolate)
    cases.append(
        (
            "three_nn_interpolate 512->1024, C=256",
            lambda: interp(dev, known, feats),
            "cKDTree",
            lambda: sp_three_nn(pts, pts[:, :512], feats_np),
        )
    )
    y_np = rng.uniform(-0.1, 0.1, size=(B, N, 3)).astype(np.float32)
    y = jnp.asarray(y_np)
    cham = jax.jit(lambda a, b: ops.chamfer_distance(a, b).distance)
    cham_grad = jax.jit(jax.grad(lambda a, b: ops.chamfer_distance(a, b).distance.sum(), (0, 1)))
    cases.append(
        (
            "chamfer_distance 1024x1024",
            lambda: cham(dev, y),
            "cKDTree",
            lambda: sp_chamfer(pts, y_np),
        )
    )
    cases.append(("chamfer_distance 1024x1024 fwd+bwd", lambda: cham_grad(dev, y), None, None))
    src_np = pts[:, :64].astype(np.float32)
    dst_np = (2.0 * src_np @ np.asarray(ops.random_rotation(jax.random.key(0))).T + 0.5).astype(
        np.float32
    )
    src, dst = jnp.asarray(src_np), jnp.asarray(dst_np)
    ume = jax.jit(ops.umeyama)
    ume_grad = jax.jit(jax.grad(lambda a, b: jnp.sum(ops.umeyama(a, b).rotation), (0, 1)))
    cases.append(
        ("umeyama N=64", lambda: ume(src, dst), "numpy loop", lambda: np_umeyama(src_np, dst_np))
    )
    cases.append(("umeyama N=64 fwd+bwd", lambda: ume_grad(src, dst), None, None))
    return cases


def _large_child(n: int, mode: str) -> None:
    """Child process: time and memory of one n-point Chamfer (``fwd`` or ``value_and_grad``).

    Peak RSS is the process's high-water mark (``ru_maxrss``), read once the inputs exist, again
    after compiling and again after running, so the growth is attributable to this one function.
    """
    rng = np.random.default_rng(0)
    x_np = rng.uniform(-0.1, 0.1, size=(1, n, 3)).astype(np.float32)
    y_np = rng.uniform(-0.1, 0.1, size=(1, n, 3)).astype(np.float32)
    x, y = jnp.asarray(x_np), jnp.asarray(y_np)
    if mode == "ckdtree":
        t0 = time.perf_counter()
        value = float(sp_chamfer(x_np, y_np)[0])
        print(json.dumps(dict(seconds=time.perf_counter() - t0, value=value)))
        return
    if mode == "fwd":
        fn = jax.jit(lambda a, b: ops.chamfer_distance(a, b).distance)
    else:
        loss = lambda a, b: ops.chamfer_distance(a, b).distance.sum()  # noqa: E731
        fn = jax.jit(jax.value_and_grad(loss, (0, 1)))
    _block(x + y)
    rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # noqa: E731  (MiB)
    rss0 = rss()
    compiled = fn.lower(x, y).compile()
    rss1 = rss()
    t0 = time.perf_counter()
    out = _block(compiled(x, y))
    seconds = time.perf_counter() - t0
    res = dict(
        seconds=seconds,
        xla_temp_mib=compiled.memory_analysis().temp_size_in_bytes / 2**20,
        rss_compile_and_run_mib=rss() - rss0,
        rss_run_mib=rss() - rss1,
        rss_peak_mib=rss(),
        value=float(jax.tree.leaves(out)[0].reshape(-1)[0]),
    )
    print(json.dumps(res))


def _print_env():
    dev = jax.devices()[0]
    print(
        f"device: {dev.platform} {dev.device_kind} x{jax.device_count()}; host {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, load avg {os.getloadavg()[0]:.2f}"
    )
    print(
        f"python {platform.python_version()}, jax {jax.__version__}, jaxlib {jax.lib.__version__}, "
        f"numpy {np.__version__}, scipy {scipy.__version__}"
    )


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="bin/bench ops", description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per op (median)")
    parser.add_argument(
        "--large", type=int, default=65536, help="points per side of the memory run; 0 skips it"
    )
    parser.add_argument("--only", default="", help="run only ops whose name contains this")
    parser.add_argument("--_large-child", nargs=2, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args._large_child:
        _large_child(int(args._large_child[0]), args._large_child[1])
        return 0
    _print_env()
    print(
        f"B={B}, N={N}, float32, points uniform in +-0.1 m, radius {RADIUS} m; median of {args.repeats}\n"
    )
    print("| op | JAX (ms) | baseline | baseline (ms) | baseline / JAX | compile (s) |")
    print("|---|---|---|---|---|---|")
    for name, jfn, base_name, bfn in _cases(np.random.default_rng(0)):
        if args.only not in name:
            continue
        tj, tb, comp = _median_pair(jfn, bfn, args.repeats)
        base = "-" if tb is None else f"{tb:.1f}"
        ratio = "-" if tb is None else f"{tb / tj:.2f}x"
        print(
            f"| {name} | {tj:.1f} | {base_name or '-'} | {base} | {ratio} | {comp:.2f} |",
            flush=True,
        )
    if args.large:
        n = args.large
        print(f"\nChamfer B=1, {n} x {n} points (one run each, each in its own child process):")
        for mode in ("fwd", "value_and_grad", "ckdtree"):
            cmd = [sys.executable, os.path.abspath(__file__), "--_large-child", str(n), mode]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            if mode == "ckdtree":
                print(f"- cKDTree baseline: {r['seconds']:.2f} s, value {r['value']:.6g}")
                continue
            print(
                f"- {mode}: {r['seconds']:.1f} s, XLA temp buffers {r['xla_temp_mib']:.1f} MiB, "
                f"peak-RSS growth {r['rss_compile_and_run_mib']:.0f} MiB (compile + run), "
                f"{r['rss_run_mib']:.0f} MiB (run only), process peak RSS {r['rss_peak_mib']:.0f} MiB, "
                f"value {r['value']:.6g}"
            )
        print(
            f"- for scale: a dense {n} x {n} float32 distance matrix is {n * n * 4 / 2**30:.2f} GiB"
        )
    print(f"\nload avg at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
