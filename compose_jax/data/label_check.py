"""Label checks shared by the dataset readers: class ids in range, finite poses, text parsing.

Every check raises ``ValueError`` naming the file (``source``), the label key and the offending
value, so that a reader's ``on_error="skip"`` guard can skip and count the frame, and
``on_error="raise"`` gives a message that says what to fix.
"""

import os

import numpy as np

from compose_jax.data._constants import CATEGORIES


def check_class_ids(ids, names, source, key="class_ids", *, first=1):
    """(n,) int64 class ids after checking each is an integer in ``first..first+len(names)-1``.

    Args:
      ids: (n,) class ids as stored in the file (1-based: NOCS 1..6, HouseCat6D 1..10; the
        shards' ``category.npy`` is 0-based, ``first=0``).
      names: the category names, index = id - first (``CATEGORIES`` / ``HOUSECAT_CATEGORIES``).
      source: the file, for the message; key: the label key. Errors also name the row.
    """
    arr = np.asarray(ids)
    last = first + len(names) - 1
    valid = (
        f"the valid range is {first}..{last} ({first}-based: {first} = {names[0]}, "
        f"{last} = {names[-1]})"
    )
    if arr.ndim != 1:
        raise ValueError(f"{source}: {key}: expected (n,) class ids, got shape {arr.shape}")
    if arr.dtype.kind == "f" and arr.size:
        integral = np.isfinite(arr) & (arr == np.round(arr))
        if not integral.all():
            row = int(np.flatnonzero(~integral)[0])
            raise ValueError(
                f"{source}: {key}: class id {arr[row].item()!r} (row {row}) is not an integer; "
                f"{valid}"
            )
    elif arr.dtype.kind not in "iuf":
        bad = arr.reshape(-1)[:1].tolist()[0] if arr.size else arr.dtype
        raise ValueError(f"{source}: {key}: class id {bad!r} is not an integer; {valid}")
    out = arr.astype(np.int64)
    wrong = (out < first) | (out > last)
    if wrong.any():
        bad, rows = out[wrong], np.flatnonzero(wrong)
        s = "s" if bad.size > 1 else ""
        raise ValueError(
            f"{source}: {key}: class id{s} {bad.tolist()} out of range (row{s} "
            f"{rows[:8].tolist()}); {valid}"
        )
    return out


def check_finite(values, source, key, *, positive=False):
    """``values`` as float64 after checking it is numeric and finite (and > 0 if ``positive``)."""
    try:
        arr = np.asarray(values, np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: {key}: expected numbers ({e})") from e
    bad = ~np.isfinite(arr)
    if bad.any():
        where = np.argwhere(bad)[:4].tolist()
        raise ValueError(
            f"{source}: {key}: non-finite value {arr[bad][0]} at index {where} (shape {arr.shape})"
            + (f" (row {where[0][0]})" if arr.ndim > 1 else "")
        )
    if positive and (arr <= 0).any():
        where = np.argwhere(arr <= 0)[:4].tolist()
        raise ValueError(
            f"{source}: {key}: expected values > 0, got {arr[arr <= 0][0]} at index {where}"
        )
    return arr


def check_rotations(rotations, source, key="rotation", *, atol=1e-3):
    """``rotations`` (n, 3, 3) as float64 after checking each is finite and a proper rotation:
    orthonormal (R Rᵀ = I within ``atol``) with det +1; errors name the file, key and row."""
    arr = check_finite(rotations, source, key)
    if arr.ndim != 3 or arr.shape[1:] != (3, 3):
        raise ValueError(f"{source}: {key}: expected (n, 3, 3) rotations, got shape {arr.shape}")
    gram = np.abs(arr @ np.swapaxes(arr, 1, 2) - np.eye(3)).max(axis=(1, 2), initial=0.0)
    det = np.linalg.det(arr) if len(arr) else np.zeros(0)
    bad = np.flatnonzero((gram > atol) | (det < 0))
    if bad.size:
        row = int(bad[0])
        raise ValueError(
            f"{source}: {key}: row {row} is not a rotation (max |R Rᵀ - I| = {gram[row]:.3g}, "
            f"det {det[row]:.3g}; rows {bad[:8].tolist()})"
        )
    return arr


def read_number_rows(path, what):
    """Rows of numbers (float64) from a whitespace-separated text file; errors name file:line.

    Blank lines and ``#`` comments are ignored; all rows must have the same length.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: {what} file not found")
    rows, width = [], None
    for n, line in enumerate(read_text_lines(path), 1):
        tok = line.split("#", 1)[0].split()
        if not tok:
            continue
        try:
            row = [float(t) for t in tok]
        except ValueError as e:
            raise ValueError(f"{path}:{n}: {what}: {e} (line {line.rstrip()!r:.80})") from None
        if width is not None and len(row) != width:
            raise ValueError(f"{path}:{n}: {what}: expected {width} numbers, got {len(row)}")
        rows.append(row)
        width = len(row)
    if not rows:
        raise ValueError(f"{path}: {what}: no numbers in the file")
    return np.array(rows, np.float64)


def read_text_lines(path):
    try:
        with open(path, encoding="utf-8") as f:
            return f.readlines()
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a UTF-8 text file ({e})") from None


def check_labels(labels, source):
    """Check the values of a NOCS label dict (shapes are checked by the caller).

    ``class_ids`` must be integers in 1..6; ``rotations``, ``translations``, ``sizes`` (and
    ``scales`` / ``poses`` when present) finite, ``scales`` > 0 and every size non-zero.
    ``class_ids`` is replaced by its int64 array. Raises ValueError naming ``source`` and the key.
    """
    labels["class_ids"] = check_class_ids(labels["class_ids"], CATEGORIES, source)
    for key in ("rotations", "translations", "sizes", "poses"):
        if key in labels:
            check_finite(labels[key], source, key)
    if "scales" in labels:
        check_finite(labels["scales"], source, "scales", positive=True)
    norms = np.linalg.norm(np.asarray(labels["sizes"], np.float64), axis=-1)
    if (norms <= 0).any():
        raise ValueError(f"{source}: sizes: instance {int(np.argmin(norms))} has a zero size")
