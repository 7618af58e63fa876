"""The AG-Pose equality fixture's parameters as a pure function of their names and shapes.

The public AG-Pose network has fixed widths (D = 256, PointNet++ up to 512 channels: about 5 M
parameters, 20 MB in float32), far more than a committed fixture should hold. So the fixture
stores only the parameter table (public state-dict name -> shape), a SHA-256 of the values
(provenance) and per-name sums of them (``moments``, what the test checks, to a tolerance);
both make_agpose_fixture.py (torch side) and test_agpose.py (JAX side) regenerate the values here,
with NumPy's legacy ``RandomState`` (its streams are frozen across NumPy versions), seeded per
name. BatchNorm running statistics are not generated: they are calibrated on the fixture batch
and stored (small). NumPy only, so both environments can import it.
"""

from __future__ import annotations

import hashlib
import zlib
from collections.abc import Mapping

import numpy as np

SEED = 20240620


def _kind(name: str, shape: tuple[int, ...]) -> str:
    leaf = name.rsplit(".", 1)[-1]
    if leaf in ("running_mean", "running_var", "num_batches_tracked"):
        return "buffer"
    if "norm" in name or ".bn." in name or _is_bn(name, shape):
        return "norm_weight" if leaf == "weight" else "bias"
    if leaf.endswith("bias"):
        return "bias"
    return "weight"


def _is_bn(name: str, shape: tuple[int, ...]) -> bool:
    # BatchNorm1d weights inside nn.Sequential (GAFA fc_in.1, fuse_mlp.1/.4, nocs_mlp.1/.4/.7)
    # are 1-D "weight" entries; every other 1-D weight in AG-Pose is a norm too
    return name.endswith(".weight") and len(shape) == 1


def generate(name: str, shape: tuple[int, ...]) -> np.ndarray:
    """Deterministic float32 values for one parameter: He-scaled normals for weight matrices
    (fan-in = all but the first axis; the learnable queries get std 0.5), 1 + 0.1 N for norm
    scales, 0.1 N for biases."""
    rs = np.random.RandomState((SEED + zlib.crc32(name.encode())) % 2**32)
    kind = _kind(name, shape)
    noise = rs.standard_normal(shape)
    if kind == "norm_weight":
        values = 1.0 + 0.1 * noise
    elif kind == "bias":
        values = 0.1 * noise
    elif name.endswith("kpt_query"):
        values = 0.5 * noise
    else:
        fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else 1
        values = noise * np.sqrt(2.0 / fan_in)
    return values.astype(np.float32)


def generated_names(shapes: Mapping[str, tuple[int, ...]]) -> list[str]:
    """The names whose values ``generate`` makes (all but BatchNorm buffers), sorted."""
    return sorted(n for n, s in shapes.items() if _kind(n, tuple(s)) != "buffer")


def generate_all(shapes: Mapping[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    return {n: generate(n, tuple(shapes[n])) for n in generated_names(shapes)}


def moments(arrays: Mapping[str, np.ndarray]) -> dict[str, list[float]]:
    """Per name [sum, sum |x|, sum x^2, max |x|, sum w x] (float64) of the float32 values, with
    integer weights w = (flat index mod 7) - 3 so that a permuted or transposed layout shows.

    The values come from ``RandomState.standard_normal``, whose polar method calls libm's log:
    another CPU (or libm build) may round one of millions of values differently in the last
    bit, which breaks a SHA-256 but moves these sums by ~1e-7 relative; other values (a changed
    seed, scale or name rule) move them by far more (``moments_close``)."""
    out = {}
    for name in sorted(arrays):
        a = np.asarray(arrays[name], np.float32).astype(np.float64).ravel()
        w = np.arange(a.size) % 7 - 3.0
        out[name] = [float(a.sum()), float(np.abs(a).sum()), float((a * a).sum()),
                     float(np.abs(a).max()), float((w * a).sum())]  # fmt: skip
    return out


def moments_close(got: Mapping, want: Mapping, rtol: float = 1e-6) -> list[str]:
    """Names whose ``moments`` differ beyond ``rtol`` (the signed sums relative to sum |x|)."""
    bad = sorted(set(got) ^ set(want))
    for name in sorted(set(got) & set(want)):
        (s, a, q, m, ws), (s0, a0, q0, m0, ws0) = got[name], want[name]
        signed = max(abs(s - s0), abs(ws - ws0) / 3)  # |sum w x| <= 3 sum |x|
        if signed > rtol * max(a0, 1e-30) or not np.allclose([a, q, m], [a0, q0, m0], rtol, 0):
            bad.append(name)
    return bad


def digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over the names and float32 bytes, in sorted name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        h.update(name.encode())
        h.update(np.ascontiguousarray(arrays[name], np.float32).tobytes())
    return h.hexdigest()
