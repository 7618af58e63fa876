"""Keep freed memory in the process heap instead of handing it back to the kernel (glibc only).

XLA's CPU runtime allocates each execution's temporaries (2-3 GB for the ComPose train step at
B = 24) with the C library's ``malloc``. glibc serves blocks above its mmap threshold (at most
32 MiB) with a fresh ``mmap`` and returns them with ``munmap`` on ``free``, so every train step
touches its temporaries as new pages: about 680 k minor page faults per step, which a real
``bin/train`` run on the 2-core machine spent 0.36 of its 1.70 busy cores on (system time,
measured from ``/proc`` over two minutes of training; docs/performance.md).

``keep_freed_memory()`` sets three ``mallopt(3)`` parameters: ``M_MMAP_MAX = 0`` (no block is
served by ``mmap``; large ones come from the heap), ``M_TRIM_THRESHOLD = -1`` (the heap is never
trimmed) and ``M_ARENA_MAX = 1`` (every thread allocates from the main heap: XLA's worker threads
would otherwise get arenas of at most 64 MiB, and glibc serves a larger block in such an arena
with ``mmap`` whatever ``M_MMAP_MAX`` says). From the second step on the temporaries reuse pages
that are already mapped. Threads that allocated before the call keep their arena, so the tools
call it before the JAX backend starts.
The price is that the process keeps its peak heap until it exits, which a training or
evaluation process reaches every step anyway.

The command-line tools call it first thing (``compose_jax.cli.prepare_process``), and it acts
only where ``COMPOSE_JAX_KEEP_HEAP=1`` is set: opt-in, because its measured effect is mixed
(docs/performance.md, "Page faults"). On the 2-vCPU AMD EPYC it removed the faults (537 k -> 0
per train step, 208 k -> 2 k per inference at B = 24) and made inference at B = 24 1.3-1.5x
faster, but left the train step where it was (5.2-5.3 s both ways) and may make B = 1 inference
slower (one arena for every thread). A library user with a long-running JAX loop can call it
too. It changes only where memory comes from, never a computed value.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import Mapping

# glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_M_ARENA_MAX = -8

_applied: bool | None = None


def _glibc_mallopt():
    """glibc's ``mallopt``, or None on another C library / platform."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version  # noqa: B018  (only glibc has it; musl does not)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return mallopt


def keep_freed_memory(environ: Mapping[str, str] = os.environ) -> bool:
    """Applies ``M_MMAP_MAX = 0``, ``M_TRIM_THRESHOLD = -1`` and ``M_ARENA_MAX = 1`` once per
    process where ``environ["COMPOSE_JAX_KEEP_HEAP"]`` is ``"1"``; returns whether they are in
    effect (False where the variable is unset or ``0``, or the C library is not glibc)."""
    global _applied
    if _applied is not None:
        return _applied
    if environ.get("COMPOSE_JAX_KEEP_HEAP", "0") != "1":
        _applied = False
        return False
    mallopt = _glibc_mallopt()
    # mallopt returns 1 on success; a failure of either leaves glibc's defaults in place
    _applied = bool(
        mallopt is not None
        and mallopt(_M_ARENA_MAX, 1) == 1
        and mallopt(_M_MMAP_MAX, 0) == 1
        and mallopt(_M_TRIM_THRESHOLD, -1) == 1
    )
    return _applied
