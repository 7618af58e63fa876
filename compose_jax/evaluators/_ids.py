"""Class-id checks shared by the result readers (ids are never silently truncated)."""

from __future__ import annotations

from typing import Any

import numpy as np


def check_integer_ids(value: Any, key: str, where: str) -> None:
    """ValueError naming `where` and `key` unless `value` holds integers (integral floats such as
    2.0 are accepted, as some tools write them; 1.5, NaN, strings, None and bools are not)."""
    ids = np.asarray(value)
    if ids.dtype.kind in "iu":
        return
    if ids.dtype.kind == "f":
        flat = ids.reshape(-1)
        bad = flat[~np.isfinite(flat) | (flat != np.round(flat))]
        if not bad.size:
            return
        raise ValueError(
            f"{where}: {key} must be integer class ids, got {float(bad[0])} "
            f"(non-integer ids {np.unique(bad)[:5].tolist()})"
        )
    raise ValueError(f"{where}: {key} must be integer class ids, got dtype {ids.dtype}")
