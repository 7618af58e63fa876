"""Opening a trained network: a training folder (`open_run`) or an exported one
(`open_pretrained`, see `compose_jax.inference.export`) gives the same `Run`; `open_model` /
`read_model_config` take either, so evaluation and prediction share one code path."""

from __future__ import annotations

import contextlib
import os
from typing import Any, NamedTuple

__all__ = [
    "Run",
    "open_model",
    "open_pretrained",
    "open_run",
    "read_model_config",
    "read_run_config",
    "readable_checkpoint",
]


class Run(NamedTuple):
    """A trained run opened for inference (see `open_run`)."""

    model: Any  # a ComPose nnx.Module in eval mode
    config: Any  # the run's ml_collections.ConfigDict, in today's layout
    step: int  # the checkpoint step actually restored (exported, for a pretrained folder)
    workdir: str  # absolute: the training folder, or the pretrained folder


@contextlib.contextmanager
def readable_checkpoint(workdir: str):
    """Re-raises any failure to read `workdir`'s checkpoint (missing or truncated items, bad
    checksums, TensorStore errors) as a one-line ValueError naming its checkpoints folder;
    FileNotFoundError (no checkpoint, no such step) passes through unchanged."""
    try:
        yield
    except FileNotFoundError:
        raise
    except Exception as e:
        from compose_jax.checkpoint import checkpoint_dir
        from compose_jax.evaluators.scoring import one_line

        raise ValueError(
            f"cannot read the checkpoint in {checkpoint_dir(workdir)}: "
            f"{type(e).__name__}: {one_line(e, 400)}"
        ) from e


def read_run_config(workdir: str, step: int | None = None):
    """The run ConfigDict stored with a checkpoint (today's layout), without loading the network.

    Raises:
      FileNotFoundError: no checkpoints folder / no such step.
      ValueError: the checkpoint cannot be read (one line naming its folder).
    """
    import ml_collections

    from compose_jax.checkpoint import Checkpointer, checkpoint_dir
    from compose_jax.train import upgrade_config_dict

    directory = checkpoint_dir(workdir)
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"no checkpoints folder in {workdir!r} (train first: bin/train)")
    with readable_checkpoint(workdir):
        with Checkpointer(directory, save_every=1) as ckpt:
            return ml_collections.ConfigDict(upgrade_config_dict(ckpt.read_config(step)))


def open_run(workdir: str, step: int | None = None, *, dinov2_weights: str | None = None) -> Run:
    """The network of `workdir` at `step` (default: the newest checkpoint that reads and
    verifies; a newer corrupt one is skipped with a warning), its config and the step restored.
    `dinov2_weights`: where an RGB-D run's DINOv2 file is now, if it has moved.

    Raises:
      FileNotFoundError: no checkpoint (or not that step).
      ValueError: the checkpoint cannot be read (one line naming its folder).
    """
    from compose_jax.train import restore_run

    with readable_checkpoint(workdir):
        model, config, restored = restore_run(workdir, step, dinov2_weights=dinov2_weights)
    return Run(model, config, restored, os.path.abspath(workdir))


def open_pretrained(folder: str, *, dinov2_weights: str | None = None) -> Run:
    """The network of an export folder (bin/export) as a `Run`: its config has the sections
    model, data, loss (defaults) and seed; `step` is the step it was exported from.

    Raises:
      FileNotFoundError / ValueError: see `pretrained.load_pretrained`.
    """
    from compose_jax.inference.pretrained import load_pretrained

    model, config, step = load_pretrained(folder, dinov2_weights=dinov2_weights)
    return Run(model, config, step, os.path.abspath(folder))


def _one_source(workdir: str | None, model_dir: str | None, step: int | None) -> None:
    if bool(workdir) == bool(model_dir):
        raise ValueError(
            f"give exactly one of a training folder (--workdir) or an exported model (--model), "
            f"got workdir={workdir!r} and model={model_dir!r}"
        )
    if model_dir and step is not None:
        raise ValueError(f"a checkpoint step ({step}) applies to --workdir, not to --model")


def open_model(workdir: str | None = None, *, model_dir: str | None = None,
               step: int | None = None, dinov2_weights: str | None = None) -> Run:  # fmt: skip
    """`open_run(workdir, step)` or `open_pretrained(model_dir)`: exactly one of the two
    (`step` applies to a workdir only)."""
    _one_source(workdir, model_dir, step)
    if model_dir:
        return open_pretrained(model_dir, dinov2_weights=dinov2_weights)
    return open_run(workdir, step, dinov2_weights=dinov2_weights)


def read_model_config(workdir: str | None = None, *, model_dir: str | None = None,
                      step: int | None = None):  # fmt: skip
    """The run ConfigDict of a training folder (`read_run_config`) or of an export folder
    (its config.json), without loading the network."""
    _one_source(workdir, model_dir, step)
    if model_dir:
        from compose_jax.inference.pretrained import pretrained_run_config, read_pretrained_config

        return pretrained_run_config(read_pretrained_config(model_dir))
    return read_run_config(workdir, step)
