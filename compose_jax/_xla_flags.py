"""XLA CPU defaults that measured fastest for this network (docs/performance.md).

``import compose_jax`` adds them to ``XLA_FLAGS`` unless the variable already names the flag or
``COMPOSE_JAX_XLA_DEFAULTS=0`` is set. XLA reads ``XLA_FLAGS`` when JAX creates its first backend,
so the defaults apply when compose_jax is imported before any JAX computation has run (the
command-line tools do this); importing it later changes nothing.

- ``--xla_cpu_enable_concurrency_optimized_scheduler=false``: XLA's CPU scheduler otherwise
  orders independent operations to run side by side, and on a 2-core machine two concurrent
  thunks each get half the cores while intra-op parallelism already uses both; the train step at
  B=24 measured 5.6-5.8 s with the flag against 7.1-7.4 s without it (same run). It only affects
  the order of operations on the CPU backend, never the numerics or accelerator backends.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

CPU_FLAGS = {"xla_cpu_enable_concurrency_optimized_scheduler": "false"}


def apply_cpu_defaults(environ: MutableMapping[str, str] = os.environ) -> list[str]:
    """Adds the flags of ``CPU_FLAGS`` that ``environ["XLA_FLAGS"]`` does not set; returns them."""
    if environ.get("COMPOSE_JAX_XLA_DEFAULTS", "1") == "0":
        return []
    current = environ.get("XLA_FLAGS", "")
    added = [f"--{name}={value}" for name, value in CPU_FLAGS.items() if f"--{name}" not in current]
    if added:
        environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
    return added
