"""compose-jax: ComPose (CVPR 2026) category-level pose and size estimation in JAX/Flax.

Layout (one-way imports): ops -> losses -> models -> data/train/evaluators -> bin.
``compose_jax.ops`` and ``compose_jax.losses`` are pure ``jax.numpy`` and never import
flax, optax, orbax or ml_collections, so they can be reused in any JAX pipeline.
"""

__version__ = "0.1.0"
