"""Occlusion statistics of procedural streams: the visible fraction of every instance.

The visible fraction of an instance is ``v = |mask| / |silhouette|``: its pixels in the frame's
instance mask (after every other object, distractor and the image border have taken theirs)
over the pixels its mesh covers when rendered alone from the same camera on an unbounded image
plane (``render.silhouette_pixels``, its part beyond the border included). Both count pixel
centres whose ray hits the object, so ``v`` is in [0, 1]; self-occlusion is not occlusion here
(the silhouette already lacks the back side). ``v`` uses the true mask: the stream's imperfect
masks and OccAug, drawn per sample, are not part of it (docs/data.md §2.2).
"""

import numpy as np

from compose_jax.data._constants import MIN_VALID_PIXELS
from compose_jax.data.render import RenderedObject, silhouette_pixels

HIST_BINS = np.linspace(0.0, 1.0, 11)


def visible_fractions(frame):
    """Per instance of a ``scenes.Frame``: (visible fraction (n,) float64, touches the image
    border (n,) bool, usable (n,) bool = more than MIN_VALID_PIXELS mask pixels with depth)."""
    k = frame.intrinsics
    frac, border, usable = [], [], []
    for inst in frame.instances:
        mesh = inst.shape.mesh
        obj = RenderedObject(mesh.vertices, mesh.faces, None, None, inst.rotation,
                             inst.translation, inst.scale)  # fmt: skip
        inside = frame.mask == inst.mask_id
        full = silhouette_pixels(obj, k)
        frac.append(min(1.0, int(inside.sum()) / full) if full else 0.0)
        border.append(bool(inside[0].any() or inside[-1].any() or inside[:, 0].any()
                           or inside[:, -1].any()))  # fmt: skip
        usable.append(int(np.count_nonzero(inside & (frame.depth > 0))) > MIN_VALID_PIXELS)
    return np.array(frac, np.float64), np.array(border, bool), np.array(usable, bool)


def split_statistics(dataset, num_frames):
    """Visible fractions of the instances of frames 0..num_frames-1 of a ``ProceduralDataset``.

    Returns:
      dict with ``fractions`` (n,) float64, ``border`` (n,) bool, ``usable`` (n,) bool over all
      instances, and ``frames`` (the number of frames rendered).
    """
    if int(num_frames) <= 0:
        raise ValueError(f"num_frames: expected > 0, got {num_frames}")
    parts = [visible_fractions(dataset.frame(i, with_color=False)) for i in range(num_frames)]
    return {
        "fractions": np.concatenate([p[0] for p in parts]),
        "border": np.concatenate([p[1] for p in parts]),
        "usable": np.concatenate([p[2] for p in parts]),
        "frames": int(num_frames),
    }


def summary_row(stats):
    """Summary numbers of ``split_statistics``: instances per frame, mean / median visible
    fraction of all instances, shares (%) below 0.5 and 0.25, touching the border, unusable
    (16 or fewer pixels with depth: skipped by the samplers), and the histogram (%) over
    HIST_BINS."""
    v = stats["fractions"]
    n = max(len(v), 1)
    hist, _ = np.histogram(v, bins=HIST_BINS)
    return {
        "instances_per_frame": len(v) / stats["frames"],
        "mean": float(v.mean()) if len(v) else float("nan"),
        "median": float(np.median(v)) if len(v) else float("nan"),
        "below_50": 100.0 * np.count_nonzero(v < 0.5) / n,
        "below_25": 100.0 * np.count_nonzero(v < 0.25) / n,
        "border": 100.0 * np.count_nonzero(stats["border"]) / n,
        "unusable": 100.0 * np.count_nonzero(~stats["usable"]) / n,
        "histogram": 100.0 * hist / n,
    }


def statistics_markdown(rows):
    """Markdown tables of ``{name: summary_row(...)}``: the summary and the histogram."""
    head = ("| split | frames | inst./frame | mean v | median v | v < 0.5 | v < 0.25 | "
            "at border | <= 16 px |\n|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    lines = [head]
    for name, (frames, r) in rows.items():
        lines.append(
            f"| {name} | {frames} | {r['instances_per_frame']:.2f} | {r['mean']:.3f} | "
            f"{r['median']:.3f} | {r['below_50']:.1f} % | {r['below_25']:.1f} % | "
            f"{r['border']:.1f} % | {r['unusable']:.1f} % |"
        )
    edges = [f"{a:.1f}-{b:.1f}" for a, b in zip(HIST_BINS[:-1], HIST_BINS[1:])]
    lines += ["", "| split (% of instances) | " + " | ".join(edges) + " |",
              "|---|" + "---|" * len(edges)]  # fmt: skip
    for name, (_, r) in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{x:.1f}" for x in r["histogram"]) + " |")
    return "\n".join(lines)


def plot_histograms(stats_by_name, path):
    """Per split (``{name: split_statistics}``): the histogram of the visible fraction (left) and
    the share of instances visible at most x (right, where the streams' differences show)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (hist, cdf) = plt.subplots(1, 2, figsize=(11.0, 4.0))
    for name, stats in stats_by_name.items():
        v = np.sort(stats["fractions"])
        weights = np.full(len(v), 100.0 / max(len(v), 1))
        label = f"{name} ({len(v)} inst.)"
        hist.hist(v, bins=HIST_BINS, weights=weights, histtype="step", linewidth=1.8, label=label)
        share = 100.0 * np.arange(len(v) + 1) / max(len(v), 1)
        cdf.step(np.r_[0.0, v], share, where="post", label=label)
    hist.set_ylabel("% of instances")
    cdf.set_ylabel("% of instances with visible fraction <= x")
    cdf.set_ylim(0, 50)
    for ax in (hist, cdf):
        ax.set_xlabel("visible fraction = mask pixels / silhouette pixels alone")
        ax.grid(alpha=0.3)
    hist.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
