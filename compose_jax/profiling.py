"""Per-stage time breakdown of a compiled XLA program from a real ``jax.profiler`` trace.

How it works: the code to profile marks its stages with ``jax.named_scope`` (the ComPose network,
its losses and the train step do). XLA keeps the scope path in each HLO instruction's
``metadata={op_name="jit(f)/jvp(stage)/..."}``; in the backward pass the same path appears inside
``transpose(...)``. The XLA CPU/GPU runtime records one trace event per executed thunk, named by
its HLO instruction. This module runs the compiled program under ``jax.profiler.trace``, reads the
Perfetto JSON the profiler writes, takes each thunk's *self* time (nested thunks of loops
subtracted), maps the thunk to its instruction's scope path, and sums per (stage, direction).

    compiled = jax.jit(step).lower(*args).compile()
    rows, info = profile_compiled(compiled, args, reps=3)
    print(format_breakdown(rows, info))

Only names listed in ``stages`` (outermost first match on the scope path) become rows; everything
else is ``(other)``. Nothing here changes the program: named scopes are metadata only.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=.*?metadata=\{[^}]*op_name=\"([^\"]*)\"")


class StageTime(NamedTuple):
    """Seconds per call spent in one stage (self time of its thunks, summed over threads)."""

    stage: str
    forward_s: float
    backward_s: float

    @property
    def total_s(self) -> float:
        return self.forward_s + self.backward_s


class ProfileInfo(NamedTuple):
    wall_s: float  # median wall time per call, measured outside the trace
    traced_s: float  # summed thunk self time per call (all threads)
    main_thread_s: float  # thunk self time per call on the busiest thread
    reps: int


def instruction_scopes(hlo_text: str) -> dict[str, str]:
    """``{instruction name: op_name metadata}`` of every instruction of an HLO module text."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def _strip_transforms(path: str) -> tuple[list[str], bool]:
    """Scope names of an op_name path, and whether it lies in a backward (transpose) pass."""
    backward = "transpose(" in path
    names = []
    for part in path.split("/"):
        # jvp(stage), transpose(jvp(stage)), checkpoint(...), remat(...) -> stage
        while True:
            m = re.fullmatch(r"[\w\-]+\((.*)\)", part)
            if not m:
                break
            part = m.group(1)
        names.append(part)
    return names, backward


def classify(path: str, stages: Sequence[str]) -> tuple[str, bool]:
    """(stage, backward) of an op_name path.

    The stage is the innermost scope (or trailing run of scopes, e.g. ``"pointnet2/sa1"``) of the
    path that is listed in ``stages``; ``"(other)"`` when none is.
    """
    names, backward = _strip_transforms(path)
    wanted = set(stages)
    found = "(other)"
    for i in range(len(names)):
        for j in range(i + 1):
            if "/".join(names[j : i + 1]) in wanted:
                found = "/".join(names[j : i + 1])
    return found, backward


def _thunk_self_times(events: list[dict], module: str) -> tuple[dict[str, float], dict[int, float]]:
    """Self time (s) per HLO instruction name over all executions of ``module``, and the total
    per thread. A thunk's self time is its duration minus that of the thunks nested in it on the
    same thread (the body of a while loop runs inside the loop's thunk)."""
    by_tid = collections.defaultdict(list)
    for e in events:
        if e.get("ph") != "X":
            continue
        args = e.get("args") or {}
        if args.get("hlo_module") != module or "hlo_op" not in args:
            continue
        by_tid[e["tid"]].append((float(e["ts"]), float(e["dur"]), args["hlo_op"]))
    totals: dict[str, float] = collections.defaultdict(float)
    per_thread = {}
    for tid, evs in by_tid.items():
        evs.sort(key=lambda x: (x[0], -x[1]))
        stack: list[tuple[float, str]] = []  # (end time, name) of the open thunks
        thread_total = 0.0
        for ts, dur, name in evs:
            while stack and stack[-1][0] <= ts:
                stack.pop()
            if stack:
                totals[stack[-1][1]] -= dur * 1e-6
            else:
                thread_total += dur * 1e-6
            totals[name] += dur * 1e-6
            stack.append((ts + dur, name))
        per_thread[tid] = thread_total
    return dict(totals), per_thread


