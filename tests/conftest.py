"""Test-wide JAX set-up: fake CPU devices and the persistent compilation cache.

Must run before any JAX computation initialises the backend (docs/jax_idioms.md §2, §7).
"""

import os

import jax

import compose_jax  # noqa: F401  (adds the XLA CPU defaults before any backend starts)
from compose_jax._compile_cache import drop_broken_cache_entries

N_FAKE_DEVICES = 4
jax.config.update("jax_num_cpu_devices", N_FAKE_DEVICES)
jax.config.update("jax_platforms", "cpu")

_cache = os.environ.get(
    "COMPOSE_JAX_TEST_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "compose_jax_jit")
)
drop_broken_cache_entries(_cache)  # a truncated entry would be recompiled on every run
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
