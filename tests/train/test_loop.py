"""The training loop: exact resume after a signal, non-finite stop, logs, retention."""

import json
import os
import signal

import jax
import numpy as np
import pytest
from _train_tiny import SyntheticIterator, TinyNet, make_mesh, placer, tiny_eval, tiny_loss
from flax import nnx

from compose_jax._train_loop import NonFiniteLossError, run_training
from compose_jax._train_state import (
    create_train_state,
    make_optimizer,
    make_schedule,
    state_to_tree,
)
from compose_jax._train_step import make_eval_step, make_train_step, replicate
from compose_jax.checkpoint import Checkpointer

B, TOTAL = 8, 12


class SignalAt(SyntheticIterator):
    """Sends `signum` to this process while producing batch `at` (mid-step, as a user would)."""

    def __init__(self, *args, at=None, signum=signal.SIGTERM, **kw):
        super().__init__(*args, **kw)
        self.at, self.signum = at, signum

    def __next__(self):
        if self.index == self.at:
            os.kill(os.getpid(), self.signum)
        return super().__next__()


def train(
    workdir,
    *,
    stop_at=None,
    signum=signal.SIGTERM,
    nan_at=(),
    streak=20,
    keep=3,
    save_every=4,
    n_dev=1,
    eval_every=0,
):
    mesh = make_mesh(n_dev)
    schedule = make_schedule(learning_rate=1e-2, total_steps=TOTAL, warmup_steps=2)
    tx = make_optimizer(schedule, grad_clip_norm=1.0)
    graphdef, state = create_train_state(TinyNet(rngs=nnx.Rngs(0)), tx)
    state = replicate(state, mesh)
    it = SignalAt(B, at=stop_at, signum=signum, nan_at=nan_at)
    place = placer(mesh)
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), save_every=save_every, keep=keep)
    try:
        return run_training(
            state=state,
            train_step=make_train_step(graphdef, tx, tiny_loss, schedule, seed=0, mesh=mesh),
            train_iter=it,
            place_batch=place,
            workdir=workdir,
            num_steps=TOTAL,
            checkpointer=ckpt,
            config_dict={"note": "tiny"},
            eval_step=make_eval_step(graphdef, tiny_eval, mesh=mesh),
            make_val_iter=lambda: SyntheticIterator(B, seed=99),
            eval_batches=2,
            eval_every=eval_every,
            log_every=3,
            max_nonfinite_streak=streak,
            plot_every=1,
            progress=False,
        ), ckpt.all_steps()
    finally:
        ckpt.close()


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    return train(str(tmp_path_factory.mktemp("straight")), eval_every=6)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_resume_after_signal_is_bitwise_exact(tmp_path, straight_run, signum):
    (ref, _), wd = straight_run, str(tmp_path)
    half, steps = train(wd, stop_at=TOTAL // 2 - 1, signum=signum)
    assert int(half.step) == TOTAL // 2, "the signal should stop the run after the current step"
    assert TOTAL // 2 in steps, "a checkpoint is written on the signal"
    assert signal.getsignal(signum) is not None  # handlers are restored afterwards
    final, _ = train(wd)
    assert int(final.step) == TOTAL
    for a, b in zip(jax.tree.leaves(jax.device_get(ref)), jax.tree.leaves(jax.device_get(final))):
        np.testing.assert_array_equal(a, b)  # CPU XLA is deterministic: same program, same bits
    rows = [json.loads(line) for line in open(os.path.join(wd, "metrics.jsonl"))]
    train_steps = [r["step"] for r in rows if r["split"] == "train" and "loss" in r]
    assert train_steps == sorted(set(train_steps)), "resume must not duplicate metric rows"


def test_logs_plots_and_retention(tmp_path):
    wd = str(tmp_path)
    _, steps = train(wd, keep=2, save_every=2, eval_every=6)
    assert steps == [10, 12]
    rows = [json.loads(line) for line in open(os.path.join(wd, "metrics.jsonl"))]
    tr = [r for r in rows if r["split"] == "train" and "loss" in r]
    val = [r for r in rows if r["split"] == "val"]
    assert [r["step"] for r in tr] == [3, 6, 9, 12]
    assert {
        "loss",
        "mse",
        "abs",
        "lr",
        "grad_norm",
        "skipped",
        "nonfinite_total",
        "step_time_s",
        "steps_per_s",
    } <= set(tr[0])
    assert [r["step"] for r in val] == [0, 6, 12] and val[0]["examples"] == 2 * B
    assert val[0]["loss"] > val[-1]["loss"]
    assert "first_step_s" in [r for r in rows if r["split"] == "train"][0]
    png = open(os.path.join(wd, "training_curves.png"), "rb").read(8)
    assert png.startswith(b"\x89PNG")


def test_nonfinite_streak_stops_and_keeps_last_good_checkpoint(tmp_path):
    wd = str(tmp_path)
    with pytest.raises(NonFiniteLossError, match="3 consecutive steps .* step 8"):
        train(wd, nan_at=tuple(range(5, 100)), streak=3, save_every=2)
    with Checkpointer(os.path.join(wd, "checkpoints"), save_every=2) as ckpt:
        assert ckpt.latest_step() == 6  # the save at 8 never happens: the streak (6, 7, 8) hit 3
        _, state = create_train_state(TinyNet(rngs=nnx.Rngs(1)), optimizer())
        tree, data, _ = ckpt.restore(state_to_tree(state))
    assert data == {"index": 6}
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(tree["params"]))


def optimizer():
    schedule = make_schedule(learning_rate=1e-2, total_steps=TOTAL, warmup_steps=2)
    return make_optimizer(schedule, grad_clip_norm=1.0)


def test_bad_loop_arguments_raise(tmp_path):
    with pytest.raises(ValueError, match="log_every must be an integer >= 1, got 0"):
        run_training(
            state=None,
            train_step=None,
            train_iter=None,
            place_batch=None,
            workdir=str(tmp_path),
            num_steps=4,
            checkpointer=None,
            config_dict={},
            log_every=0,
        )


def test_validate_averages_per_category_rows_over_their_own_examples():
    from compose_jax._train_loop import _validate

    # two batches: rot errors [10, 20 | mug, laptop] and [30 | mug]; the bowl never appears
    batches = [
        {
            "rot_err_deg": 30.0,
            "rot_err_deg/mug": 10.0,
            "rot_err_deg/laptop": 20.0,
            "rot_err_deg/bowl": 0.0,
            "n/mug": 1.0,
            "n/laptop": 1.0,
            "n/bowl": 0.0,
            "count": 2.0,
        },
        {
            "rot_err_deg": 30.0,
            "rot_err_deg/mug": 30.0,
            "rot_err_deg/laptop": 0.0,
            "rot_err_deg/bowl": 0.0,
            "n/mug": 1.0,
            "n/laptop": 0.0,
            "n/bowl": 0.0,
            "count": 1.0,
        },
    ]
    out = _validate(lambda state, b: dict(b), None, lambda: iter(batches), lambda b: b, 0)
    assert out["examples"] == 3 and out["rot_err_deg"] == 20.0
    assert out["rot_err_deg/mug"] == 20.0 and out["rot_err_deg/laptop"] == 20.0
    assert out["n/mug"] == 2.0 and out["n/laptop"] == 1.0
    assert np.isnan(out["rot_err_deg/bowl"])  # no example: written as null, not 0
