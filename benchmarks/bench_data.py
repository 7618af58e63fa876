"""Data benchmark: procedural generator and input pipeline vs the training step's consumption.

  bin/bench data                 # 640x480, 1024 points, batch 24 (the paper's settings)
  bin/bench data --frames 10 --repeats 3 --workers 1,2

Prints samples/s of the in-process generator (depth-only with cold and warm shape caches, RGB-D),
samples per CPU-second (= per core; robust to other load), the pipeline's samples/s with worker
processes, and how many cores of generation a training step of 1-5 s at batch 24 needs
(24 / step_time / per-core rate). Medians over repeats; the machine load is printed because
shared machines make wall-clock rates noisy.
"""

import argparse
import os
import platform
import statistics
import sys
import time

import compose_jax  # noqa: F401  (XLA CPU defaults, before any JAX computation)


def _versions():
    import numpy
    import PIL
    import trimesh

    try:
        import embreex

        emb = getattr(embreex, "__version__", "installed")
    except ImportError:
        emb = "missing (pure-Python ray casting: slow)"
    return (
        f"python {platform.python_version()}, numpy {numpy.__version__}, trimesh "
        f"{trimesh.__version__}, embreex {emb}, pillow {PIL.__version__}"
    )


def _generator(ds, frames, repeats):
    """Median samples/s (wall) and samples per CPU-second over repeats of ``frames`` frames."""
    ds.load_item(10_000)  # warm caches (shapes, rays)
    walls, cpus = [], []
    for r in range(repeats):
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        for i in range(frames):
            n += len(ds.load_item(r * frames + i)[0])
        walls.append(n / (time.perf_counter() - t0))
        cpus.append(n / (time.process_time() - c0))
    return statistics.median(walls), statistics.median(cpus)


def _pipeline(ds, batch_size, workers, batches):
    from compose_jax.data import BatchIterator

    with BatchIterator(ds, batch_size, num_workers=workers, prefetch=4) as it:
        next(it)  # start-up and warm-up
        times = []
        for _ in range(batches):
            t0 = time.perf_counter()
            next(it)
            times.append(time.perf_counter() - t0)
    return batch_size / statistics.median(times)


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--frames", type=int, default=12, help="frames per generator repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch", type=int, default=24)
    p.add_argument("--batches", type=int, default=5, help="timed pipeline batches per setting")
    p.add_argument("--workers", default="1,2")
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--points", type=int, default=1024)
    args = p.parse_args(argv)

    from compose_jax.data import ProceduralDataset

    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f} (1 min)"
    )
    print(_versions())
    common = dict(
        image_size=(args.height, args.width), num_points=args.points, num_model_points=args.points
    )
    print(f"\nsettings: {args.width}x{args.height}, {args.points} points, batch {args.batch}")
    print("| source | samples/s (wall) | samples per CPU-second (one core) |")
    print("|---|---|---|")
    per_core = {}
    settings = (
        ("depth only, cold shape caches", "depth cold", False, None),
        ("depth only, warm shape caches", "depth warm", False, 20),
        ("RGB-D (224 crops), warm shape caches", "RGB-D warm", True, 20),
    )
    for name, short, rgb, pool in settings:
        ds = ProceduralDataset(split="train", with_rgb=rgb, num_shapes=pool, **common)
        wall, cpu = _generator(ds, args.frames, args.repeats)
        per_core[short] = cpu
        print(f"| generator, {name} | {wall:.1f} | {cpu:.1f} |")
    ds = ProceduralDataset(split="train", **common)
    for w in [int(x) for x in args.workers.split(",") if x]:
        rate = _pipeline(ds, args.batch, w, args.batches)
        print(f"| pipeline, depth only, {w} worker(s) | {rate:.1f} | - |")
    print(
        f"\n| training step at batch {args.batch} | consumes samples/s | cores of generation needed |"
    )
    print("|---|---|---|")
    for step in (1.0, 2.0, 5.0):
        need = args.batch / step
        cores = ", ".join(f"{need / r:.2f} ({n})" for n, r in per_core.items())
        print(f"| {step:.0f} s | {need:.1f} | {cores} |")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    sys.exit(main())
