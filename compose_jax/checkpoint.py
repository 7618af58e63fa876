"""Orbax checkpoints for training: the train state, the data iterator's position and the config.

One checkpoint per saved step, in `<workdir>/checkpoints/<step>/`, holding three items:

- `state`: the array pytree of the train state (parameters, BatchNorm statistics, optimiser state,
  step and skip counters), written with `StandardSave` and restored onto the shardings of an
  abstract target, so container types (`nnx.State`, optax NamedTuples) come back intact
  (docs/jax_idioms.md §4);
- `data`: the training iterator's `get_state()` dict (JSON), so a resumed run sees exactly the
  batches it would have seen;
- `config`: the run's config as a JSON dict, so `load_model` can rebuild the network from the
  checkpoint directory alone.

Orbax writes every step into a temporary directory and renames it only once all items are on
disk (`commit_success.txt`), so a process killed at any moment (even `kill -9` in the middle of an
asynchronous save) leaves only complete checkpoints behind; `latest_step` never reports a
half-written one. Saves are asynchronous: `save` returns once the device-to-host copy is done.

Integrity: `save` refuses a state with a NaN or inf leaf, and stores a SHA-256 of every array
leaf (and of the two JSON items) in the step's metadata (`_CHECKPOINT_METADATA`, custom
metadata); `restore` recomputes them and treats a mismatch like an unreadable step. Without an
explicit step, `restore` falls back to the newest step that reads and verifies, with a warning
naming each bad one. Checkpoints written before checksums existed restore unverified; once a
directory holds a checksummed step (`CHECKSUMS_SINCE` records the first), a later step without
checksums counts as corrupt.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import jax
import orbax.checkpoint as ocp

from compose_jax._checkpoint_io import (
    CheckpointWriteError,
    CorruptCheckpointError,
    OrbaxErrorCapture,
    _one_line,
    quiet_closed_loop_errors,
    stored_config,
    verify_items,
    write_failure,
)
from compose_jax._tree_digest import (
    _digest,
    _host_leaves,
    _json_digest,
    _nonfinite_leaf,
    abstract_like,
    leaf_checksums,
)

__all__ = [
    "CheckpointWriteError",
    "Checkpointer",
    "CorruptCheckpointError",
    "abstract_like",
    "checkpoint_dir",
    "leaf_checksums",
    "stored_config",
]

CHECKPOINTS = "checkpoints"  # a run's checkpoints live in <workdir>/checkpoints/<step>/


def checkpoint_dir(workdir: str) -> str:
    """The absolute checkpoints folder of a run's workdir."""
    return os.path.join(os.path.abspath(workdir), CHECKPOINTS)


log = logging.getLogger("compose_jax.checkpoint")


