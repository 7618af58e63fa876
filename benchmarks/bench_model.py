"""ComPose model benchmark: inference and training-step times at the paper's sizes.

  bin/bench model                          # B=24, N=1024, depth-only D=128 and RGB-D D=256
  python benchmarks/bench_model.py --reps 3 --settings depth128
  python benchmarks/bench_model.py --batch 4 --settings depth128 --reps 2   # quick look
  bin/bench model --settings depth128 --breakdown   # + per-stage forward/backward profile
  bin/bench model --settings rgbd256 --dinov2-weights weights/dinov2-small --breakdown
  bin/bench model --settings rgbd256 --tiny --batch 2 --reps 1   # smoke run, seconds
  bin/bench model --settings depth128,agpose_depth128,two_stage_depth128   # Fig. 2's systems

For each setting it prints the median of ``--reps`` timed calls (after one warm-up/compile call) of
the jitted eval forward and of the jitted train step (forward, losses, backward, Adam), instances/s,
the XLA cost-analysis FLOPs per instance, and the achieved fraction of this machine's float32 matmul
peak, measured in the same run (median GFLOP/s of a square float32 matmul). Each timing prints the
machine load so noisy runs on shared machines are visible.

RGB-D settings: ``rgbd256`` is the paper's image branch, the frozen DINOv2 (``--dinov2-variant``,
default ViT-S/14) on the 224 px crop plus the trainable 1x1 convolution (``image_encoder="dinov2"``);
``rgbd256_cnn`` the small CNN trained from scratch (what ``rgbd256`` measured before the DINOv2
branch existed). Without ``--dinov2-weights`` the DINOv2 gets random weights of the released
shapes, and the output says so: speed and memory do not depend on the values. For DINOv2 settings
an extra row (step ``dinov2``) times the frozen encoder alone (ViT forward + 1x1 conv, as in the
train step, where it is forward only) and its share of the inference and train step is printed.
Every row also gives XLA's memory analysis of the compiled function: argument and temporary
(scratch) bytes; the end of the run prints the peak RSS and, on an accelerator, the device's peak
bytes in use. ``--tiny`` swaps in ``models.tiny_config`` widths (28 px crops for DINOv2) for smoke
runs; its numbers mean nothing.

``--breakdown`` adds, per setting, a per-stage table of the train step and of the inference
forward from a real ``jax.profiler`` trace (``compose_jax.profiling``): each PointNet++ SA and FP
level, the encoder's position embedding, attention and FFN, the completion module (coarse
keypoints + selection, decoder, heads), the relation encoding (local, global), the NOCS head,
Umeyama, the size read-out, each loss term and the optimizer update, forward and backward apart;
with DINOv2 its row is ``image_branch/dinov2`` (the ViT, ``jax.named_scope("dinov2")``) and
``image_branch`` the rest of the branch (1x1 conv, gather). AG-Pose's rows are its modules
(``iakd``, ``gafa``, ``reconstructor``, ``nocs``, ``estimator``) and ``loss``; the two-stage
pipeline's leftovers outside those are ``completion_stage`` / ``pose_stage``.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import sys
import time

import compose_jax  # noqa: F401  (XLA CPU defaults, before any JAX computation)

SETTINGS = {
    "depth128": dict(use_rgb=False, feature_dim=128),
    "depth256": dict(use_rgb=False, feature_dim=256),
    "rgbd256": dict(use_rgb=True, feature_dim=256, image_encoder="dinov2"),
    "rgbd256_cnn": dict(use_rgb=True, feature_dim=256, image_encoder="small_cnn"),
    # the comparison systems (docs/compare.md): AG-Pose depth-only (D = 128) and RGB-D (D = 256,
    # the frozen DINOv2), and the two-stage completion-then-pose pipeline (depth-only, joint)
    "agpose_depth128": dict(arch="agpose", use_rgb=False),
    "agpose_rgbd256": dict(arch="agpose", use_rgb=True, image_encoder="dinov2"),
    "two_stage_depth128": dict(arch="two_stage"),
}


def _parse(argv):
    p = argparse.ArgumentParser(prog="bin/bench model", description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=24)
    p.add_argument("--points", type=int, default=1024)
    p.add_argument(
        "--settings", default="depth128,rgbd256", help=f"comma-separated from {sorted(SETTINGS)}"
    )
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--matmul-size", type=int, default=0, help="0: 2048 on CPU, 8192 otherwise")
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--breakdown", action="store_true", help="per-stage profile of each step")
    p.add_argument(
        "--dinov2-weights",
        default="",
        help="DINOv2 weights (model.safetensors, its folder, or .pth); empty: random weights of "
        "the variant's shapes (timing only)",
    )
    p.add_argument("--dinov2-variant", default="vits14", help="e.g. vits14 (AG-Pose), vitb14")
    p.add_argument("--tiny", action="store_true", help="tiny widths: smoke runs only")
    return p.parse_args(argv)


# Rows of --breakdown: scope names set with jax.named_scope in the network, losses and step.
STAGES = (
    *(f"pointnet2/sa{i}" for i in range(1, 5)),
    *(f"pointnet2/fp{i}" for i in range(1, 5)),
    "image_branch",
    "image_branch/dinov2",
    "encoder",
    "encoder/pe",
    "encoder/attention",
    "encoder/ffn",
    "completion/coarse",
    "completion/decoder",
    "completion/heads",
    "relation/local",
    "relation/global",
    "nocs_head",
    "umeyama",
    "size",
    "loss/com",
    "loss/score",
    "loss/corr",
    "loss/geo",
    "loss",  # every other loss term (AG-Pose's, the two-stage pipeline's)
    # AG-Pose (models/agpose.py) and the two-stage pipeline (models/two_stage.py)
    "iakd",
    "gafa",
    "reconstructor",
    "nocs",
    "estimator",
    "completion_stage",
    "pose_stage",
    "optimizer",
)


def _load():
    try:
        return f"{os.getloadavg()[0]:.1f}"
    except OSError:
        return "n/a"


def _median_time(fn, reps, kernel=None):
    """Median wall time of ``reps`` calls after a warm-up call; with a dict ``kernel``, also the
    mean minor page faults and system (kernel) CPU seconds per timed call, from getrusage."""
    import jax

    jax.block_until_ready(fn())  # warm-up (compile)
    times = []
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    if kernel is not None:
        kernel["faults"] = (r1.ru_minflt - r0.ru_minflt) / reps
        kernel["sys_s"] = (r1.ru_stime - r0.ru_stime) / reps
    return statistics.median(times)


def matmul_peak_gflops(size, reps=5):
    """Median float32 GFLOP/s of a (size x size) @ (size x size) jitted matmul."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (size, size), jnp.float32)
    f = jax.jit(lambda a, b: a @ b)
    t = _median_time(lambda: f(a, b), reps)
    return 2 * size**3 / t / 1e9


