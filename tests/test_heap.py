"""Freed memory kept in the heap (compose_jax._heap): no page faults on each call's temporaries."""

import json
import os
import subprocess
import sys

import pytest

from compose_jax import _heap

# A jitted function whose temporaries (2048 x 4096 float32 arrays, 32 MiB each, operands of
# matmuls, so XLA materialises them; its buffer assignment shares slots, 64 MiB or more in all)
# are above glibc's largest mmap threshold (32 MiB), so that by default they are mapped and
# unmapped on every call. It reports the minor page faults
# of each of five calls after six warm-up calls (with the heap kept, its first calls grow the
# heap a few times until the layout settles).
_PROBE = r"""
import json, os, resource, sys
from compose_jax.cli import prepare_process
folder = prepare_process()  # what every command-line tool does first
import jax, jax.numpy as jnp
from compose_jax import _heap
@jax.jit
def f(x, w):
    a = x @ w
    return (jnp.tanh(a) @ w.T).sum() + ((a * 2.0) @ w.T).sum() + (jnp.exp(-a * a) @ w.T).sum()
x = jax.random.normal(jax.random.key(0), (2048, 512))
w = jax.random.normal(jax.random.key(1), (512, 4096)) / 32
for _ in range(6):
    jax.block_until_ready(f(x, w))
faults = []
for _ in range(5):
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    jax.block_until_ready(f(x, w))
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
print(json.dumps({"applied": _heap._applied, "faults": faults, "cache": folder}))
"""

glibc = pytest.mark.skipif(_heap._glibc_mallopt() is None, reason="mallopt needs glibc (Linux)")


def _probe(keep: str) -> dict:
    env = dict(os.environ, COMPOSE_JAX_KEEP_HEAP=keep)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc
def test_kept_heap_removes_the_per_call_page_faults():
    off, on = _probe("0"), _probe("1")
    assert off["applied"] is False and on["applied"] is True
    # the premise: with glibc's defaults each call faults its temporaries in anew (measured
    # 8.2 k faults of 4 KiB, 32 MiB); a premise that failed would make the next assertion vacuous
    assert min(off["faults"]) > 4_000, off
    # kept: the temporaries reuse mapped pages (the median call faults a few pages for small
    # objects; a late call may still grow the heap once)
    assert sorted(on["faults"])[2] < 0.05 * min(off["faults"]), (on, off)
    assert on["cache"] == off["cache"]  # prepare_process still points JAX at the compile cache


def test_switch_and_idempotence(monkeypatch):
    monkeypatch.setattr(_heap, "_applied", None)
    assert _heap.keep_freed_memory({}) is False  # opt-in: off unless the variable says 1
    # decided once per process: a later call does not re-read the environment
    assert _heap.keep_freed_memory({"COMPOSE_JAX_KEEP_HEAP": "1"}) is False
    monkeypatch.setattr(_heap, "_applied", None)
    monkeypatch.setattr(_heap, "_glibc_mallopt", lambda: None)  # musl, macOS, Windows
    assert _heap.keep_freed_memory({"COMPOSE_JAX_KEEP_HEAP": "1"}) is False
