"""Checkpoint evaluation: `bin/evaluate --config ... --workdir ... [--checkpoint STEP]`, or of an
exported model: `bin/evaluate --model DIR` (the same code path, see `runs.open_model`).

Runs a trained model on the test frames (plain and with OccAug), writes one result pickle per
frame in the published format, and reports the NOCS table, the OccAug drop, the completion
metrics, AP curves and a sheet of examples. Host-side loop; the network runs jitted.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from compose_jax.evaluators.breakdown import (
    breakdown_markdown,
    failure_causes,
    frame_records,
    pass_rates,
    read_records,
    write_records,
)
from compose_jax.evaluators.completion import CompletionEvaluator, match_detections
from compose_jax.evaluators.nocs import NocsEvaluator
from compose_jax.evaluators.occlusion import occlusion_table_markdown, relative_drop
from compose_jax.evaluators.results_io import write_result_pickle
from compose_jax.evaluators.tables import (
    completion_class_table_markdown,
    completion_table_markdown,
    nocs_table_markdown,
)
from compose_jax.inference.frames import TEST_SPLITS, Frame, make_frames, sim_rt

log = logging.getLogger("compose_jax.inference")


def frame_result(frame: Frame, out: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The published per-image result dict of a frame and the network outputs of its inputs."""
    n = len(frame.inputs)
    scale = out["scale"] if n else np.zeros(0)
    result = dict(frame.gt)
    result.update(
        pred_class_ids=np.array([int(x["category"]) + 1 for x in frame.inputs], np.int32),
        pred_scores=np.array([float(x["score"]) for x in frame.inputs], np.float32),
        pred_bboxes=np.array([np.asarray(x["bbox"]) for x in frame.inputs]).reshape(n, 4),
        pred_RTs=np.array(
            [sim_rt(out["rotation"][i], out["translation"][i], scale[i]) for i in range(n)]
        ).reshape(n, 4, 4),  # fmt: skip
        pred_scales=(out["size"] / scale[:, None]).reshape(n, 3) if n else np.zeros((0, 3)),
    )
    return result


def _example(frame: Frame, x: dict, out: dict, i: int) -> dict[str, Any]:
    ex = {"points": x["points"], "c_kpt": out["c_kpt"][i], "p_kpt": out["p_kpt"][i],
          "p_com": out["p_com"][i], "pred_rotation": out["rotation"][i],
          "pred_translation": out["translation"][i], "pred_size": out["size"][i],
          "title": frame.name.removeprefix("results_").removesuffix(".pkl")}  # fmt: skip
    if "gt_index" in x:
        j = int(x["gt_index"])
        rt, unit = frame.gt["gt_RTs"][j], frame.gt["gt_scales"][j]
        s = np.cbrt(np.linalg.det(rt[:3, :3]))
        ex.update(gt_rotation=rt[:3, :3] / s, gt_translation=rt[:3, 3], gt_size=unit * s)
    if frame.color is not None:
        ex.update(rgb=frame.color(), intrinsics=frame.intrinsics)
    return ex


def run_pass(predictor, frames, results_dir: str, *, preset: str, iou_mode: str, tie_order: str,
             num_examples: int = 0, progress: bool = False,
             instances_path: str | None = None):  # fmt: skip
    """Predicts every frame, writes its pickle, and returns (NocsMetrics, CompletionMetrics, examples).

    With `instances_path`, where the inputs carry their GT row (GT-mask sources), also writes
    the per-instance errors there (`evaluators.breakdown`; nothing for detections). It is not
    put in `results_dir`, which holds only the result pickles."""
    os.makedirs(results_dir, exist_ok=True)
    nocs = NocsEvaluator(preset, iou_mode=iou_mode, tie_order=tie_order)
    completion = CompletionEvaluator(nocs.preset.class_names)
    examples: list[dict[str, Any]] = []
    records = []
    sym_kw = dict(class_names=nocs.preset.class_names, symmetric_classes=nocs.preset.symmetric,
                  mug_rule=nocs.preset.mug_rule)  # fmt: skip
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc=os.path.basename(results_dir), unit="frame")
    for frame, out in predict_frames(predictor, frames):
        result = frame_result(frame, out)
        path = os.path.join(results_dir, frame.name)
        write_result_pickle(path, result)
        nocs.add(result, where=path)
        inputs = frame.inputs
        if frame.gt_models is not None:  # detections: the GT each is matched to, as the pose APs
            inputs = _match_to_gt(frame, result, completion, nocs)
        else:  # GT masks: every input is its GT instance
            records += frame_records(frame.name, result, inputs, **sym_kw)
        with_gt = [i for i, x in enumerate(inputs) if "model_obs" in x]
        if with_gt:
            completion.add(out["p_com"][with_gt],
                           np.stack([inputs[i]["model_obs"] for i in with_gt]),
                           np.array([inputs[i]["scale"] for i in with_gt]),
                           np.array([inputs[i]["category"] for i in with_gt]))  # fmt: skip
        for i, x in enumerate(inputs):
            if len(examples) < num_examples:
                examples.append(_example(frame, x, out, i))
    if records and instances_path:
        write_records(records, instances_path)
    return nocs.compute(), completion.compute(), examples


