"""The training loop: exact resume after a signal, non-finite stop, logs, retention."""

import json
import logging
import os
import re
import shutil
import signal

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from _train_tiny import SyntheticIterator, TinyNet, make_mesh, placer, tiny_eval, tiny_loss
from flax import nnx

from compose_jax.checkpoint import Checkpointer
from compose_jax.sharding import replicate
from compose_jax.train.loop import NonFiniteLossError, run_training
from compose_jax.train.metrics import loss_terms
from compose_jax.train.optim import make_optimizer, make_schedule
from compose_jax.train.state import create_train_state, state_to_tree
from compose_jax.train.step import make_eval_step, make_train_step

B, TOTAL = 8, 12


class Killed(Exception):
    """Stands in for kill -9: the run dies without its end-of-run save."""


class SignalAt(SyntheticIterator):
    """Sends `signum` to this process while producing batch `at` (mid-step, as a user would);
    raises Killed while producing batch `die_at`."""

    def __init__(self, *args, at=None, signum=signal.SIGTERM, die_at=None, **kw):
        super().__init__(*args, **kw)
        self.at, self.signum, self.die_at = at, signum, die_at

    def __next__(self):
        if self.index == self.at:
            os.kill(os.getpid(), self.signum)
        if self.index == self.die_at:
            raise Killed(self.index)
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
    schedule=None,
    max_abs_param=None,
    restore_step=None,
    die_at=None,
    log_every=3,
):
    mesh = make_mesh(n_dev)
    if schedule is None:
        schedule = make_schedule(learning_rate=1e-2, total_steps=TOTAL, warmup_steps=2)
    tx = make_optimizer(schedule, grad_clip_norm=1.0)
    graphdef, state = create_train_state(TinyNet(rngs=nnx.Rngs(0)), tx)
    state = replicate(state, mesh)
    it = SignalAt(B, at=stop_at, signum=signum, nan_at=nan_at, die_at=die_at)
    place = placer(mesh)
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), save_every=save_every, keep=keep)
    try:
        return run_training(
            state=state,
            train_step=make_train_step(
                graphdef, tx, tiny_loss, schedule, seed=0, mesh=mesh, max_abs_param=max_abs_param
            ),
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
            log_every=log_every,
            max_nonfinite_streak=streak,
            plot_every=1,
            progress=False,
            restore_step=restore_step,
        ), ckpt.all_steps()
    finally:
        ckpt.close()


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("straight"))
    state, steps = train(workdir, eval_every=6)
    return state, steps, workdir


def rows(workdir):
    return [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]


def assert_same_state(a, b):
    for x, y in zip(jax.tree.leaves(jax.device_get(a)), jax.tree.leaves(jax.device_get(b))):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_resume_after_signal_is_bitwise_exact(tmp_path, straight_run, signum):
    (ref, _, _), wd = straight_run, str(tmp_path)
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
    assert "first_step_s" in [r for r in rows if r["split"] == "startup"][0]
    png = open(os.path.join(wd, "training_curves.png"), "rb").read(8)
    assert png.startswith(b"\x89PNG")
    # the loss-terms panel holds the loss terms only, not the loader's counters or timings
    counters = {"split": "train", "step": 13, "skipped_instances": 4, "nonfinite_streak": 0}
    assert loss_terms(tr + [counters]) == ["abs", "mse"]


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
    from compose_jax.train.loop import _validate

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


# --- non-finite and diverging updates never reach a checkpoint (issue 12, item 2) -------------


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
@pytest.mark.parametrize("lr", [1e39, 1e9], ids=["lr1e39_inf", "lr1e9_huge"])
def test_overflowing_learning_rate_never_reaches_a_checkpoint(tmp_path, lr):
    wd = str(tmp_path)
    with pytest.raises(NonFiniteLossError, match=r"Newest good checkpoint: step (\d+)") as info:
        train(
            wd,
            schedule=optax.constant_schedule(lr),
            max_abs_param=1e6,
            streak=5,
            save_every=2,
        )
    named = int(re.search(r"Newest good checkpoint: step (\d+)", str(info.value)).group(1))
    with Checkpointer(os.path.join(wd, "checkpoints"), save_every=2) as ckpt:
        assert named == ckpt.latest_step() and ckpt.all_steps()
        _, target = create_train_state(TinyNet(rngs=nnx.Rngs(1)), optimizer())
        for step in ckpt.all_steps():
            tree, _, _ = ckpt.restore(state_to_tree(target), step)
            for leaf in jax.tree.leaves(tree):
                leaf = np.asarray(leaf)
                assert np.isfinite(leaf).all(), step
                assert np.abs(leaf).max(initial=0) < 1e3, (step, np.abs(leaf).max())


