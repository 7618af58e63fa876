"""compose_jax.profiling: scope classification and a real trace of a small program."""

import jax
import jax.numpy as jnp
import pytest

from compose_jax import profiling


def test_classify_strips_transforms_and_picks_the_innermost_listed_scope():
    stages = ("pointnet2/sa1", "encoder", "encoder/attention", "loss/com")
    assert profiling.classify("jit(step)/jvp(pointnet2)/sa1/mlp/dot_general", stages) == (
        "pointnet2/sa1",
        False,
    )
    assert profiling.classify("jit(step)/transpose(jvp(encoder))/attention/reduce_sum", stages) == (
        "encoder/attention",
        True,
    )
    assert profiling.classify("jit(step)/jvp(encoder)/pe/add", stages) == ("encoder", False)
    assert profiling.classify("jit(step)/jvp(loss)/com/while/body/reduce", stages) == (
        "loss/com",
        False,
    )
    assert profiling.classify("jit(step)/add", stages) == ("(other)", False)
    assert profiling.classify("", stages) == ("(other)", False)


def _program(x, w):
    with jax.named_scope("heavy"):
        for _ in range(4):
            x = jnp.tanh(x @ w)
    with jax.named_scope("light"):
        x = x + 1.0
    return jnp.sum(x)


def test_profile_attributes_forward_and_backward_time_to_scopes():
    x = jax.random.normal(jax.random.key(0), (384, 384))
    w = jax.random.normal(jax.random.key(1), (384, 384)) * 0.05
    compiled = jax.jit(jax.value_and_grad(_program, argnums=1)).lower(x, w).compile()
    scopes = profiling.instruction_scopes(compiled.as_text())
    assert any("heavy" in v for v in scopes.values())
    rows, info = profiling.profile_compiled(
        compiled, (x, w), stages=("heavy", "light"), reps=2, warmup=1
    )
    by = {r.stage: r for r in rows}
    assert set(by) == {"heavy", "light", "(other)"}
    # 4 matmuls + tanh forward and their transposes backward dominate the elementwise add
    assert by["heavy"].forward_s > 0 and by["heavy"].backward_s > 0
    assert by["heavy"].total_s > 5 * by["light"].total_s
    total = sum(r.total_s for r in rows)
    assert total == pytest.approx(info.traced_s, rel=1e-6)
    assert info.wall_s > 0 and info.main_thread_s <= info.traced_s + 1e-12
    table = profiling.format_breakdown(rows, info, title="t")
    assert "| heavy |" in table and "**sum**" in table


def test_profile_rejects_zero_reps():
    compiled = jax.jit(lambda x: x + 1).lower(jnp.zeros(3)).compile()
    with pytest.raises(ValueError, match="reps"):
        profiling.profile_compiled(compiled, (jnp.zeros(3),), stages=(), reps=0)