def profile_compiled(
    compiled, args: Sequence, *, stages: Sequence[str], reps: int = 3, warmup: int = 1
) -> tuple[list[StageTime], ProfileInfo]:
    """Runs ``compiled(*args)`` ``reps`` times under the profiler; per-stage seconds per call.

    Args:
      compiled: a ``jax.stages.Compiled`` (``jax.jit(f).lower(*args).compile()``).
      args: its arguments (not donated: the program is called several times).
      stages: scope names to report, e.g. ``("pointnet2/sa1", "encoder", "loss/com")``.
      reps: traced calls; the result is their mean. Wall time is the median of ``reps`` untraced
        calls.
      warmup: untraced calls first.

    Returns:
      (rows in ``stages`` order plus ``(other)``, ProfileInfo).
    """
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    for _ in range(warmup):
        jax.block_until_ready(compiled(*args))
    walls = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        walls.append(time.perf_counter() - t0)
    hlo_text = compiled.as_text()
    scopes = instruction_scopes(hlo_text)
    module = _module_name(hlo_text)
    with tempfile.TemporaryDirectory(prefix="compose_jax_trace_") as tmp:
        jax.profiler.start_trace(tmp, create_perfetto_trace=True)
        try:
            for _ in range(reps):
                jax.block_until_ready(compiled(*args))
        finally:
            jax.profiler.stop_trace()
        files = glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True)
        if not files:
            raise RuntimeError(f"the profiler wrote no Perfetto trace under {tmp}")
        with gzip.open(files[0], "rt") as f:
            data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    per_op, per_thread = _thunk_self_times(events, module)
    traced = sum(per_thread.values())
    acc = {s: [0.0, 0.0] for s in (*stages, "(other)")}
    for op, seconds in per_op.items():
        stage, backward = classify(scopes.get(op, ""), stages)
        acc[stage][1 if backward else 0] += seconds / reps
    rows = [StageTime(s, f, b) for s, (f, b) in acc.items()]
    walls.sort()
    info = ProfileInfo(
        wall_s=walls[len(walls) // 2],
        traced_s=traced / reps,
        main_thread_s=max(per_thread.values(), default=0.0) / reps,
        reps=reps,
    )
    return rows, info


def _module_name(hlo_text: str) -> str:
    m = re.search(r"^HloModule\s+([\w.\-]+)", hlo_text, re.M)
    if not m:
        raise ValueError("not an HLO module text (no 'HloModule' line)")
    return m.group(1)


def format_breakdown(
    rows: Sequence[StageTime], info: ProfileInfo, *, title: str = "", min_share: float = 0.0
) -> str:
    """A Markdown table: stage, forward ms, backward ms, total ms, share of the traced total."""
    total = sum(r.total_s for r in rows) or 1.0
    lines = []
    if title:
        lines.append(title)
    lines.append("| stage | forward (ms) | backward (ms) | total (ms) | share |")
    lines.append("|---|---:|---:|---:|---:|")
    for r in rows:
        share = r.total_s / total
        if share < min_share and r.stage != "(other)":
            continue
        lines.append(
            f"| {r.stage} | {1e3 * r.forward_s:.1f} | {1e3 * r.backward_s:.1f} | "
            f"{1e3 * r.total_s:.1f} | {share:.1%} |"
        )
    fwd = sum(r.forward_s for r in rows)
    bwd = sum(r.backward_s for r in rows)
    lines.append(f"| **sum** | {1e3 * fwd:.1f} | {1e3 * bwd:.1f} | {1e3 * (fwd + bwd):.1f} | |")
    lines.append(
        f"\nwall time per call {1e3 * info.wall_s:.1f} ms (median of {info.reps}); thunk self "
        f"time summed over threads {1e3 * info.traced_s:.1f} ms, busiest thread "
        f"{1e3 * info.main_thread_s:.1f} ms"
    )
    return "\n".join(lines)
