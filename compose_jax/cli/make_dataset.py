"""Pre-generate category-level data: sample shards or a CAMERA25-layout export, from the
procedural shapes or from a folder of meshes (docs/meshes.md).

```
bin/make_dataset --out data/proc_train --split train --num_frames 20000 --workers 2
bin/make_dataset --out data/nocs_like --format camera25 --split val --num_frames 500
bin/make_dataset --meshes my_meshes --preview my_meshes.png      (check the orientations first)
bin/make_dataset --meshes my_meshes --orient mug=up:+z,front:-y --out data/mesh_train
```
"""

import argparse
import os
import sys
import time


def _parser():
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", help="output folder (shards or the CAMERA25 layout)")
    p.add_argument("--format", choices=("shards", "camera25"), default="shards")
    p.add_argument("--split", choices=("train", "val", "test"), default="train")
    p.add_argument("--num_frames", type=int, default=1000)
    p.add_argument("--frames_per_shard", type=int, default=64)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--intrinsics", choices=("camera25", "real275"), default="camera25")
    p.add_argument("--num_points", type=int, default=1024)
    p.add_argument("--num_model_points", type=int, default=1024)
    p.add_argument("--rgb", action="store_true", help="also store 224x224 crops and choose indices")
    m = p.add_argument_group("meshes (docs/meshes.md)")
    m.add_argument("--meshes", help="folder with a sub-folder per category of mesh files")
    m.add_argument("--orient", action="append", default=[], metavar="[CATEGORY=]SPEC",
                   help="orientation convention, e.g. mug=up:+z,front:-y or shapenet (all "
                        "categories); sidecar <name>.orient.json files override it")  # fmt: skip
    m.add_argument("--strict", action="store_true", help="stop at the first broken mesh")
    m.add_argument("--max_nonmanifold", type=float, default=0.05,
                   help="accepted fraction of edges shared by 3+ faces")  # fmt: skip
    m.add_argument("--preview", metavar="PNG", help="write the orientation preview sheet")
    m.add_argument("--preview_max", type=int, default=64, help="meshes drawn in the preview")
    return p


def _orientation(items):
    """--orient values -> ((category or "*", spec), ...); a bad category is an error."""
    from compose_jax.data import CATEGORIES

    out = []
    for item in items:
        key, spec = item.split("=", 1) if "=" in item else ("*", item)
        if key != "*" and key not in CATEGORIES:
            raise ValueError(f"--orient {item!r}: unknown category {key!r} (expected {CATEGORIES})")
        out.append((key, spec))
    return tuple(out)


def _dataset(args):
    from compose_jax.data import ProceduralDataset
    from compose_jax.data.mesh_dataset import MeshDataset

    kwargs = dict(split=args.split, seed=args.seed, image_size=(args.height, args.width),
                  intrinsics=args.intrinsics, num_points=args.num_points,
                  num_model_points=args.num_model_points, with_rgb=args.rgb, augment=False)  # fmt: skip
    if not args.meshes:
        return ProceduralDataset(**kwargs)
    ds = MeshDataset(mesh_root=os.path.abspath(args.meshes), strict=args.strict,
                     orientation=_orientation(args.orient),
                     max_nonmanifold=args.max_nonmanifold, **kwargs)  # fmt: skip
    _ = ds.library  # load (and validate) once here: strict errors and the report come first
    return ds


def _generate(args, ds):
    from tqdm import tqdm

    from compose_jax.data.nocs_writer import export_camera25
    from compose_jax.data.shards import write_shards

    print(f"make_dataset: {args.format} {args.split} x{args.num_frames} -> {args.out} "
          f"({args.workers} workers)")  # fmt: skip
    t0 = time.time()
    with tqdm(total=args.num_frames, unit="frame") as bar:
        if args.format == "shards":
            index = write_shards(ds, args.out, args.num_frames, frames_per_shard=args.frames_per_shard,
                                 num_workers=args.workers, progress=bar.update)  # fmt: skip
            n = sum(index["shard_sizes"])
            print(f"{n} samples, {index['skipped']} instances skipped (<= 16 valid pixels)")
        else:
            split = "val" if args.split != "train" else "train"
            export_camera25(ds, args.out, args.num_frames, split=split,
                            with_detections=split == "val", progress=bar.update)  # fmt: skip
            n = args.num_frames
    dt = time.time() - t0
    unit = "samples" if args.format == "shards" else "frames"
    print(f"done in {dt:.1f} s: {n / dt:.1f} {unit}/s with {args.workers} workers")


def main(argv=None):
    p = _parser()
    args = p.parse_args(argv)
    if not args.out and not (args.meshes and args.preview):
        p.error("--out is required (only --meshes with --preview may go without it)")
    if (args.preview or args.orient or args.strict) and not args.meshes:
        p.error("--preview, --orient and --strict need --meshes")
    try:
        ds = _dataset(args)
        if args.meshes:
            print("\n".join(ds.library.report()))
        if args.preview:
            from compose_jax.data.mesh_preview import preview_sheet

            n = preview_sheet(ds.library, args.preview, max_meshes=args.preview_max)
            print(f"preview: {n} meshes -> {args.preview}")
    except ValueError as e:  # bad folder, orientation or (strict) broken mesh: one line
        print(f"make_dataset: error: {e}", file=sys.stderr)
        return 2
    if args.out:
        _generate(args, ds)
        if args.meshes:  # the broken-mesh report again, at the end of a long run
            print("\n".join(ds.library.report()))
    return 0


def run() -> None:
    """Entry point of `compose-make-dataset` (and `bin/make_dataset`)."""
    sys.exit(main())


if __name__ == "__main__":
    run()
