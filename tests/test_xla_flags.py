"""The XLA CPU defaults compose_jax adds on import."""

import os
import subprocess
import sys

from compose_jax._xla_flags import CPU_FLAGS, apply_cpu_defaults


def test_adds_missing_flags_and_respects_the_users():
    env = {}
    added = apply_cpu_defaults(env)
    assert added and all(f"--{name}" in env["XLA_FLAGS"] for name in CPU_FLAGS)
    name = next(iter(CPU_FLAGS))
    env = {"XLA_FLAGS": f"--{name}=true --xla_cpu_enable_fast_math=false"}
    assert apply_cpu_defaults(env) == []
    assert env["XLA_FLAGS"] == f"--{name}=true --xla_cpu_enable_fast_math=false"
    env = {"COMPOSE_JAX_XLA_DEFAULTS": "0"}
    assert apply_cpu_defaults(env) == [] and "XLA_FLAGS" not in env


def test_import_sets_the_flags_before_the_backend_starts():
    code = "import os, compose_jax, jax; jax.numpy.ones(2).sum(); print(os.environ['XLA_FLAGS'])"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert next(iter(CPU_FLAGS)) in out.stdout