def test_checkpointer_never_saves_a_nonfinite_state(tmp_path):
    with Checkpointer(str(tmp_path), save_every=1) as ckpt:
        assert not ckpt.save(1, {"w": jnp.array([1.0, jnp.nan]), "n": jnp.int32(1)})
        assert not ckpt.save(2, {"w": jnp.array([1.0, jnp.inf])})
        assert ckpt.save(3, {"w": jnp.array([1.0, 2.0])})
        ckpt.wait()
        assert ckpt.all_steps() == [3]


# --- corrupt newest checkpoint: fall back; pick a step explicitly (item 3) -------------------


def test_resume_falls_back_past_a_corrupt_newest_checkpoint(tmp_path, straight_run, caplog):
    ref, _, _ = straight_run
    wd = str(tmp_path)
    train(wd, stop_at=TOTAL - 3)  # stops (and saves) at step 10; periodic saves at 4 and 8
    ckpts = os.path.join(wd, "checkpoints")
    assert sorted(int(n) for n in os.listdir(ckpts) if n.isdigit()) == [4, 8, 10]
    shutil.rmtree(os.path.join(ckpts, "10", "state"))
    with caplog.at_level(logging.WARNING):
        final, steps = train(wd)
    assert "checkpoint step 10" in caplog.text and "restored step 8" in caplog.text
    assert os.path.isdir(os.path.join(ckpts, "10.corrupt")), os.listdir(ckpts)
    assert steps == [4, 8, 12]  # the step numbers after the bad one are saved again
    assert_same_state(ref, final)  # resumed exactly from step 8
    train_steps = [r["step"] for r in rows(wd) if r["split"] == "train" and "loss" in r]
    assert train_steps == [3, 6, 9, 12], train_steps  # the log was cut back to step 8


def test_restore_step_restarts_from_an_explicit_step(tmp_path, straight_run):
    ref, _, _ = straight_run
    wd = str(tmp_path)
    train(wd, save_every=2, keep=10)
    final, steps = train(wd, save_every=2, keep=10, restore_step=6)
    ckpts = os.listdir(os.path.join(wd, "checkpoints"))
    assert {"8.superseded", "10.superseded", "12.superseded"} <= set(ckpts), ckpts
    assert steps == [2, 4, 6, 8, 10, 12]
    assert_same_state(ref, final)
    with pytest.raises(FileNotFoundError, match="step 5"):
        train(wd, save_every=2, restore_step=5)


# --- metrics.jsonl is idempotent across restarts (item 6) -------------------------------------


def test_restart_before_the_first_checkpoint_writes_one_step0_val_row(tmp_path):
    wd = str(tmp_path)
    for _ in range(2):  # killed twice before the first checkpoint (step 4)
        with pytest.raises(Killed):
            train(wd, eval_every=6, die_at=2)
    assert not [n for n in os.listdir(os.path.join(wd, "checkpoints")) if n.isdigit()]
    train(wd, eval_every=6)
    val = [r["step"] for r in rows(wd) if r["split"] == "val"]
    assert val == [0, 6, 12], val
    first = [r["step"] for r in rows(wd) if "first_step_s" in r]
    assert first == [1], first


def test_rerunning_a_finished_workdir_adds_no_row(tmp_path):
    wd = str(tmp_path)
    train(wd, eval_every=6)
    before = open(os.path.join(wd, "metrics.jsonl")).read()
    train(wd, eval_every=6)
    assert open(os.path.join(wd, "metrics.jsonl")).read() == before


def test_first_step_after_resume_is_in_the_window_mean(tmp_path, straight_run):
    _, _, ref_wd = straight_run
    wd = str(tmp_path)
    train(wd, stop_at=TOTAL // 2 - 1, eval_every=6)  # stops at 6; resumes with step 7
    train(wd, eval_every=6)
    got = {r["step"]: r for r in rows(wd) if r["split"] == "train" and "loss" in r}
    want = {r["step"]: r for r in rows(ref_wd) if r["split"] == "train" and "loss" in r}
    assert sorted(got) == sorted(want) == [3, 6, 9, 12]
    for step in got:  # the same steps in each window: the same means (resume is bitwise exact)
        for key in ("loss", "mse", "abs", "grad_norm", "lr"):
            assert got[step][key] == pytest.approx(want[step][key], rel=1e-6), (step, key)
    assert [r["step"] for r in rows(wd) if r["split"] == "val"] == [0, 6, 12]


def test_signal_stop_logs_the_unfinished_window(tmp_path):
    wd = str(tmp_path)
    train(wd, stop_at=3)  # stops at step 4: window [4] is logged before the final save
    train(wd)
    steps = [r["step"] for r in rows(wd) if r["split"] == "train" and "loss" in r]
    assert steps == [3, 4, 6, 9, 12], steps