def make_batch(config, batch_size, seed=0):
    """A random batch with every key the network and the losses read (CONTRACTS.md)."""
    import jax
    import jax.numpy as jnp

    from compose_jax import ops

    k = jax.random.split(jax.random.key(seed), 6)
    b, n = batch_size, config.num_points
    rot = ops.random_rotation(k[0], (b,))
    t = jnp.concatenate([0.1 * jax.random.normal(k[1], (b, 2)), jnp.full((b, 1), 0.6)], 1)
    scale = jax.random.uniform(k[2], (b,), minval=0.1, maxval=0.3)
    model = jax.random.uniform(k[3], (b, 1024, 3), minval=-0.3, maxval=0.3)
    obs = scale[:, None, None] * jnp.einsum("bij,bnj->bni", rot, model) + t[:, None]
    batch = dict(
        points=obs[:, :n] + 0.002 * jax.random.normal(k[4], (b, n, 3)),
        category=jnp.arange(b, dtype=jnp.int32) % 6,
        rotation=rot,
        translation=t,
        scale=scale,
        size=scale[:, None] * jnp.full((b, 3), 0.577),
        model_points=model,
        model_obs=obs,
    )
    if config.use_rgb:
        s = config.image_size
        batch["rgb"] = jax.random.normal(k[5], (b, s, s, 3))
        batch["choose"] = jax.random.randint(k[5], (b, n), 0, s * s)
    return batch


def model_config(name, args):
    """The network config of a setting (tiny widths with ``--tiny``)."""
    from compose_jax import models
    from compose_jax.models.two_stage import TwoStageConfig

    kw = dict(SETTINGS[name])
    arch = kw.pop("arch", "compose")
    if kw.get("image_encoder") == "dinov2":
        kw.update(dinov2_weights=args.dinov2_weights, dinov2_variant=args.dinov2_variant)
        if args.tiny:
            kw["image_size"] = 28
    n = {} if args.tiny else {"num_points": args.points}
    if arch == "agpose":
        return (models.agpose_tiny_config if args.tiny else models.AgPoseConfig)(**n, **kw)
    if arch == "two_stage":  # P_com (64 x 16 = 1024 points at full widths) feeds AG-Pose
        front = dict(relation_encoding=False, relation_consistency=False)
        front = models.tiny_config(**front) if args.tiny else models.ComPoseConfig(**n, **front)
        pose = models.agpose_tiny_config() if args.tiny else models.AgPoseConfig()
        return TwoStageConfig(front, pose, mode="joint")
    return (models.tiny_config if args.tiny else models.ComPoseConfig)(**n, **kw)


