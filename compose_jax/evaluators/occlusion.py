"""OccAug reporting: plain versus occlusion-augmented APs and the relative drop (paper Table 4)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from compose_jax.evaluators._metrics import NocsMetrics

OCCLUSION_COLUMNS = ("5°2cm", "5°5cm", "10°2cm", "10°5cm")


def _means(value: NocsMetrics | Mapping[str, float]) -> Mapping[str, float]:
    return value.table()["mean"] if isinstance(value, NocsMetrics) else value


def relative_drop(plain: NocsMetrics | Mapping[str, float],
                  occluded: NocsMetrics | Mapping[str, float],
                  columns: Sequence[str] | None = None) -> dict[str, float]:  # fmt: skip
    """Relative drop (percent) of each mean AP: 100 * (plain - occluded) / plain.

    Args:
      plain: NocsMetrics or {column: mean AP in percent}, without occlusion.
      occluded: the same for the occluded pass.
      columns: which columns; default every column both share.

    Returns:
      {column: drop in percent}; NaN where the plain AP is 0 or NaN. Paper Table 4: AG-Pose 5°2cm
      48.8 -> 37.1 is a 24.0 % drop.
    """
    p, o = _means(plain), _means(occluded)
    cols = list(columns) if columns is not None else [c for c in p if c in o]
    missing = [c for c in cols if c not in p or c not in o]
    if missing:
        raise ValueError(f"columns {missing} missing from plain {list(p)} or occluded {list(o)}")
    out = {}
    for c in cols:
        base = p[c]
        out[c] = (
            math.nan
            if (base is None or not base or math.isnan(base))
            else 100.0 * (base - o[c]) / base
        )
    return out


def occlusion_table_markdown(
    rows: Mapping[str, tuple[NocsMetrics | Mapping[str, float], NocsMetrics | Mapping[str, float]]],
    *, columns: Sequence[str] = OCCLUSION_COLUMNS,
) -> str:  # fmt: skip
    """Paper Table 4 layout: per method three rows (× plain, ✓ OccAug, Drop ↓ in percent)."""
    lines = ["| Method | Test with OccAug | " + " | ".join(columns) + " |",
             "|---|:---:|" + "---:|" * len(columns)]  # fmt: skip
    for method, (plain, occ) in rows.items():
        p, o, d = _means(plain), _means(occ), relative_drop(plain, occ, columns)
        lines.append(f"| {method} | × | " + " | ".join(f"{p[c]:.1f}" for c in columns) + " |")
        lines.append("|  | ✓ | " + " | ".join(f"{o[c]:.1f}" for c in columns) + " |")
        lines.append("|  | Drop ↓ | " + " | ".join(f"{d[c]:.1f}%" for c in columns) + " |")
    return "\n".join(lines) + "\n"
