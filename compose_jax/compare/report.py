"""compare.md from measured rows: the Fig. 2 and Tab. 4 tables, the claim check and the plot.

A *row* is the JSON a finished system writes (``compose_jax.compare.runner``)::

    {"system": "compose", "label": "ComPose", "budget": {...},
     "plain": {column: mean AP %}, "occaug": {column: mean AP %},
     "speed": {"device": str, "fps_b1": float, "instances_per_s": {"1": .., "24": ..}}}

The paper's numbers (ComPose, CVPR 2026; REAL275, depth-only; speed on an RTX 3090 Ti) are
printed next to ours; the claims are checked on our rows only.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

from compose_jax.evaluators.occlusion import OCCLUSION_COLUMNS, occlusion_table_markdown
from compose_jax.evaluators.occlusion import relative_drop as _relative_drop

SYSTEMS = ("agpose", "oracle", "two_stage_separate", "two_stage_joint", "compose")
LABELS = {
    "agpose": "AG-Pose",
    "oracle": "AG-Pose + GT complete cloud (oracle)",
    "two_stage_separate": "Two-stage, separate",
    "two_stage_joint": "Two-stage, joint",
    "compose": "ComPose",
}
FIG2_COLUMNS = ("IoU25", "IoU50", "IoU75", "5°2cm", "5°5cm", "10°2cm", "10°5cm")
# ComPose Fig. 2 (10°2cm, FPS; the oracle's speed is AG-Pose's, not printed) and Tab. 4
PAPER_FIG2 = {
    "agpose": (68.5, 33.5),
    "oracle": (91.7, None),
    "two_stage_joint": (71.0, 21.5),
    "compose": (77.8, 38.4),
}
PAPER_TAB4 = {
    "agpose": ((48.8, 58.8, 68.5, 80.8), (37.1, 49.1, 54.3, 72.6)),
    "compose": ((55.6, 61.3, 77.8, 85.0), (42.7, 53.6, 62.9, 77.7)),
}
HEADLINE = "10°2cm"


class Claim(NamedTuple):
    """One claim of the paper checked on the rows: holds is None when a row is missing."""

    name: str
    holds: bool | None
    sentence: str


def _num(value: Any) -> float:
    return float("nan") if value is None else float(value)


def _fmt(value: Any, digits: int = 1) -> str:
    v = _num(value)
    return "–" if math.isnan(v) else f"{v:.{digits}f}"


def _fps(row: Mapping[str, Any], batch: int = 1) -> float:
    ips = (row.get("speed") or {}).get("instances_per_s") or {}
    return _num(ips.get(str(batch)))


def clean_rows(rows: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Rows with their APs as floats (JSON's null, an AP that is NaN, becomes NaN)."""
    out = {}
    for name, row in rows.items():
        r = dict(row)
        for key in ("plain", "occaug"):
            r[key] = {c: _num(v) for c, v in (row.get(key) or {}).items()}
        out[name] = r
    return out


