"""Learning, not just running: a few hundred Adam steps on a fixed batch of posed boxes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from compose_jax import ops

STEPS = 300
LR = 6e-3  # peak of a cosine decay to 0; at 3e-3 one box ended at ~7 deg after 300 steps


def test_adam_on_fixed_batch_reduces_loss_10x_and_recovers_pose(
    grad_fn, eval_forward, tiny_split, tiny_batch
):
    _, params, rest = tiny_split
    tx = optax.adam(optax.cosine_decay_schedule(LR, STEPS))
    opt = tx.init(params)

    @jax.jit
    def update(grads, opt, params):
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt

    w = jnp.ones((2,), jnp.float32)
    rest0 = rest
    for step in range(STEPS):
        parts, grads, rest = grad_fn(params, rest, tiny_batch, w)
        if step == 0:
            first = float(parts[0])
            # train mode moved the BatchNorm running statistics
            moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), rest, rest0)
            assert all(jax.tree.leaves(moved))
        params, opt = update(grads, opt, params)
    final = float(grad_fn(params, rest, tiny_batch, w)[0][0])
    assert np.isfinite(final) and first / final >= 10.0, (first, final)

    out, _ = eval_forward(params, rest, tiny_batch)  # eval mode: running statistics
    rot_err = np.degrees(np.asarray(ops.geodesic_angle(out.rotation, tiny_batch["rotation"])))
    t_err = np.linalg.norm(np.asarray(out.translation - tiny_batch["translation"]), axis=-1)
    print(
        f"\nL_all {first:.3f} -> {final:.4f}; rotation error (deg) {rot_err}; "
        f"translation error (cm) {100 * t_err}"
    )
    assert rot_err.max() < 5.0, rot_err
    assert t_err.max() < 0.02, t_err
    np.testing.assert_allclose(out.scale, tiny_batch["scale"], rtol=0.1)