_MARKER = "CHECKSUMS_SINCE"  # first step saved with checksums (steps from it on must have them)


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
        # Handlers for every item (not just their names): reading a step's metadata then knows
        # how to read each item, instead of logging "Item ... could not be restored" per item.
        handlers = {
            "state": ocp.StandardCheckpointHandler(),
            "data": ocp.JsonCheckpointHandler(),
            "config": ocp.JsonCheckpointHandler(),
        }
        self._manager = ocp.CheckpointManager(
            self.directory, options=options, item_handlers=handlers
        )
        self.restored_step: int | None = None
        self._pending: int | None = None  # the step of the save in flight
        self._capture = OrbaxErrorCapture().install()
        quiet_closed_loop_errors()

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
        allow_nonfinite: bool = False,
    ) -> bool:
        """Start saving `state` at `step`; returns whether a save was started.

        A state with a NaN or inf in a floating leaf is not saved (a warning names the leaf)
        unless `allow_nonfinite`, so the newest checkpoint on disk is always a finite state.

        Args:
          step: the number of training steps the state has taken.
          state: pytree of jax.Arrays (the train state's arrays).
          data_state: JSON-serialisable position of the training data iterator.
          config: JSON-serialisable config dict stored beside the state.
          force: save even if `step` is not a multiple of `save_every` (end of run, signals).
          allow_nonfinite: save even a state with NaN or inf leaves.
        """
        step = int(step)
        if not force and step % self.save_every:
            return False
        if step in self._manager.all_steps():
            return False  # e.g. the final save landing on a periodic one
        leaves = _host_leaves(state)
        if not allow_nonfinite:
            bad = _nonfinite_leaf(leaves)
            if bad is not None:
                log.warning(
                    "not saving step %d in %s: leaf %s holds NaN or inf", step, self.directory, bad
                )
                return False
        data_state, config = data_state or {}, config or {}
        integrity = {
            "algorithm": "sha256",
            "state": [[path, None if a is None else _digest(a)] for path, a in leaves],
            "data": _json_digest(data_state),
            "config": _json_digest(config),
        }
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(data_state),
            config=ocp.args.JsonSave(config),
        )
        self.wait()  # the previous save's failure is reported with its own step
        try:
            started = bool(
                self._manager.save(
                    step, args=args, force=True, custom_metadata={"integrity": integrity}
                )
            )
        except Exception as err:  # noqa: BLE001  (OSError, TensorStore's ValueError, ...)
            raise self._failed(step, err) from None
        self._pending = step if started else None
        marker = os.path.join(self.directory, _MARKER)
        if started and jax.process_index() == 0 and not os.path.exists(marker):
            with open(marker, "w") as f:
                f.write(f"{step}\n")
        return started

    def restore(
        self, target: Any, step: int | None = None, *, set_aside_bad: bool = False
    ) -> tuple[Any, dict, dict]:
        """Restore (state, data_state, config) at `step`, verified against its checksums.

        Without `step`, the newest step that reads and verifies is used: each newer step that
        fails is named in a warning (and, with `set_aside_bad`, renamed to `<step>.corrupt` so
        that new saves can reuse its number). `restored_step` holds the step restored.

        Args:
          target: the state pytree to restore into: live arrays or ShapeDtypeStructs; the result
            has its structure, dtypes and shardings.
          step: which committed step; None for the newest restorable one.
          set_aside_bad: move unreadable steps out of the way (training does; readers do not).

        Raises:
          FileNotFoundError: there is no committed checkpoint (or not that step) in `directory`.
          CorruptCheckpointError: `step` (or, without it, every step) is unreadable or corrupt.
        """
        if step is not None:
            step = self._check_step(step)
            out = self._restore_verified(target, step)
            self.restored_step = step
            return out
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory} (no committed steps)")
        bad: list[tuple[int, str]] = []
        for candidate in reversed(steps):
            try:
                out = self._restore_verified(target, candidate)
            except CorruptCheckpointError as err:
                bad.append((candidate, str(err)))
                log.warning("%s; trying an older step", err)
                continue
            if bad:
                log.warning(
                    "restored step %d of %s instead of the newer unreadable step(s) %s",
                    candidate,
                    self.directory,
                    [b for b, _ in bad],
                )
                if set_aside_bad:
                    self.set_aside([b for b, _ in bad], "corrupt")
            self.restored_step = candidate
            return out
        raise CorruptCheckpointError(
            f"no restorable checkpoint in {self.directory}: "
            + "; ".join(reason for _, reason in bad)
        )

    def read_config(self, step: int | None = None) -> dict:
        """The config dict stored with `step` (default: the newest step whose config reads and
        verifies) without touching the state."""
        if step is not None:
            return self._read_config_verified(self._check_step(step))
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory} (no committed steps)")
        errors = []
        for candidate in reversed(steps):
            try:
                return self._read_config_verified(candidate)
            except CorruptCheckpointError as err:
                log.warning("%s; trying an older step", err)
                errors.append(str(err))
        raise CorruptCheckpointError(
            f"no readable config in {self.directory}: " + "; ".join(errors)
        )

    def set_aside(self, steps: list[int], why: str) -> list[str]:
        """Rename step folders to `<step>.<why>[.n]` (host 0), so they are no checkpoints any more
        and a new save may reuse the number; returns the new paths."""
        moved = []
        for step in steps:
            src = os.path.join(self.directory, str(int(step)))
            dst, n = f"{src}.{why}", 0
            while os.path.exists(dst):
                n += 1
                dst = f"{src}.{why}.{n}"
            if jax.process_index() == 0 and os.path.isdir(src):
                os.rename(src, dst)
                log.warning("moved checkpoint step %d aside to %s", step, dst)
            moved.append(dst)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(f"checkpoint_set_aside_{why}")
        self._manager.reload()
        return moved

    def _check_step(self, step: int) -> int:
        step = int(step)
        if step not in self._manager.all_steps():
            raise FileNotFoundError(
                f"no checkpoint for step {step} in {self.directory}"
                f" (committed steps: {self.all_steps()})"
            )
        return step

    def _integrity(self, step: int) -> dict | None:
        """The checksums saved with `step`, or None for a checkpoint written without them."""
        try:
            custom = self._manager.metadata(step).custom_metadata or {}
        except Exception as err:  # noqa: BLE001  (an unreadable metadata file: a corrupt step)
            raise CorruptCheckpointError(
                f"checkpoint step {step} in {self.directory}: unreadable metadata: {_one_line(err)}"
            ) from err
        integrity = custom.get("integrity") if isinstance(custom, dict) else None
        if integrity is None:
            since = self._checksums_since()
            if since is not None and step >= since:
                raise CorruptCheckpointError(
                    f"checkpoint step {step} in {self.directory} has no checksums although every "
                    f"step from {since} on was saved with them (metadata missing or damaged)"
                )
            log.debug("checkpoint step %d in %s has no checksums: unverified", step, self.directory)
        return integrity

    def _checksums_since(self) -> int | None:
        try:
            with open(os.path.join(self.directory, _MARKER)) as f:
                return int(f.read().strip())
        except (OSError, ValueError):
            return None

    def _restore_verified(self, target: Any, step: int) -> tuple[Any, dict, dict]:
        integrity = self._integrity(step)
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_like(target)),
            data=ocp.args.JsonRestore(),
            config=ocp.args.JsonRestore(),
        )
        where = f"checkpoint step {step} in {self.directory}"
        try:
            out = self._manager.restore(step, args=args)
        except Exception as err:  # noqa: BLE001  (TensorStore, JSON and missing-item errors alike)
            raise CorruptCheckpointError(f"{where} cannot be read: {_one_line(err)}") from err
        state, data, config = out["state"], out["data"], out["config"]
        if data is None or config is None:
            missing = [n for n, v in (("data", data), ("config", config)) if v is None]
            raise CorruptCheckpointError(f"{where} is missing its {missing} item(s)")
        if integrity is not None:
            verify_items(where, integrity, state, data, config)
        return state, dict(data), dict(config)

    def _read_config_verified(self, step: int) -> dict:
        integrity = self._integrity(step)
        where = f"checkpoint step {step} in {self.directory}"
        try:
            out = self._manager.restore(
                step, args=ocp.args.Composite(config=ocp.args.JsonRestore())
            )
        except Exception as err:  # noqa: BLE001
            raise CorruptCheckpointError(
                f"{where}: config cannot be read: {_one_line(err)}"
            ) from err
        config = out["config"]
        if config is None:
            raise CorruptCheckpointError(f"{where} is missing its config item")
        if integrity is not None and integrity.get("config") != _json_digest(config):
            raise CorruptCheckpointError(f"{where}: the config item fails its checksum")
        return dict(config)

    def wait(self) -> None:
        """Block until the background save (if any) is committed.

        Raises:
          CheckpointWriteError: that save failed (e.g. a full disk); its temporary folder has
            been removed and the message names the step, the folder and the free space.
        """
        try:
            self._manager.wait_until_finished()
        except Exception as err:  # noqa: BLE001
            raise self._failed(self._pending, err) from None
        self._pending = None

    def _failed(self, step: int | None, err: BaseException) -> CheckpointWriteError:
        self._pending = None
        for line in self._capture.records:
            log.debug("orbax: %s", line)
        self._capture.records.clear()
        try:
            self._manager.reload()
            latest = self._manager.latest_step()
        except Exception:  # noqa: BLE001
            latest = None
        return write_failure(self.directory, step, err, latest)

    def close(self) -> None:
        """Wait for pending saves and release the manager's resources."""
        try:
            self.wait()
        finally:
            self._manager.close()
            self._capture.remove()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
            return
        try:  # an error is on its way out already: do not hide it behind a second one
            self.close()
        except CheckpointWriteError as err:
            log.error("%s", err)