def build_model(cfg):
    """The network of `cfg`; a DINOv2 without a weights file gets random weights (said so)."""
    from compose_jax import models

    if not (cfg.use_rgb and getattr(cfg, "image_encoder", "") == "dinov2"):
        return models.create_model(cfg, 0), ""
    if cfg.dinov2_weights:
        from compose_jax.models.dinov2_encoder import cached_weights_sha256

        sha = cached_weights_sha256(cfg.dinov2_weights)
        return models.create_model(cfg, 0), f"{cfg.dinov2_weights} (sha256 {sha[:12]}...)"
    with models.random_weights_for_benchmarks():
        model = models.create_model(cfg, 0)
    return model, "RANDOM weights of the released shapes (speed does not depend on the values)"


def _memory(compiled):
    """(argument bytes, temporary bytes) of XLA's memory analysis, NaN where not reported."""
    try:
        mem = compiled.memory_analysis()
    except Exception:  # noqa: BLE001  (not every backend implements it)
        mem = None
    if mem is None:
        return float("nan"), float("nan")
    return float(mem.argument_size_in_bytes), float(mem.temp_size_in_bytes)


def bench_setting(name, args):
    """One row: times, FLOPs and rates of the eval forward and of the train step."""
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from compose_jax import models
    from compose_jax.train.objective import loss_kwargs, objective

    cfg = model_config(name, args)
    model, weights = build_model(cfg)
    # as the trainer does: the frozen weights are an argument of their own, never differentiated,
    # never in the optimiser state, never returned
    graphdef, params, frozen, rest = nnx.split(model, nnx.Param, models.FrozenParam, ...)
    batch = make_batch(cfg, args.batch)
    kw = loss_kwargs(cfg)  # the network's own objective (train.objective), as bin/train uses it
    tx = optax.adam(1e-3)
    opt = tx.init(params)

    def merged(params, frozen, rest, train):
        m = nnx.merge(graphdef, params, frozen, rest, copy=True)
        m.train() if train else m.eval()
        return m

    def infer(params, frozen, rest, batch):
        return models.apply(merged(params, frozen, rest, False), batch)

    def loss(params, frozen, rest, batch):
        m = merged(params, frozen, rest, True)  # AG-Pose draws its augmentation from the key
        total, _ = objective(models.apply(m, batch, key=jax.random.key(0)), batch, kw)
        return total.mean(), nnx.split(m, nnx.Param, models.FrozenParam, ...)[3]

    def train_step(params, frozen, rest, opt, batch):
        (value, rest), grads = jax.value_and_grad(loss, has_aux=True)(params, frozen, rest, batch)
        with jax.named_scope("optimizer"):
            updates, opt = tx.update(grads, opt, params)
            params = optax.apply_updates(params, updates)
        return params, rest, opt, value

    row = {
        "setting": name,
        "params": models.count_params(params),
        "frozen": models.count_params(frozen),
        "weights": weights,
    }
    jobs = [("infer", infer, (params, frozen, rest, batch))]
    if not args.skip_train:
        jobs.append(("train", train_step, (params, frozen, rest, opt, batch)))
    if cfg.use_rgb and cfg.image_encoder == "dinov2":
        enc_def, enc_params, enc_frozen = nnx.split(model.image_encoder, nnx.Param, ...)

        def encoder(enc_params, enc_frozen, rgb):  # the frozen ViT + the 1x1 conv
            return nnx.merge(enc_def, enc_params, enc_frozen, copy=True)(rgb)

        jobs.append(("dinov2", encoder, (enc_params, enc_frozen, batch["rgb"])))
    for label, fn, fargs in jobs:
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(*fargs).compile()
        row[f"{label}_compile_s"] = time.perf_counter() - t0
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        row[f"{label}_flops"] = float(cost.get("flops", float("nan")))
        row[f"{label}_args_b"], row[f"{label}_temp_b"] = _memory(compiled)
        kernel = {}
        row[f"{label}_s"] = _median_time(lambda c=compiled, a=fargs: c(*a), args.reps, kernel)
        row[f"{label}_faults"], row[f"{label}_sys_s"] = kernel["faults"], kernel["sys_s"]
        row[f"{label}_load"] = _load()
        if label == "dinov2":
            continue
        if args.breakdown:
            from compose_jax import profiling

            rows, info = profiling.profile_compiled(
                compiled, fargs, stages=STAGES, reps=args.reps, warmup=0
            )
            row[f"{label}_breakdown"] = profiling.format_breakdown(
                [r for r in rows if r.total_s > 0 or r.stage == "(other)"],
                info,
                title=f"\n**{name}, {label}, B={args.batch}** (load {_load()})\n",
            )
        jnp.zeros(()).block_until_ready()
    return row


