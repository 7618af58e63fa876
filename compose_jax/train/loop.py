"""The model-agnostic training loop: resume, steps, logging, validation, checkpoints, signals.

`run_training` is what `compose_jax.train.train_and_evaluate` calls with the ComPose parts; the
tests call it with a tiny model. The data iterator protocol is: `next(it)` gives a host batch
(dict of numpy arrays, this process's slice), `it.get_state()` a JSON-able position,
`it.set_state(d)` rewinds to it.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator

import jax
import numpy as np

from compose_jax.checkpoint import Checkpointer
from compose_jax.train.metrics import MetricsWriter, plot_curves, write_config_json
from compose_jax.train.state import TrainState, state_from_tree, state_to_tree

__all__ = ["NonFiniteLossError", "run_training", "stop_on_signals"]

log = logging.getLogger("compose_jax.train")


_SHOWN = ("loss", "rot_err_deg", "trans_err_cm", "acc_5deg_2cm", "acc_10deg_5cm", "cd_x1e3")


class NonFiniteLossError(RuntimeError):
    """Too many consecutive training steps had a non-finite loss, gradient or updated state."""


class _StopFlag:
    def __init__(self):
        self.signum: int | None = None

    def __bool__(self) -> bool:
        return self.signum is not None


@contextlib.contextmanager
def stop_on_signals(signums=(signal.SIGTERM, signal.SIGINT)):
    """While active, SIGTERM/SIGINT set a flag instead of killing the process.

    The loop checks the flag after each step, saves a checkpoint and returns. A second signal of
    the same kind falls back to the previous handler (a second Ctrl-C interrupts at once). Outside
    the main thread (where Python cannot install handlers) this yields a flag that stays unset.
    """
    flag = _StopFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = {s: signal.getsignal(s) for s in signums}

    def handler(signum, frame):
        if flag.signum == signum:
            prev = previous[signum]
            signal.signal(signum, prev)
            if callable(prev):
                prev(signum, frame)
            return
        flag.signum = signum
        log.warning("received %s: saving a checkpoint and stopping", signal.Signals(signum).name)

    for s in signums:
        signal.signal(s, handler)
    try:
        yield flag
    finally:
        for s, prev in previous.items():
            signal.signal(s, prev)


def _validate(eval_step, state, make_val_iter, place_batch, num_batches) -> dict:
    """Mean of each per-example sum over the validation batches; a per-category key
    ("rot_err_deg/mug") is averaged over that category's examples ("n/mug", kept as a count)."""
    sums: dict[str, float] = {}
    count = 0
    for i, batch in enumerate(make_val_iter()):
        if num_batches and i >= num_batches:
            break
        out = jax.device_get(eval_step(state, place_batch(batch)))
        n = float(out.pop("count"))
        count += n
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v)
    out = {}
    for k, v in sums.items():
        if k.startswith("n/"):  # per-category counts stay counts
            out[k] = v
            continue
        metric, _, category = k.partition("/")
        n = sums.get(f"n/{category}", 0.0) if category else count
        out[k] = v / n if n else float("nan")  # written as null: no example of that category
    return out | {"examples": count}


def _progress(total: int, initial: int, enabled: bool):
    if not enabled or jax.process_index() != 0:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True)


def _host0_flag(value: bool) -> bool:
    """Host 0's `value` on every process (decisions that launch collectives must agree)."""
    if jax.process_count() == 1:
        return bool(value)
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.int32(value)))


