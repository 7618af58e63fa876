"""The command-line applications (`[project.scripts]` in pyproject.toml; `bin/` wraps them):

  compose-train         `compose_jax.cli.train`         train / resume a run
  compose-evaluate      `compose_jax.cli.evaluate`      score result pickles or a checkpoint
  compose-predict       `compose_jax.cli.predict`       pose and size of one input
  compose-overfit       `compose_jax.cli.overfit`       the rotation fit on fixed instances
  compose-make-dataset  `compose_jax.cli.make_dataset`  render procedural shards / NOCS layouts
  compose-export        `compose_jax.cli.export`        a checkpoint as model.safetensors + config.json
  compose-compare       `compose_jax.cli.compare`       the Fig. 2 / Tab. 4 comparison systems

`bin/ablate` and `bin/bench` stay scripts of the checkout (they drive `configs/` and
`benchmarks/`).

Each command defines its absl flags in a cached `_define_flags()` that its `run()` calls, not at
import, so these modules can be imported together in one process (a notebook, a test) without
colliding on the flag names they share (--config, --workdir, --out).
"""

from __future__ import annotations

import os

__all__ = ["COMPILE_CACHE", "prepare_process", "use_compile_cache"]

# compiled networks are reused across runs and commands (resume, evaluate, predict)
COMPILE_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "compose_jax_jit")


def use_compile_cache() -> str:
    """Point JAX's persistent compilation cache at `$JAX_COMPILATION_CACHE_DIR` (default
    `~/.cache/compose_jax_jit`), after deleting entries a full disk or a kill cut short (JAX
    would neither use nor rewrite them: see compose_jax._compile_cache); returns the folder."""
    import jax

    from compose_jax._compile_cache import drop_broken_cache_entries

    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR", COMPILE_CACHE)
    drop_broken_cache_entries(folder)
    jax.config.update("jax_compilation_cache_dir", folder)
    return folder


def prepare_process() -> str:
    """What every command does before its first JAX computation: with `COMPOSE_JAX_KEEP_HEAP=1`,
    keep freed memory in the heap (`compose_jax._heap.keep_freed_memory`: no page faults on each
    step's temporaries; opt-in), and use the persistent compilation cache (`use_compile_cache`);
    returns the cache folder."""
    from compose_jax._heap import keep_freed_memory

    keep_freed_memory()
    return use_compile_cache()