def main(argv=None):
    args = _parse(sys.argv[1:] if argv is None else argv)
    import flax
    import jax
    import optax

    names = [s for s in args.settings.split(",") if s]
    bad = [s for s in names if s not in SETTINGS]
    if bad:
        raise ValueError(f"--settings must be from {sorted(SETTINGS)}, got {bad}")
    from compose_jax._heap import keep_freed_memory

    heap = keep_freed_memory()  # as the command-line tools do (COMPOSE_JAX_KEEP_HEAP=1: on)
    dev = jax.devices()[0]
    size = args.matmul_size or (2048 if dev.platform == "cpu" else 8192)
    print(
        f"device: {dev.device_kind} ({dev.platform}, {jax.device_count()} devices), "
        f"{os.cpu_count()} CPUs, python {platform.python_version()}, jax {jax.__version__}, "
        f"flax {flax.__version__}, optax {optax.__version__}; freed memory kept in the heap: "
        f"{'yes' if heap else 'no'} (COMPOSE_JAX_KEEP_HEAP)"
    )
    peak = matmul_peak_gflops(size)
    print(f"float32 matmul {size}^2: {peak:.0f} GFLOP/s (load {_load()})")
    points = "tiny widths (--tiny: smoke run only)" if args.tiny else f"N={args.points}"
    print(f"B={args.batch}, {points}, median of {args.reps} after a warm-up call")
    if any(SETTINGS[n].get("image_encoder") == "dinov2" for n in names):
        print(f"DINOv2 {args.dinov2_variant}: {build_weights_note(args)}")
    print(
        "params: trainable (+ frozen); memory: XLA memory analysis of the compiled function, "
        "arguments and temporaries\n"
    )
    head = (
        "| setting | params | step | time (s) | inst/s | GFLOP/inst | GFLOP/s | of peak "
        "| compile (s) | load | args (MB) | temp (MB) | faults/call | sys s/call |"
    )
    print(head)
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        row = bench_setting(name, args)
        n_params = f"{row['params'] / 1e6:.2f} M"
        if row["frozen"]:
            n_params += f" (+ {row['frozen'] / 1e6:.2f} M)"
        for label in ("infer", "train", "dinov2"):
            if f"{label}_s" not in row:
                continue
            t, flops = row[f"{label}_s"], row[f"{label}_flops"]
            rate = flops / t / 1e9
            print(
                f"| {name} | {n_params} | {label} | {t:.3f} | "
                f"{args.batch / t:.1f} | {flops / args.batch / 1e9:.2f} | {rate:.0f} | "
                f"{rate / peak:.1%} | {row[f'{label}_compile_s']:.1f} | {row[f'{label}_load']} | "
                f"{row[f'{label}_args_b'] / 2**20:.0f} | {row[f'{label}_temp_b'] / 2**20:.0f} | "
                f"{row[f'{label}_faults'] / 1e3:.0f} k | {row[f'{label}_sys_s']:.2f} |",
                flush=True,
            )
        if "dinov2_s" in row:
            shares = [
                f"{row['dinov2_s'] / row[f'{label}_s']:.0%} of {label}"
                for label in ("infer", "train")
                if f"{label}_s" in row
            ]
            print(f"\n{name}: the frozen DINOv2 alone (+ 1x1 conv) takes {', '.join(shares)}")
            if row["weights"]:
                print(f"{name}: DINOv2 weights: {row['weights']}")
        for label in ("train", "infer"):
            if f"{label}_breakdown" in row:
                print(row[f"{label}_breakdown"], flush=True)
    print(f"\npeak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GB", end="")
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        print(
            f", {dev.device_kind} peak {stats['peak_bytes_in_use'] / 2**30:.2f} GB in use", end=""
        )
    print()
    return 0


def build_weights_note(args):
    if args.dinov2_weights:
        return f"weights {args.dinov2_weights}"
    return (
        "RANDOM weights of the released shapes (no --dinov2-weights; speed and memory do not "
        "depend on the values)"
    )


if __name__ == "__main__":
    sys.exit(main())