class _Loop:
    """State of one `run_training` call: the counters, the metric window, the writers."""

    def __init__(self, state, train_iter, checkpointer, workdir, num_steps, progress, restore_step,
                 config_dict):  # fmt: skip
        target = state_to_tree(state)
        if restore_step is not None:  # an explicit step: no fallback, newer steps moved aside
            tree, data_state, _ = checkpointer.restore(target, restore_step)
            newer = [s for s in checkpointer.all_steps() if s > restore_step]
            if newer:
                log.warning(
                    "restarting from step %d as asked: moving the newer checkpoints %s aside",
                    restore_step,
                    newer,
                )
                checkpointer.set_aside(newer, "superseded")
        elif checkpointer.all_steps():  # the newest step that reads and verifies
            tree, data_state, _ = checkpointer.restore(target, set_aside_bad=True)
        else:
            tree = None
        if tree is not None:
            state = state_from_tree(tree)
            train_iter.set_state(data_state)
            log.info(
                "resumed from step %d in %s", checkpointer.restored_step, checkpointer.directory
            )
        self.state, self.train_iter, self.checkpointer = state, train_iter, checkpointer
        self.step = self.start = int(jax.device_get(state.step))
        # only now, with the run's checkpoint restored (a refused resume writes nothing): the
        # record of the run, rewritten when it was missing or unreadable
        write_config_json(config_dict, workdir)
        self.writer = MetricsWriter(workdir, resume_step=self.step)
        # a validation row at the restart step is already in metrics.jsonl: not written again
        self.val_at_start = _host0_flag(self.writer.has("val", self.step))
        self.png = os.path.join(workdir, "training_curves.png")
        self.bar = _progress(num_steps, self.step, progress)
        self.window: list[dict] = []
        self.t_window, self.first = time.perf_counter(), True

    def record(self, metrics: dict, dt: float, max_streak: int) -> None:
        if self.first:  # trace + compile + first step: its time stays out of the throughput
            # its own split: the logging row of this step is ("train", step)
            self.writer.write("startup", self.step, {"first_step_s": dt})
            self.first, self.t_window = False, time.perf_counter()
            self.window.append(dict(metrics))  # ... but its losses count in the window mean
        else:
            self.window.append(metrics | {"step_time_s": dt})
        if metrics["nonfinite_streak"] >= max_streak:
            self.checkpointer.wait()  # the newest save is on disk before it is named
            raise NonFiniteLossError(
                f"{int(metrics['nonfinite_streak'])} consecutive steps (up to step {self.step}) "
                "had a non-finite loss, gradient or updated state (or a parameter beyond "
                "train.max_abs_param); their updates were skipped and the run stops here. "
                f"Newest good checkpoint: step {self.checkpointer.latest_step()} in "
                f"{self.checkpointer.directory}. Try a lower --config.optim.learning_rate or "
                "--config.optim.grad_clip_norm=1.0."
            )

    def flush(self, plot: bool) -> None:
        """Write the window's mean metrics (one metrics.jsonl row) and reset it."""
        if not self.window:
            return
        elapsed = time.perf_counter() - self.t_window
        keys = dict.fromkeys(k for m in self.window for k in m)
        row = {k: float(np.mean([m[k] for m in self.window if k in m])) for k in keys}
        timed = sum("step_time_s" in m for m in self.window)
        row["step_time_s"] = row.get("step_time_s")  # null: only the first (compile) step
        row["steps_per_s"] = timed / max(elapsed, 1e-9) if timed else None
        row["nonfinite_total"] = int(jax.device_get(self.state.nonfinite_total))
        skipped = getattr(self.train_iter, "skipped_instances", None)
        if skipped is not None:  # instances with <= 16 valid pixels / broken frames, cumulative
            row["skipped_instances"] = int(skipped)
        self.writer.write("train", self.step, row)
        if self.bar is not None:
            self.bar.set_postfix(loss=f"{row['loss']:.4g}", refresh=False)
        if plot:
            plot_curves(self.writer.path, self.png)
        self.window, self.t_window = [], time.perf_counter()

    def save(self, config_dict: dict, force: bool = False) -> None:
        self.checkpointer.save(
            self.step,
            state_to_tree(self.state),
            force=force,
            data_state=self.train_iter.get_state(),
            config=config_dict,
        )

    def evaluate(self, eval_step, make_val_iter, place_batch, eval_batches) -> None:
        if eval_step is None or make_val_iter is None:
            return
        if self.step == self.start and self.val_at_start:
            return  # this row was written before the restart
        t0 = time.perf_counter()
        scalars = _validate(eval_step, self.state, make_val_iter, place_batch, eval_batches)
        if not scalars["examples"]:
            log.warning(
                "validation at step %d saw no complete batch (the last partial batch is dropped): "
                "raise data.val_frames or lower data.batch_size",
                self.step,
            )
        self.writer.write("val", self.step, scalars | {"eval_time_s": time.perf_counter() - t0})
        plot_curves(self.writer.path, self.png)
        if self.bar is not None:
            shown = [k for k in _SHOWN if k in scalars] or sorted(scalars)
            text = ", ".join(f"{k} {scalars[k]:.4g}" for k in shown)
            self.bar.write(f"step {self.step} val: {text}")
        if not self.window:  # keep validation time out of the next throughput window
            self.t_window = time.perf_counter()


