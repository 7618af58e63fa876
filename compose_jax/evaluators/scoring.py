"""`bin/evaluate --results DIR`: score a folder of result pickles written by any tool."""

from __future__ import annotations

import contextlib
import json
import os

from compose_jax.evaluators._metrics import NocsMetrics
from compose_jax.evaluators.nocs import NocsEvaluator
from compose_jax.evaluators.results_io import read_result_pickle, result_paths
from compose_jax.evaluators.tables import nocs_table_markdown


def score_results_dir(
    directory: str | os.PathLike, *, preset: str = "dpdn", iou_mode: str = "legacy",
    tie_order: str = "numpy", json_path: str | os.PathLike | None = None,
    plot_path: str | os.PathLike | None = None,
) -> tuple[NocsMetrics, str]:  # fmt: skip
    """Scores every `*.pkl` in `directory` (sorted path order) and returns (metrics, markdown).

    Writes `metrics.to_dict()` to `json_path` and the AP curves to `plot_path` when given.

    Raises:
      ValueError: a missing or empty directory, or any file that cannot be read or checked
        (refused by the restricted unpickler, truncated, not a result dict, wrong shapes or
        types, class ids out of range or not integers); the message is one line naming the file.
    """
    evaluator = NocsEvaluator(preset, iou_mode=iou_mode, tie_order=tie_order, curves=True)
    for path in result_paths(directory):
        with _naming(path):
            results = read_result_pickle(path)
            for result in results:
                evaluator.add(result, where=path)
    metrics = evaluator.compute()
    if json_path is not None:
        with open(json_path, "w") as f:
            json.dump(metrics.to_dict(), f, indent=1, allow_nan=False)
    if plot_path is not None:
        from compose_jax.evaluators.plots import plot_ap_curves

        plot_ap_curves(metrics, plot_path)
    return metrics, nocs_table_markdown(metrics)


def one_line(err: BaseException, limit: int = 500) -> str:
    """`str(err)` on one line (whitespace runs collapsed), cut to `limit` characters."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


@contextlib.contextmanager
def _naming(path: str):
    """Re-raises any failure while reading / scoring `path` as a one-line ValueError naming it
    (the restricted unpickler's refusal is an UnpicklingError, bad values give TypeErrors, ...)."""
    try:
        yield
    except Exception as e:
        msg = one_line(e)
        if path in msg:
            raise ValueError(msg) from e
        raise ValueError(f"{path}: {type(e).__name__}: {msg}") from e
