"""The comparison run: every system trained at one budget, evaluated and timed the same way.

Each system is one or two ordinary training runs (``train.train_and_evaluate``, one at a time,
each in its own workdir under ``out/``), then ``inference.evaluate_checkpoint`` on the same
procedural test frames, plain and with OccAug, with the speed measured by the same code
(``inference.speed``: batch 1 and ``speed_batch``, compile excluded). A finished system leaves
``out/rows/<system>.json``; a re-run skips it when its budget is the same, and an interrupted
training resumes from its newest checkpoint. ``results_from`` names a folder of such rows (e.g.
committed ones) that count as finished, so a later session on a fresh machine goes on.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import ml_collections

from compose_jax.compare.report import LABELS, SYSTEMS, write_report

ROWS = "rows"
STAGE1_WEIGHTS = "completion.npz"


class Stage(NamedTuple):
    """One training run of a system: its workdir name, config, and what to do once trained."""

    name: str
    config: ml_collections.ConfigDict
    after: Callable[[str], None] | None = None


def with_budget(base, *, steps: int, batch_size: int, seed: int) -> ml_collections.ConfigDict:
    """A copy of ``base`` at the shared budget (steps, batch, seed for weights and data); the
    warm-up, validation and checkpoint intervals are capped at the run length."""
    c = ml_collections.ConfigDict(base.to_dict())
    c.train.num_steps, c.data.batch_size = int(steps), int(batch_size)
    c.seed, c.data.seed = int(seed), int(seed)
    c.optim.warmup_steps = min(int(c.optim.warmup_steps), int(steps))
    c.train.checkpoint_every = min(int(c.train.checkpoint_every), int(steps))
    c.train.eval_every = min(int(c.train.eval_every), int(steps))
    return c


# data settings that do not change what the network sees (where files are, how many loaders)
_NOT_STREAM = ("root", "roots", "num_workers", "prefetch")
# knobs added after rows were recorded, left out at their default so those rows keep their digest
_NEUTRAL = {"shape_family": "base"}


def stream_id(base: ml_collections.ConfigDict) -> dict[str, str]:
    """The training stream of a base config, for the budget: "clutter" or "plain" (any
    ``data.clutter`` knob on) and a digest of its ``data`` section (paths and loader counts
    left out), so rows trained on another stream are never taken as finished."""
    from compose_jax.data.clutter import CLUTTER_DEFAULTS

    data = {k: v for k, v in base.data.to_dict().items()
            if k not in _NOT_STREAM and not (k in _NEUTRAL and v == _NEUTRAL[k])}  # fmt: skip
    clutter = dict(base.data.get("clutter", {}))
    on = any(clutter.get(k) != v for k, v in CLUTTER_DEFAULTS.items())
    text = json.dumps(data, sort_keys=True, default=list)
    return {"stream": "clutter" if on else "plain",
            "digest": hashlib.sha256(text.encode()).hexdigest()[:12]}  # fmt: skip


def system_stages(system: str, base: ml_collections.ConfigDict, out_dir: str) -> list[Stage]:
    """The training runs of ``system`` (``report.SYSTEMS``) from a depth-only ComPose ``base``
    already at the budget (``with_budget``)."""
    from compose_jax.train.config import apply_variants

    def variant(name):
        return apply_variants(ml_collections.ConfigDict(base.to_dict()), name)

    if system == "compose":
        return [Stage("compose", variant(""))]
    if system == "agpose":
        return [Stage("agpose", variant("agpose"))]
    if system == "oracle":
        c = variant("agpose")
        c.data.input_cloud = "complete"
        return [Stage("oracle", c)]
    if system == "two_stage_joint":
        return [Stage("two_stage_joint", variant("two_stage_joint"))]
    if system == "two_stage_separate":
        weights = os.path.join(os.path.abspath(out_dir), "two_stage_stage1", STAGE1_WEIGHTS)
        stage2 = variant("two_stage_separate")
        stage2.model.stage1_weights = weights
        return [
            Stage("two_stage_stage1", variant("completion_only"), after=export_stage1(weights)),
            Stage("two_stage_separate", stage2),
        ]
    raise ValueError(f"systems: unknown {system!r}; known: {SYSTEMS}")


def export_stage1(path: str) -> Callable[[str], None]:
    """After stage 1: its trained completion weights -> ``path`` (unless already there)."""

    def export(workdir: str) -> None:
        if os.path.isfile(path):
            return
        from compose_jax.models.two_stage import save_completion_weights
        from compose_jax.train import restore_run

        model, _, _ = restore_run(workdir)
        save_completion_weights(model, path)

    return export


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "load average: {:.2f}, {:.2f}, {:.2f}".format(*os.getloadavg())


def _speed_row(speed: dict[str, Any]) -> dict[str, Any]:
    res = speed["results"]
    return {
        "device": speed["device"],
        "instances_per_s": {str(r["batch_size"]): r["instances_per_s"] for r in res},
        "ms_per_instance": {str(r["batch_size"]): r["ms_per_instance"] for r in res},
        "compile_s": {str(r["batch_size"]): r["compile_ms"] / 1e3 for r in res},
    }


def evaluate_row(workdir: str, out_dir: str, *, num_frames: int, occlusion: float,
                 speed_batch: int, progress: bool) -> dict[str, Any]:  # fmt: skip
    """Scores of one trained system: mean APs plain / OccAug and its speed."""
    from compose_jax.inference.evaluate import evaluate_checkpoint

    summary = evaluate_checkpoint(
        workdir, out_dir=out_dir, num_frames=num_frames, occlusion=occlusion,
        batch_size=speed_batch, speed=True, progress=progress,
    )  # fmt: skip
    return {
        "step": summary["step"],
        "plain": summary["plain"]["table_percent"]["mean"],
        "occaug": summary["occaug"]["table_percent"]["mean"],
        "speed": _speed_row(summary["speed"]),
        "eval_dir": os.path.abspath(out_dir),
    }


def _read_row(path: str, budget: dict) -> dict | None:
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        row = json.load(f)
    return row if row.get("budget") == budget else None


class UnfinishedStage(RuntimeError):
    """A training stage returned before its budget (stopped by a signal): nothing is scored."""


def run_system(system: str, base, out_dir: str, budget: dict, *, progress: bool = True) -> dict:
    """Trains (or resumes) every stage of ``system``, evaluates it, writes its row JSON."""
    from compose_jax.train import train_and_evaluate

    stages, log = system_stages(system, base, out_dir), []
    for stage in stages:
        workdir = os.path.join(out_dir, stage.name)
        before, start = _uptime(), time.time()
        state = train_and_evaluate(stage.config, workdir)
        if int(state.step) < int(stage.config.train.num_steps):  # stopped by a signal
            raise UnfinishedStage(
                f"{system}: stage {stage.name} stopped at step {int(state.step)} of "
                f"{int(stage.config.train.num_steps)} ({workdir}); run the same command again "
                "to resume it (no row is written for an unfinished system)"
            )
        log.append({"stage": stage.name, "workdir": os.path.abspath(workdir),
                    "train_wall_s": time.time() - start, "uptime_before": before,
                    "uptime_after": _uptime()})  # fmt: skip
        if stage.after is not None:
            stage.after(workdir)
    last = os.path.join(out_dir, stages[-1].name)
    row = {"system": system, "label": LABELS[system], "budget": budget, "training": log}
    row |= evaluate_row(last, os.path.join(out_dir, "eval", system),
                        num_frames=budget["num_frames"], occlusion=budget["occlusion"],
                        speed_batch=budget["speed_batch"], progress=progress)  # fmt: skip
    os.makedirs(os.path.join(out_dir, ROWS), exist_ok=True)
    with open(os.path.join(out_dir, ROWS, f"{system}.json"), "w") as f:
        json.dump(row, f, indent=1)
    return row


def run_comparison(
    out_dir: str,
    base: ml_collections.ConfigDict,
    *,
    systems: Sequence[str] = SYSTEMS,
    steps: int,
    batch_size: int,
    seed: int = 0,
    num_frames: int = 200,
    occlusion: float = 0.25,
    speed_batch: int = 24,
    results_from: str | None = None,
    progress: bool = True,
) -> dict[str, dict]:
    """Every system in ``systems`` at one budget; writes ``out_dir/compare.md``.

    Args:
      out_dir: one workdir per training run, ``rows/``, ``eval/``, compare.md and the PNG.
      base: a depth-only ComPose run config (e.g. configs/default.py:depth).
      systems: a subset of ``report.SYSTEMS``.
      steps: training steps of every run (the shared budget).
      batch_size: batch size of every training run.
      seed: seed of every training run.
      num_frames: procedural test frames (the same for every system).
      occlusion: OccAug fraction of the second pass.
      speed_batch: the larger batch of the speed measurement (and of the evaluation).
      results_from: a folder with ``rows/*.json`` of finished systems (same budget) to reuse.

    Returns:
      {system: row} of the systems measured (this run or earlier): those of ``systems`` first,
      then every other system with a finished row at the same budget, which the report holds too.
    """
    unknown = [s for s in systems if s not in SYSTEMS]
    if unknown:
        raise ValueError(f"systems: unknown {unknown}; known: {SYSTEMS}")
    if base.model.get("use_rgb", False):
        raise ValueError("base config: the comparison is depth-only (model.use_rgb=True given)")
    base = with_budget(base, steps=steps, batch_size=batch_size, seed=seed)
    budget = {"steps": int(steps), "batch_size": int(batch_size), "seed": int(seed),
              "num_frames": int(num_frames), "occlusion": float(occlusion),
              "speed_batch": int(speed_batch), "data": stream_id(base)}  # fmt: skip
    os.makedirs(os.path.join(out_dir, ROWS), exist_ok=True)

    def finished(system):
        path = os.path.join(out_dir, ROWS, f"{system}.json")
        if results_from and _read_row(path, budget) is None:
            src = os.path.join(results_from, ROWS, f"{system}.json")
            if _read_row(src, budget) is not None:
                shutil.copyfile(src, path)
        return _read_row(path, budget)

    rows = {}
    for system in systems:
        row = finished(system)
        rows[system] = row if row is not None else run_system(
            system, base, out_dir, budget, progress=progress
        )  # fmt: skip
    # the report holds every system finished at this budget, not only those run now: one
    # system per session (`--systems agpose --results_from ...`) still gives the whole table
    for system in SYSTEMS:
        if system not in rows and (row := finished(system)) is not None:
            rows[system] = row
    write_report({s: rows[s] for s in SYSTEMS if s in rows}, out_dir)
    return rows
