"""compose-jax: ComPose (CVPR 2026) category-level pose and size estimation in JAX/Flax.

Layout (one-way imports): ops -> losses -> models -> data/train/evaluators -> bin.
``compose_jax.ops`` and ``compose_jax.losses`` are pure ``jax.numpy`` and never import
flax, optax, orbax or ml_collections, so they can be reused in any JAX pipeline.

Importing the package adds the XLA CPU flags that measured fastest to ``XLA_FLAGS`` (see
``compose_jax._xla_flags``; ``COMPOSE_JAX_XLA_DEFAULTS=0`` turns this off).
"""

from compose_jax._xla_flags import apply_cpu_defaults as _apply_cpu_defaults

_apply_cpu_defaults()

__version__ = "0.1.0"
