"""The model-agnostic training loop: resume, steps, logging, validation, checkpoints, signals.

`run_training` is what `compose_jax.train.train_and_evaluate` calls with the ComPose parts; the
tests call it with a tiny model. The data iterator protocol is: `next(it)` gives a host batch
(dict of numpy arrays, this process's slice), `it.get_state()` a JSON-able position,
`it.set_state(d)` rewinds to it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator

import jax
import numpy as np

from compose_jax._train_logging import MetricsWriter, plot_curves
from compose_jax._train_state import TrainState, state_from_tree, state_to_tree
from compose_jax.checkpoint import Checkpointer

__all__ = ["NonFiniteLossError", "run_training", "stop_on_signals"]

log = logging.getLogger("compose_jax.train")


_SHOWN = ("loss", "rot_err_deg", "trans_err_cm", "acc_5deg_2cm", "acc_10deg_5cm", "cd_x1e3")


class NonFiniteLossError(RuntimeError):
    """Too many consecutive training steps had a non-finite loss or gradient."""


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
    """Mean of each per-example sum over the validation batches."""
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
    return {k: v / max(count, 1.0) for k, v in sums.items()} | {"examples": count}


def _progress(total: int, initial: int, enabled: bool):
    if not enabled or jax.process_index() != 0:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True)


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
) -> TrainState:
    """Train until `num_steps` (resuming from `checkpointer`'s latest step) or a stop signal.

    Each step: next host batch -> `place_batch` (device, sharded) -> `train_step`. Every
    `log_every` steps the window's mean metrics go to metrics.jsonl with steps/s and step time;
    every `eval_every` steps (and at the end) `eval_step` runs over `make_val_iter()` (its outputs
    are per-batch sums plus a `count`); checkpoints follow `checkpointer.save_every`, plus one at
    the end or on SIGTERM/SIGINT. After `max_nonfinite_streak` skipped steps in a row it raises
    NonFiniteLossError without saving, so the newest checkpoint on disk is the last good one.

    Returns:
      The final TrainState (at `num_steps`, or where a signal stopped it).
    """
    start = checkpointer.latest_step()
    if start is not None:
        tree, data_state, _ = checkpointer.restore(state_to_tree(state), start)
        state = state_from_tree(tree)
        train_iter.set_state(data_state)
        log.info("resumed from step %d in %s", start, checkpointer.directory)
    step = int(jax.device_get(state.step))
    writer = MetricsWriter(workdir, resume_step=step)
    metrics_path, png_path = writer.path, os.path.join(workdir, "training_curves.png")
    bar = _progress(num_steps, step, progress)
    window: list[dict] = []
    t_window, first = time.perf_counter(), True

    def evaluate():
        if eval_step is None or make_val_iter is None:
            return
        t0 = time.perf_counter()
        scalars = _validate(eval_step, state, make_val_iter, place_batch, eval_batches)
        writer.write("val", step, scalars | {"eval_time_s": time.perf_counter() - t0})
        plot_curves(metrics_path, png_path)
        if bar is not None:
            shown = [k for k in _SHOWN if k in scalars] or sorted(scalars)
            bar.write(f"step {step} val: " + ", ".join(f"{k} {scalars[k]:.4g}" for k in shown))

    try:
        with stop_on_signals() as stop:
            while step < num_steps and not stop:
                t0 = time.perf_counter()
                batch = place_batch(next(train_iter))
                state, metrics = train_step(state, batch)
                metrics = jax.device_get(metrics)
                step += 1
                dt = time.perf_counter() - t0
                if first:
                    writer.write("train", step, {"first_step_s": dt})
                    first, t_window = False, time.perf_counter()
                else:
                    window.append(metrics | {"step_time_s": dt})
                if metrics["nonfinite_streak"] >= max_nonfinite_streak:
                    raise NonFiniteLossError(
                        f"{int(metrics['nonfinite_streak'])} consecutive steps (up to step {step}) "
                        "had a non-finite loss or gradient; their updates were skipped and the run "
                        f"stops here. Newest good checkpoint: step {checkpointer.latest_step()} in "
                        f"{checkpointer.directory}. Try a lower --config.optim.learning_rate or "
                        "--config.optim.grad_clip_norm=1.0."
                    )
                if window and (step % log_every == 0 or step == num_steps):
                    elapsed = time.perf_counter() - t_window
                    row = {k: float(np.mean([m[k] for m in window])) for k in window[0]}
                    row |= {"steps_per_s": len(window) / max(elapsed, 1e-9)}
                    row |= {"nonfinite_total": int(jax.device_get(state.nonfinite_total))}
                    writer.write("train", step, row)
                    if bar is not None:
                        bar.set_postfix(loss=f"{row['loss']:.4g}", refresh=False)
                    if plot_every and (step // log_every) % plot_every == 0:
                        plot_curves(metrics_path, png_path)
                    window, t_window = [], time.perf_counter()
                checkpointer.save(
                    step,
                    state_to_tree(state),
                    data_state=train_iter.get_state(),
                    config=config_dict,
                )
                if eval_every and step % eval_every == 0 and step < num_steps:
                    evaluate()
                if bar is not None:
                    bar.update(1)
            if stop:
                log.warning("stopped by signal at step %d", step)
            checkpointer.save(
                step,
                state_to_tree(state),
                data_state=train_iter.get_state(),
                config=config_dict,
                force=True,
            )
            if step >= num_steps and not stop:
                evaluate()
            plot_curves(metrics_path, png_path)
    finally:
        if bar is not None:
            bar.close()
        checkpointer.wait()
    return state
