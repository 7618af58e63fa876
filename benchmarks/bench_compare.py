"""Before/after in one run: a benchmark at a base revision and at the working tree, alternately.

    bin/bench compare --base c29d07c model --settings depth128 --reps 5
    bin/bench compare --base 487ff1e --rounds 3 ops

A shared, noisy machine makes figures from different runs hard to compare; this checks the base
revision out into a temporary git worktree and runs ``benchmarks/bench_NAME.py ARGS`` from it and
from the working tree in turn (``--rounds`` times each, base first), every run in a fresh process
with that tree's package first on ``PYTHONPATH``. The outputs are printed one after the other,
labelled, with the machine load before each. Nothing is installed; the base must import with the
dependencies of the current environment.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _run(tree: pathlib.Path, name: str, args: list[str]) -> str:
    script = tree / "benchmarks" / f"bench_{name}.py"
    if not script.exists():
        return f"(no benchmarks/bench_{name}.py at this revision)\n"
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")])
    )
    out = subprocess.run(
        [sys.executable, str(script), *args], cwd=tree, env=env, capture_output=True, text=True
    )
    text = out.stdout
    if out.returncode:
        text += f"\n(exit {out.returncode})\n{out.stderr[-2000:]}"
    return text


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bin/bench compare", description=__doc__.splitlines()[0])
    p.add_argument("--base", required=True, help="git revision to compare against")
    p.add_argument("--rounds", type=int, default=2, help="runs of each tree, alternating")
    p.add_argument("name", help="benchmark name (ops, model, train, data)")
    p.add_argument("args", nargs=argparse.REMAINDER, help="arguments of that benchmark")
    a = p.parse_args(argv)
    if a.rounds < 1:
        raise ValueError(f"--rounds must be >= 1, got {a.rounds}")
    rev = subprocess.run(
        ["git", "rev-parse", "--short", a.base], cwd=ROOT, capture_output=True, text=True
    )
    if rev.returncode:
        raise ValueError(f"--base {a.base!r} is not a revision of {ROOT}: {rev.stderr.strip()}")
    head = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="compose_jax_base_") as tmp:
        base = pathlib.Path(tmp) / "base"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(base), a.base],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
        try:
            for r in range(a.rounds):
                for label, tree in ((f"base {rev.stdout.strip()}", base), (f"HEAD {head}+", ROOT)):
                    load = os.getloadavg()[0]
                    print(f"\n===== {label}, round {r + 1} (load {load:.1f}) =====", flush=True)
                    print(_run(tree, a.name, a.args), flush=True)
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, capture_output=True
            )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
