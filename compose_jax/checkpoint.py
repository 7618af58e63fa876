"""Orbax checkpoints for training: the train state, the data iterator's position and the config.

One checkpoint per saved step, in `<workdir>/checkpoints/<step>/`, holding three items:

- `state`: the array pytree of the train state (parameters, BatchNorm statistics, optimiser state,
  step and skip counters), written with `StandardSave` and restored onto the shardings of an
  abstract target, so container types (`nnx.State`, optax NamedTuples) come back intact
  (../shared/docs/jax_stack.md §4);
- `data`: the training iterator's `get_state()` dict (JSON), so a resumed run sees exactly the
  batches it would have seen;
- `config`: the run's config as a JSON dict, so `load_model` can rebuild the network from the
  checkpoint directory alone.

Orbax writes every step into a temporary directory and renames it only once all items are on
disk (`commit_success.txt`), so a process killed at any moment (even `kill -9` in the middle of an
asynchronous save) leaves only complete checkpoints behind; `latest_step` never reports a
half-written one. Saves are asynchronous: `save` returns once the device-to-host copy is done.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import orbax.checkpoint as ocp

__all__ = ["Checkpointer", "abstract_like"]

_ITEMS = ("state", "data", "config")


def abstract_like(tree: Any) -> Any:
    """The restore target for `tree`: ShapeDtypeStructs carrying each leaf's sharding.

    Args:
      tree: a pytree of jax.Arrays (any shapes and dtypes), e.g. a freshly initialised state.

    Returns:
      The same pytree with every array replaced by `jax.ShapeDtypeStruct(shape, dtype, sharding)`.
    """

    def one(x):
        if isinstance(x, jax.Array):
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
        return x

    return jax.tree.map(one, tree)


class Checkpointer:
    """Save every `save_every` steps, keep the last `keep`, restore the latest; async by default.

    Args:
      directory: folder for the step directories (made absolute; created if missing).
      save_every: keep-interval in steps; `save(step, ...)` is a no-op unless `step` is a multiple
        of it or `force=True`.
      keep: how many of the newest checkpoints stay on disk (older ones are deleted).
      asynchronous: write in a background thread (the default, as Orbax recommends).
    """

    def __init__(
        self, directory: str, *, save_every: int, keep: int = 3, asynchronous: bool = True
    ):
        if save_every < 1:
            raise ValueError(f"save_every must be >= 1, got {save_every}")
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = os.path.abspath(os.fspath(directory))
        self.save_every = int(save_every)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            save_interval_steps=1,  # the interval is applied here, so `force` can bypass it
            enable_async_checkpointing=asynchronous,
            create=True,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=_ITEMS)

    def latest_step(self) -> int | None:
        """The newest fully committed step on disk, or None."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """Every committed step on disk, ascending."""
        return sorted(self._manager.all_steps())

    def save(
        self,
        step: int,
        state: Any,
        *,
        data_state: dict | None = None,
        config: dict | None = None,
        force: bool = False,
    ) -> bool:
        """Start saving `state` at `step`; returns whether a save was started.

        Args:
          step: the number of training steps the state has taken.
          state: pytree of jax.Arrays (the train state's arrays).
          data_state: JSON-serialisable position of the training data iterator.
          config: JSON-serialisable config dict stored beside the state.
          force: save even if `step` is not a multiple of `save_every` (end of run, signals).
        """
        step = int(step)
        if not force and step % self.save_every:
            return False
        if step in self._manager.all_steps():
            return False  # e.g. the final save landing on a periodic one
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(data_state or {}),
            config=ocp.args.JsonSave(config or {}),
        )
        return bool(self._manager.save(step, args=args, force=True))

    def restore(self, target: Any, step: int | None = None) -> tuple[Any, dict, dict]:
        """Restore (state, data_state, config) at `step` (default: the latest).

        Args:
          target: the state pytree to restore into: live arrays or ShapeDtypeStructs; the result
            has its structure, dtypes and shardings.
          step: which committed step; None for the latest.

        Raises:
          FileNotFoundError: there is no committed checkpoint (or not that step) in `directory`.
        """
        step = self.latest_step() if step is None else int(step)
        if step is None or step not in self._manager.all_steps():
            raise FileNotFoundError(
                f"no checkpoint{'' if step is None else f' for step {step}'} in {self.directory}"
                f" (committed steps: {self.all_steps()})"
            )
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_like(target)),
            data=ocp.args.JsonRestore(),
            config=ocp.args.JsonRestore(),
        )
        out = self._manager.restore(step, args=args)
        return out["state"], dict(out["data"] or {}), dict(out["config"] or {})

    def read_config(self, step: int | None = None) -> dict:
        """The config dict stored with `step` (default: the latest) without touching the state."""
        step = self.latest_step() if step is None else int(step)
        if step is None or step not in self._manager.all_steps():
            raise FileNotFoundError(f"no checkpoint for step {step} in {self.directory}")
        out = self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        return dict(out["config"] or {})

    def wait(self) -> None:
        """Block until the background save (if any) is committed."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        """Wait for pending saves and release the manager's resources."""
        self._manager.wait_until_finished()
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