def predict_frames(predictor, frames: Iterable[Frame]) -> Iterator[tuple[Frame, dict]]:
    """(frame, network outputs of its inputs) for every frame, in order.

    A `Predictor` pads every call to its `batch_size`; a frame holds one to a few instances, so
    calling it frame by frame would run mostly padding (a procedural test frame has 1.6
    instances: 93 % of a batch of 24). The inputs of consecutive frames are therefore pooled
    into one call of at most `batch_size` instances (a frame larger than that alone is split by
    the predictor) and the outputs handed back per frame. In eval mode every instance's outputs
    depend on its own input only, so the pooling changes no number (tested bitwise). A callable
    without a `batch_size` attribute is called once per frame.
    """
    size = int(getattr(predictor, "batch_size", 0) or 0)
    if size <= 1:
        for frame in frames:
            yield frame, predictor(frame.inputs)
        return
    pending: list[Frame] = []
    count = 0
    for frame in frames:
        if pending and count + len(frame.inputs) > size:
            yield from _pooled(predictor, pending)
            pending, count = [], 0
        pending.append(frame)
        count += len(frame.inputs)
    if pending:
        yield from _pooled(predictor, pending)


def _pooled(predictor, frames: list[Frame]) -> Iterator[tuple[Frame, dict]]:
    out = predictor([x for f in frames for x in f.inputs])
    start = 0
    for frame in frames:
        n = len(frame.inputs)
        yield frame, {k: v[start : start + n] for k, v in out.items()}
        start += n


def _match_to_gt(frame: Frame, result: dict, completion: CompletionEvaluator,
                 nocs: NocsEvaluator) -> list[dict[str, Any]]:  # fmt: skip
    """The inputs of a detection frame, each matched one with its GT row (`gt_index`) and that
    row's completion target (`model_obs`, `scale`); the unmatched ones (no GT of their class at
    3-D IoU > 0.1 with their predicted box) and those whose GT row has no labelled instance are
    counted in `completion` as skipped."""
    rows = match_detections(result, preset=nocs.preset, iou_mode=nocs.iou_mode,
                            tie_order=nocs.tie_order)  # fmt: skip
    inputs = []
    for x, g in zip(frame.inputs, rows):
        target = frame.gt_models[g] if g >= 0 else None
        if g < 0:
            completion.skip("unmatched")
        elif target is None:
            completion.skip("no_gt_model")
        inputs.append(x if g < 0 else dict(x, gt_index=int(g), **(target or {})))
    return inputs