def fig2_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """Fig. 2 as a table: every pose column, IoU, speed at B = 1 and 24, the paper's figures."""
    head = ["System", *FIG2_COLUMNS, "FPS (B=1)", "inst/s (B=24)", "paper 10°2cm", "paper FPS"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name in SYSTEMS:
        if name not in rows:
            continue
        row, paper = rows[name], PAPER_FIG2.get(name, (None, None))
        cells = [_fmt(row["plain"].get(c)) for c in FIG2_COLUMNS]
        cells += [_fmt(_fps(row, 1)), _fmt(_fps(row, 24)), _fmt(paper[0]), _fmt(paper[1])]
        lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def tab4_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """Tab. 4 layout (plain / OccAug / relative drop per column), ours next to the paper's."""
    table = {}
    for name in ("agpose", "compose"):
        if name in rows:
            table[f"{LABELS[name]} (here)"] = (rows[name]["plain"], rows[name]["occaug"])
        plain, occ = PAPER_TAB4[name]
        table[f"{LABELS[name]} (paper)"] = (
            dict(zip(OCCLUSION_COLUMNS, plain)),
            dict(zip(OCCLUSION_COLUMNS, occ)),
        )
    return occlusion_table_markdown(table)


def drops(row: Mapping[str, Any]) -> dict[str, float]:
    """{column: relative OccAug drop in percent} of a row (NaN where the plain AP is 0)."""
    return _relative_drop(row["plain"], row["occaug"], OCCLUSION_COLUMNS)


def _chain(rows, names, value, what, unit, fmt=_fmt) -> Claim:
    """Claim that value(row) strictly decreases along ``names``."""
    label = " > ".join(LABELS[n] for n in names)
    have = [n for n in names if n in rows]
    vals = [value(rows[n]) for n in have]
    holds = all(a > b for a, b in zip(vals, vals[1:]))
    nums = ", ".join(f"{LABELS[n]} {fmt(v)}{unit}" for n, v in zip(have, vals))
    verdict = "holds" if holds else "does not hold"
    if len(have) < len(names):  # no verdict on the claim; what its measured part says
        missing = [n for n in names if n not in rows]
        text = f"{what} ({label}): not measured (no row for {missing})"
        if len(have) >= 2:
            order = " > ".join(LABELS[n] for n in have)
            text += f"; of the measured rows, {order} {verdict} ({nums})"
        return Claim(what, None, text + ".")
    return Claim(what, holds, f"{what} ({label}): {verdict} here ({nums}).")


def check_claims(rows: Mapping[str, Mapping[str, Any]]) -> list[Claim]:
    """The paper's four comparative claims, each computed from the measured rows."""
    rows, out = clean_rows(rows), []
    others = [n for n in SYSTEMS if n != "oracle" and n in rows]
    if "oracle" not in rows or not others:
        out.append(Claim("oracle upper bound", None,
                         "Oracle above every system (10°2cm): not measured."))  # fmt: skip
    else:
        top = _num(rows["oracle"]["plain"].get(HEADLINE))
        vals = {n: _num(rows[n]["plain"].get(HEADLINE)) for n in others}
        holds = all(top > v for v in vals.values())
        nums = ", ".join(f"{LABELS[n]} {_fmt(v)}" for n, v in vals.items())
        verdict = "holds" if holds else "does not hold"
        out.append(Claim("oracle upper bound", holds,
                         f"Oracle above every system (10°2cm): {verdict} here (oracle "
                         f"{_fmt(top)}; {nums})."))  # fmt: skip
    out.append(_chain(rows, ("compose", "two_stage_joint", "agpose"),
                      lambda r: _num(r["plain"].get(HEADLINE)), "10°2cm accuracy", ""))  # fmt: skip
    out.append(_chain(rows, ("compose", "agpose", "two_stage_joint"),
                      lambda r: _fps(r, 1), "Speed at batch 1", " FPS"))  # fmt: skip
    for col in OCCLUSION_COLUMNS:
        name = f"OccAug drop {col}"
        if "agpose" not in rows or "compose" not in rows:
            out.append(Claim(name, None, f"{name} (ComPose < AG-Pose): not measured."))
            continue
        ours, theirs = drops(rows["compose"])[col], drops(rows["agpose"])[col]
        holds = ours < theirs
        verdict = "holds" if holds else "does not hold"
        out.append(Claim(name, holds, f"{name} (ComPose < AG-Pose): {verdict} here (ComPose "
                                      f"{_fmt(ours)} %, AG-Pose {_fmt(theirs)} %)."))  # fmt: skip
    return out


def plot_fig2(rows: Mapping[str, Mapping[str, Any]], path: str) -> str:
    """Fig. 2-style PNG: 10°2cm against FPS (B = 1), a marker per system, the oracle as a
    horizontal upper-bound line. Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.0), dpi=120)
    markers = {"agpose": "s", "two_stage_separate": "v", "two_stage_joint": "^", "compose": "*"}
    for name, marker in markers.items():
        if name in rows:
            x, y = _fps(rows[name], 1), _num(rows[name]["plain"].get(HEADLINE))
            ax.scatter([x], [y], marker=marker, s=160 if marker == "*" else 70, label=LABELS[name])
            ax.annotate(f"{y:.1f}", (x, y), textcoords="offset points", xytext=(6, 4), fontsize=8)
    if "oracle" in rows:
        top = _num(rows["oracle"]["plain"].get(HEADLINE))
        ax.axhline(top, ls="--", color="grey", label=f"oracle (GT complete cloud) {top:.1f}")
    ax.set_xlabel("inference speed, FPS at batch 1 (compile excluded)")
    ax.set_ylabel("10°2cm mAP (%)")
    ax.set_title("Accuracy against speed, depth-only (ComPose Fig. 2 layout)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def budget_line(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """One sentence stating the shared budget (and any row that differs)."""
    budgets = {n: r.get("budget", {}) for n, r in rows.items()}
    first = next(iter(budgets.values()), {})
    odd = [n for n, b in budgets.items() if b != first]
    text = (f"Budget: {first.get('steps')} steps at batch {first.get('batch_size')}, seed "
            f"{first.get('seed')}, {first.get('num_frames')} procedural test frames "
            f"(OccAug {first.get('occlusion')})")  # fmt: skip
    data = first.get("data")
    text += f", {data['stream']} training stream (data digest {data['digest']})." if data else "."
    return text + (f" Rows at another budget: {odd}." if odd else "")


def write_report(rows: Mapping[str, Mapping[str, Any]], out_dir: str,
                 *, notes: Sequence[str] = ()) -> str:  # fmt: skip
    """Writes ``out_dir/compare.md`` and ``out_dir/compare_fig2.png``; returns the markdown."""
    rows = clean_rows(rows)
    png = plot_fig2(rows, os.path.join(out_dir, "compare_fig2.png"))
    devices = sorted({(r.get("speed") or {}).get("device", "?") for r in rows.values()})
    parts = [
        "# ComPose's comparison systems, measured here\n",
        budget_line(rows) + f" Speed device: {', '.join(devices)}.\n",
        "## Fig. 2: accuracy and speed (plain test frames)\n",
        fig2_table(rows),
        f"![Fig. 2 layout]({os.path.basename(png)})\n",
        "## Tab. 4: OccAug (25 % of the mask removed from one edge)\n",
        tab4_table(rows),
        "## The paper's claims, checked on these rows\n",
        "\n".join(f"- {c.sentence}" for c in check_claims(rows)) + "\n",
        *[f"{n}\n" for n in notes],
    ]
    text = "\n".join(parts)
    with open(os.path.join(out_dir, "compare.md"), "w") as f:
        f.write(text)
    return text
