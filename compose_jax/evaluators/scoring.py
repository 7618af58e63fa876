"""`bin/evaluate --results DIR`: score a folder of result pickles written by any tool."""

from __future__ import annotations

import json
import os

from compose_jax.evaluators._metrics import NocsMetrics
from compose_jax.evaluators.nocs import NocsEvaluator
from compose_jax.evaluators.results_io import iter_result_files
from compose_jax.evaluators.tables import nocs_table_markdown


def score_results_dir(
    directory: str | os.PathLike, *, preset: str = "dpdn", iou_mode: str = "legacy",
    tie_order: str = "numpy", json_path: str | os.PathLike | None = None,
    plot_path: str | os.PathLike | None = None,
) -> tuple[NocsMetrics, str]:  # fmt: skip
    """Scores every `*.pkl` in `directory` (sorted path order) and returns (metrics, markdown).

    Writes `metrics.to_dict()` to `json_path` and the AP curves to `plot_path` when given.
    """
    evaluator = NocsEvaluator(preset, iou_mode=iou_mode, tie_order=tie_order, curves=True)
    for path, result in iter_result_files(directory):
        evaluator.add(result, where=path)
    metrics = evaluator.compute()
    if json_path is not None:
        with open(json_path, "w") as f:
            json.dump(metrics.to_dict(), f, indent=1, allow_nan=False)
    if plot_path is not None:
        from compose_jax.evaluators.plots import plot_ap_curves

        plot_ap_curves(metrics, plot_path)
    return metrics, nocs_table_markdown(metrics)