def run_training(
    *,
    state: TrainState,
    train_step: Callable[[TrainState, dict], tuple[TrainState, dict]],
    train_iter: Iterator[dict],
    place_batch: Callable[[dict], dict],
    workdir: str,
    num_steps: int,
    checkpointer: Checkpointer,
    config_dict: dict,
    eval_step: Callable[[TrainState, dict], dict] | None = None,
    make_val_iter: Callable[[], Iterable[dict]] | None = None,
    log_every: int = 50,
    eval_every: int = 0,
    eval_batches: int = 0,
    max_nonfinite_streak: int = 20,
    plot_every: int = 0,
    progress: bool = True,
    restore_step: int | None = None,
) -> TrainState:
    """Train until `num_steps` (resuming from `checkpointer`'s latest step) or a stop signal.

    Each step: next host batch -> `place_batch` (device, sharded) -> `train_step`. Every
    `log_every` steps the window's mean metrics go to metrics.jsonl with steps/s and step time
    (the PNG is redrawn every `plot_every` rows); every `eval_every` steps (from step 0) and at
    the end `eval_step` runs over `make_val_iter()` (outputs: per-batch sums plus a `count`; at most
    `eval_batches` batches, 0 = all); checkpoints follow `checkpointer.save_every`, plus one at the
    end or on SIGTERM/SIGINT. After `max_nonfinite_streak` skipped steps in a row it raises
    NonFiniteLossError without saving, so the newest checkpoint on disk is the last good one.

    Resume: from `restore_step` if given (newer steps are moved aside as `<step>.superseded`),
    else from the newest step that reads and verifies (unreadable newer ones are moved aside as
    `<step>.corrupt`, with a warning). metrics.jsonl is cut back to the restored step, and a
    validation row already written at that step is not written again, so rows are never
    duplicated. A window cut short by a signal is logged before the final save. `config_dict`
    goes to `workdir/config.json` once the restore has succeeded (a refused resume writes
    nothing), and to every checkpoint.

    Returns:
      The final TrainState (at `num_steps`, or where a signal stopped it).
    """
    for name, value, low in (
        ("num_steps", num_steps, 0),
        ("log_every", log_every, 1),
        ("eval_every", eval_every, 0),
        ("eval_batches", eval_batches, 0),
        ("max_nonfinite_streak", max_nonfinite_streak, 1),
        ("plot_every", plot_every, 0),
    ):
        if int(value) != value or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if restore_step is not None and (int(restore_step) != restore_step or restore_step < 0):
        raise ValueError(f"restore_step must be None or an integer >= 0, got {restore_step!r}")
    loop = _Loop(
        state, train_iter, checkpointer, workdir, num_steps, progress, restore_step, config_dict
    )
    evaluate = functools.partial(loop.evaluate, eval_step, make_val_iter, place_batch, eval_batches)
    try:
        with stop_on_signals() as stop:
            if eval_every and loop.step % eval_every == 0 and loop.step < num_steps:
                evaluate()  # step 0: the untrained baseline; later: one a kill interrupted
            while loop.step < num_steps and not stop:
                t0 = time.perf_counter()
                loop.state, metrics = train_step(loop.state, place_batch(next(train_iter)))
                metrics = jax.device_get(metrics)
                loop.step += 1
                loop.record(metrics, time.perf_counter() - t0, max_nonfinite_streak)
                if loop.step % log_every == 0 or loop.step == num_steps:
                    loop.flush(plot=bool(plot_every) and (loop.step // log_every) % plot_every == 0)
                loop.save(config_dict)
                if eval_every and loop.step % eval_every == 0 and loop.step < num_steps:
                    evaluate()
                if loop.bar is not None:
                    loop.bar.update(1)
            if stop:
                log.warning("stopped by signal at step %d", loop.step)
                loop.flush(plot=False)  # the resumed run starts a new window after this step
            loop.save(config_dict, force=True)
            if loop.step >= num_steps and not stop:
                evaluate()
            plot_curves(loop.writer.path, loop.png)
    finally:
        if loop.bar is not None:
            loop.bar.close()
        checkpointer.wait()
    return loop.state
