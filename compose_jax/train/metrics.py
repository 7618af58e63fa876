"""metrics.jsonl, config.json and the training-curve PNG (private; host 0 writes them).

metrics.jsonl splits: "train" (a logging window's means), "val" (a validation), "startup" (the
first step of a start or resume: `first_step_s`, trace + compile + one step). Each (split, step)
occurs at most once.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import jax
import numpy as np

__all__ = ["MetricsWriter", "plot_curves", "read_metrics", "write_config_json"]


def _is_writer() -> bool:
    return jax.process_index() == 0


def _plain(value: Any) -> Any:
    """JSON-safe scalar: numpy/jax scalars to float/int, non-finite floats to None."""
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    value = float(np.asarray(value))
    return value if math.isfinite(value) else None


def write_config_json(config_dict: dict, workdir: str) -> str:
    """Write `workdir/config.json` (host 0 only; atomically: a reader or a kill never sees half a
    file); returns its path."""
    path = os.path.join(workdir, "config.json")
    if _is_writer():
        os.makedirs(workdir, exist_ok=True)
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(config_dict, f, indent=2, sort_keys=True)
        os.replace(tmp, path)
    return path


class MetricsWriter:
    """Append-only `metrics.jsonl`: one JSON object per line, `{"split", "step", ...scalars}`.

    On opening, rows after `resume_step` (the step the run restarts from), left by an
    interrupted run, are dropped; the rows up to and including it stay, since the resumed run
    never writes them again. `has(split, step)` says whether a row is already there (host 0;
    the other hosts see no rows).
    """

    def __init__(self, workdir: str, *, resume_step: int = 0):
        self.path = os.path.join(workdir, "metrics.jsonl")
        self._seen: set[tuple[str, int]] = set()
        if not _is_writer():
            return
        os.makedirs(workdir, exist_ok=True)
        if os.path.exists(self.path):
            rows = read_metrics(self.path)
            kept = [r for r in rows if r.get("step", 0) <= resume_step]
            if len(kept) != len(rows) or _has_torn_line(self.path):
                tmp = self.path + ".tmp"
                with open(tmp, "w") as f:
                    f.writelines(json.dumps(r) + "\n" for r in kept)
                os.replace(tmp, self.path)  # a kill here leaves the old or the new file
            self._seen = {(r.get("split"), r.get("step", 0)) for r in kept}

    def has(self, split: str, step: int) -> bool:
        return (split, int(step)) in self._seen

    def write(self, split: str, step: int, scalars: dict) -> None:
        if not _is_writer():
            return
        row = {"split": split, "step": int(step), **{k: _plain(v) for k, v in scalars.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        self._seen.add((split, int(step)))


def _has_torn_line(path: str) -> bool:
    """Whether the file does not end in a newline (a row torn by a kill)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() == 0:
            return False
        f.seek(-1, os.SEEK_END)
        return f.read(1) != b"\n"


def read_metrics(path: str) -> list[dict]:
    """All complete rows of a metrics.jsonl (a torn last line from a killed run is skipped)."""
    rows = []
    with open(path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


# Keys of a train row that are bookkeeping, not loss terms (the "loss terms" panel leaves them out).
_NOT_LOSS_TERMS = frozenset(
    {
        "split",
        "step",
        "lr",
        "grad_norm",
        "skipped",
        "skipped_instances",
        "nonfinite_total",
        "nonfinite_streak",
        "step_time_s",
        "steps_per_s",
        "loss",
        "first_step_s",
    }
)


def loss_terms(train_rows) -> list:
    """The loss-term keys found in the train rows of metrics.jsonl, sorted (counters, timings,
    lr and grad norm excluded)."""
    return sorted({k for r in train_rows for k in r if k not in _NOT_LOSS_TERMS})


def plot_curves(metrics_path: str, png_path: str) -> None:
    """Training curves from metrics.jsonl: train/val loss, each loss term, grad norm and lr, and
    the validation rotation error per category when metrics.jsonl has those rows."""
    if not _is_writer() or not os.path.exists(metrics_path):
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_path)
    train = [r for r in rows if r.get("split") == "train"]
    val = [r for r in rows if r.get("split") == "val"]
    if not train:
        return
    terms = loss_terms(train)

    def series(rs, key):
        pts = [(r["step"], r[key]) for r in rs if r.get(key) is not None]
        return ([p[0] for p in pts], [p[1] for p in pts]) if pts else ([], [])

    per_cat = sorted({k.partition("/")[2] for r in val for k in r if k.startswith("rot_err_deg/")})
    fig, axes = plt.subplots(1, 4 if per_cat else 3, figsize=(20 if per_cat else 15, 4))
    ax = axes[0]
    ax.plot(*series(train, "loss"), label="train")
    if val:
        ax.plot(*series(val, "loss"), "o-", label="val")
    ax.set(title="total loss", xlabel="step", yscale="log")
    ax.legend()
    ax = axes[1]
    for key in terms:
        ax.plot(*series(train, key), label=key)
    ax.set(title="loss terms (train)", xlabel="step", yscale="log")
    if terms:
        ax.legend(fontsize=7)
    ax = axes[2]
    ax.plot(*series(train, "grad_norm"), label="grad norm")
    ax.set(title="grad norm / lr", xlabel="step", yscale="log")
    twin = ax.twinx()
    twin.plot(*series(train, "lr"), color="tab:orange", label="lr")
    twin.set_ylabel("lr")
    if per_cat:
        ax = axes[3]
        ax.plot(*series(val, "rot_err_deg"), "k-", lw=2, label="mean")
        for name in per_cat:
            ax.plot(*series(val, f"rot_err_deg/{name}"), ".-", lw=1, label=name)
        ax.set(title="val rotation error (deg)", xlabel="step", yscale="log")
        ax.axhline(5.0, color="grey", lw=0.8, ls=":")
        ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = png_path + ".tmp.png"
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, png_path)  # readers never see a half-written PNG
