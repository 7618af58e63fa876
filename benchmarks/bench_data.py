"""Data benchmark: procedural generator and input pipeline vs the training step's consumption.

  bin/bench data                 # 640x480, 1024 points, batch 24 (the paper's settings)
  bin/bench data --frames 10 --repeats 3 --workers 1,2
  bin/bench data --compare --repeats 7    # today's stream vs configs/default.py:clutter
  bin/bench data --stats --frames 200 --png docs/images/occlusion_stats.png

Prints samples/s of the in-process generator (depth-only with cold and warm shape caches, RGB-D),
samples per CPU-second (= per core; robust to other load), the pipeline's samples/s with worker
processes, and how many cores of generation a training step of 1-5 s at batch 24 needs
(24 / step_time / per-core rate). Medians over repeats; the machine load is printed because
shared machines make wall-clock rates noisy.

--compare times the main job's training stream (configs/default.py) and the cluttered one
(configs/default.py:clutter, docs/data.md §2.1) alternately in one process, per batch of
--batch samples (CPU seconds and wall), and prints the median ratio (issue 21 asks <= 1.2).
--stats prints the visible-fraction table of the training streams and the two test splits
(compose_jax.data.visibility) over --frames frames each, and plots the histograms to --png.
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


def _stream(variant, split, **overrides):
    """The dataset `bin/train --config configs/default.py:VARIANT` reads for `split`."""
    import importlib.util
    import pathlib

    from compose_jax.train.config import model_config
    from compose_jax.train.data import make_dataset

    path = pathlib.Path(__file__).resolve().parent.parent / "configs" / "default.py"
    spec = importlib.util.spec_from_file_location("configs_default", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config(variant)
    return make_dataset(config.data, model_config(config), split, 0, **overrides)


def _batch_cost(ds, start, batch, batches):
    """(CPU seconds, wall seconds) per batch of ``batch`` samples over frames from ``start``."""
    n, i, t0, c0 = 0, start, time.perf_counter(), time.process_time()
    while n < batch * batches:
        n += len(ds.load_item(i)[0])
        i += 1
    per = batch / n
    return (time.process_time() - c0) * per, (time.perf_counter() - t0) * per


def _compare(args):
    """Today's training stream vs the cluttered one, alternated (ABBA) in every repeat."""
    print(f"uptime: {_uptime()}")
    # warm shape caches (a pool of 20 shapes per category) so the renderer, not the one-off
    # model-point sampling of a new shape, is what is timed (a long run's caches are warm too)
    streams = {name: _stream(variant, "train", num_shapes=20)
               for name, variant in (("default", ""), ("clutter", "clutter"))}  # fmt: skip
    for ds in streams.values():
        for i in range(40):
            ds.load_item(50_000 + i)
    cost = {name: [] for name in streams}
    for r in range(args.repeats):
        order = list(streams) if r % 2 == 0 else list(streams)[::-1]
        for name in order:
            cost[name].append(_batch_cost(streams[name], 1000 * r, args.batch, args.batches))
    print(f"\nper batch of {args.batch} samples ({args.batches} batches x {args.repeats} "
          "repeats, median):")  # fmt: skip
    print("| stream | CPU s / batch | wall s / batch | samples / frame |\n|---|---|---|---|")
    med = {}
    for name, ds in streams.items():
        cpu = statistics.median(c for c, _ in cost[name])
        wall = statistics.median(w for _, w in cost[name])
        per_frame = sum(len(ds.load_item(i)[0]) for i in range(20)) / 20
        med[name] = (cpu, wall)
        print(f"| {name} | {cpu:.3f} | {wall:.3f} | {per_frame:.2f} |")
    ratio_cpu = med["clutter"][0] / med["default"][0]
    ratio_wall = med["clutter"][1] / med["default"][1]
    print(f"\nratio clutter / default: {ratio_cpu:.2f} (CPU), {ratio_wall:.2f} (wall); budget 1.20")
    print(f"uptime: {_uptime()}")


def _stats(args):
    """Visible-fraction statistics of the streams and test splits (docs/data.md §2.2)."""
    from compose_jax.data import visibility

    splits = {
        "train (default)": _stream("", "train"),
        "train (clutter)": _stream("clutter", "train"),
        "test": _stream("", "test", num_frames=args.frames),
        "clutter (test)": _stream("", "clutter", num_frames=args.frames),
    }
    stats = {}
    for name, ds in splits.items():
        t0 = time.perf_counter()
        stats[name] = visibility.split_statistics(ds, args.frames)
        print(f"{name}: {args.frames} frames in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    rows = {name: (s["frames"], visibility.summary_row(s)) for name, s in stats.items()}
    print(visibility.statistics_markdown(rows))
    if args.png:
        visibility.plot_histograms(stats, args.png)
        print(f"wrote {args.png}")


def _cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        return names[0] if names else platform.machine()
    except OSError:
        return platform.processor() or platform.machine()


def _uptime():
    import subprocess

    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return f"load average {os.getloadavg()}"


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
    p.add_argument("--compare", action="store_true", help="default vs clutter stream, per batch")
    p.add_argument("--stats", action="store_true", help="visible-fraction table of the splits")
    p.add_argument("--png", default="", help="--stats: write the histograms here")
    args = p.parse_args(argv)

    from compose_jax.data import ProceduralDataset

    print(
        f"machine: {_cpu_model()}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f} (1 min)"
    )
    print(_versions())
    if args.compare or args.stats:
        return _compare(args) if args.compare else _stats(args)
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
