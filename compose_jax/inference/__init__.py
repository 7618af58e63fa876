"""The checkpoint-driven application: open a trained run, run it on test frames or single
inputs, score it with the metric library (`compose_jax.evaluators`), time it.

  runs       `open_run(workdir, step=None) -> Run(model, config, step, workdir)`,
             `open_pretrained(folder)` (the same `Run`), `open_model` / `read_model_config`
             (either), `read_run_config`, `readable_checkpoint`
  export     `export_run` (bin/export): model.safetensors (or shards) + config.json
  pretrained `load_pretrained`, `read_pretrained_config`: an export folder read and checked
  predictor  `Predictor` (`Predictor.from_pretrained(folder)`): batched, jitted inference on
             lists of per-instance inputs
  frames     test frames of each dataset (procedural, NOCS detections, HouseCat6D)
  evaluate   `evaluate_checkpoint`: `bin/evaluate`'s pose / completion / OccAug / speed report
  predict    `predict`: `bin/predict`'s single point cloud or RGB-D input
  speed      `measure_speed`, `speed_table_markdown`, `benchmark_network`

This layer imports train, checkpoint, models and the readers; `compose_jax.evaluators` (the
numpy metrics) imports none of them.
"""

from compose_jax.inference.predictor import Predictor
from compose_jax.inference.runs import (
    Run,
    open_model,
    open_pretrained,
    open_run,
    read_model_config,
    read_run_config,
    readable_checkpoint,
)

__all__ = [
    "Predictor",
    "Run",
    "open_model",
    "open_pretrained",
    "open_run",
    "read_model_config",
    "read_run_config",
    "readable_checkpoint",
]