def evaluate_checkpoint(
    workdir: str | None = None, *, config=None, step: int | None = None,
    out_dir: str | None = None, num_frames: int = 100, occlusion: float = 0.25,
    preset: str | None = None, iou_mode: str = "legacy", tie_order: str = "stable",
    batch_size: int = 8, num_examples: int = 4, speed: bool = False, progress: bool = True,
    model_dir: str | None = None, dinov2_weights: str | None = None, split: str = "test",
    size_from: str | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Evaluates the checkpoint of `workdir` (or the exported model `model_dir`) and writes
    everything to `out_dir`.

    Args:
      workdir: training folder (`checkpoints/` inside); or
      model_dir: an export folder (bin/export); exactly one of the two.
      config: a run ConfigDict whose `data` section picks the test set; default: the run's own.
      step: checkpoint step; default the newest (workdir only).
      out_dir: default `workdir/eval_<step>`, or `runs/eval_<folder name>` in the current
        directory for `model_dir` (an export folder may be read-only or in the repository).
      dinov2_weights: the DINOv2 file of a network with the frozen DINOv2 (see `open_model`).
      num_frames: test frames (procedural; a cap for the real datasets).
      occlusion: OccAug mask fraction for the second pass (the paper: 0.25); 0 skips it.
      split: "test", or "clutter" (procedural: the harder split, docs/data.md §2.1; the default
        out_dir then ends in `_clutter`).
      preset, iou_mode, tie_order: see `NocsEvaluator`; preset None picks "housecat6d" for
        HouseCat6D and "dpdn" otherwise; tie order "stable" by default here (GT-mask detections
        all have score 1).
      batch_size: padded inference batch.
      num_examples: instances in the example sheet.
      speed: also time the network at batch 1 and `batch_size` (see `speed.measure_speed`).
      size_from: a ComPose network's size rule (`models.config.SIZE_SOURCES`) instead of the one
        it was trained with: the size is read off the outputs after the fit and no loss sees
        it, so any rule applies to a trained network (docs/evaluation.md, "The size rule").

    Returns:
      the dict written to `metrics.json`, plus "out_dir".
    """
    if split not in TEST_SPLITS:
        raise ValueError(f"split: expected one of {TEST_SPLITS}, got {split!r}")
    from compose_jax.inference.predictor import Predictor
    from compose_jax.inference.runs import open_model
    from compose_jax.train import model_config

    # a corrupt checkpoint or export is a one-line ValueError
    run = open_model(workdir, model_dir=model_dir, step=step, dinov2_weights=dinov2_weights)
    model, run_config, step = run.model, run.config, run.step  # the step actually restored
    mcfg = model_config(run_config)
    if size_from is not None:
        mcfg = with_size_rule(model, mcfg, size_from)
    data_cfg = (config if config is not None else run_config).data
    preset = preset or dataset_preset(data_cfg.dataset)
    out_dir = out_dir or default_out_dir(workdir, model_dir, step) + (
        "" if split == "test" else f"_{split}")  # fmt: skip
    os.makedirs(out_dir, exist_ok=True)
    predictor = Predictor(model, use_rgb=mcfg.use_rgb, batch_size=batch_size)
    kw = dict(preset=preset, iou_mode=iou_mode, tie_order=tie_order, progress=progress)
    passes = {"plain": 0.0} | ({"occaug": float(occlusion)} if occlusion > 0 else {})
    summary: dict[str, Any] = {"workdir": run.workdir, "step": step,
                               "dataset": data_cfg.dataset, "split": split,
                               "num_frames": num_frames}  # fmt: skip
    if model_dir:
        summary["model"] = run.workdir  # the export folder; "step" is the step it came from
    if getattr(mcfg, "size_from", None) is not None:
        summary["size_from"] = mcfg.size_from
    tables, metrics = [], {}
    method = METHOD_NAMES.get(getattr(mcfg, "arch", "compose"), "ComPose")  # the tables' row name
    for name, occ in passes.items():
        frames = make_frames(data_cfg, mcfg, occlusion=occ, num_frames=num_frames, split=split)
        inst_path = os.path.join(out_dir, f"instances_{name}.jsonl")
        if os.path.isfile(inst_path):
            os.remove(inst_path)  # an earlier evaluation's
        m, comp, examples = run_pass(predictor, frames, os.path.join(out_dir, f"results_{name}"),
                                     num_examples=num_examples if name == "plain" else 0,
                                     instances_path=inst_path, **kw)  # fmt: skip
        metrics[name] = m
        summary[name] = m.to_dict()
        summary[f"completion_{name}"] = comp.table()
        summary[f"completion_{name}_skipped"] = dict(comp.skipped)
        tables.append(f"## {name} ({'OccAug %.0f%%' % (100 * occ) if occ else 'no occlusion'})\n\n"
                      + nocs_table_markdown(m))  # fmt: skip
        tables.append(completion_table_markdown({f"{method} ({name})": comp.table()["mean"]}))
        tables.append(completion_class_table_markdown(comp))
        if name == "plain":
            _pictures(m, examples, out_dir)
        if os.path.isfile(inst_path):
            recs = read_records(inst_path)
            summary[f"instances_{name}"] = {"pass_rates": pass_rates(recs),
                                            "failure_causes": failure_causes(recs)}  # fmt: skip
            tables.append(breakdown_markdown(recs, title=name))
    if "occaug" in metrics:
        summary["occaug_drop_percent"] = relative_drop(metrics["plain"], metrics["occaug"])
        tables.append("## OccAug\n\n" + occlusion_table_markdown(
            {method: (metrics["plain"], metrics["occaug"])}))  # fmt: skip
    if speed:
        summary["speed"] = _speed(predictor, data_cfg, mcfg, batch_size, tables)
    with open(os.path.join(out_dir, "metrics.json"), "w") as f:
        json.dump(_json_ready(summary), f, indent=1, allow_nan=False)
    with open(os.path.join(out_dir, "metrics.md"), "w") as f:
        f.write(f"# {os.path.basename(run.workdir)} step {step}\n\n" + "\n".join(tables))
    summary["out_dir"] = out_dir
    summary["markdown"] = "\n".join(tables)
    return summary


# the network's name in the tables, by `model.arch` (a ComPoseConfig has none)
METHOD_NAMES = {"compose": "ComPose", "agpose": "AG-Pose", "two_stage": "completion-then-pose"}


def with_size_rule(model, model_cfg, size_from: str):
    """Sets a ComPose `model`'s size rule in place and returns its config with that rule.

    Raises:
      ValueError: `size_from` is not a rule, or the network is not ComPose (AG-Pose and the
        two-stage pipeline regress their size with a trained head).
    """
    from compose_jax.models.config import SIZE_SOURCES

    if size_from not in SIZE_SOURCES:
        raise ValueError(f"size_from: expected one of {SIZE_SOURCES}, got {size_from!r}")
    arch = getattr(model_cfg, "arch", "compose")
    if arch != "compose":
        raise ValueError(
            f"size_from={size_from!r} applies to ComPose only; this network is {arch!r}, whose "
            "size is a trained output"
        )
    cfg = dataclasses.replace(model.config, size_from=size_from)
    model.config = cfg
    return cfg


def dataset_preset(dataset: str) -> str:
    """The evaluation preset `bin/evaluate` applies to a `config.data.dataset` by default."""
    return "housecat6d" if dataset == "housecat6d" else "dpdn"


def default_out_dir(workdir: str | None, model_dir: str | None, step: int) -> str:
    """`workdir/eval_<step>`, or `runs/eval_<name>` (current directory) for an export folder."""
    if model_dir:
        name = os.path.basename(os.path.normpath(os.path.abspath(model_dir)))
        return os.path.join("runs", f"eval_{name}")
    return os.path.join(workdir, f"eval_{step}")


def _json_ready(value):
    """NaN -> None and numpy scalars -> Python numbers, recursively (strict JSON)."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and value != value:
        return None
    return value


def _pictures(metrics, examples, out_dir):
    from compose_jax.evaluators.plots import plot_ap_curves, plot_example_sheet

    plot_ap_curves(metrics, os.path.join(out_dir, "ap_curves.png"))
    if examples:
        plot_example_sheet(examples, os.path.join(out_dir, "examples.png"))


def _speed(predictor, data_cfg, mcfg, batch_size, tables):
    import jax

    from compose_jax.inference.speed import measure_speed, speed_table_markdown

    frames = make_frames(data_cfg, mcfg, occlusion=0.0, num_frames=1)
    inputs = next(iter(frames)).inputs
    args = {
        b: (predictor.state, *predictor.arrays((inputs * batch_size)[:b])) for b in {1, batch_size}
    }
    report = measure_speed(jax.jit(predictor.forward), args, runs=10, warmup=2)
    tables.append("## Speed\n\n" + speed_table_markdown(report))
    return {"device": report["device"], "results": [r.__dict__ for r in report["results"]]}
