"""Where a mesh folder lies in the procedural shape family, and how a model fares per mesh.

python scripts/shape_coverage.py --meshes data/real_meshes \
    [--instances RUN/eval_meshes/instances_plain.jsonl] [--family_count 200] \
    [--family base|wide] [--out FILE]

Prints (or writes) the table of ``compose_jax.data.shape_coverage.coverage_report``: each
mesh's shape descriptors with their percentile among the procedural training shapes of its
category, and with --instances (``bin/evaluate`` on ``data.dataset=meshes`` writes it) the
mesh's pass rates and median errors.
"""

import argparse
import functools
import sys

from compose_jax.data.meshes import MeshOptions, load_mesh_library
from compose_jax.data.shape_coverage import coverage_report
from compose_jax.data.shapes import SHAPE_FAMILIES, make_shape
from compose_jax.evaluators.breakdown import read_records


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", required=True, help="mesh folder (a sub-folder per category)")
    ap.add_argument(
        "--instances", default="", help="instances_plain.jsonl of bin/evaluate on the folder"
    )
    ap.add_argument("--family_count", type=int, default=200, help="procedural shapes per category")
    ap.add_argument("--family", default="base", choices=SHAPE_FAMILIES, help="procedural family")
    ap.add_argument("--out", default="", help="write the markdown here instead of stdout")
    args = ap.parse_args(argv)
    library = load_mesh_library(MeshOptions(args.meshes))
    for line in library.report():
        print(line, file=sys.stderr)
    records = read_records(args.instances) if args.instances else None
    family = functools.partial(make_shape, family=args.family)
    text = coverage_report(library, instances=records, family_count=args.family_count,
                           family=family)  # fmt: skip
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    else:
        print(text)


if __name__ == "__main__":
    main()
