"""File-level helpers of `compose_jax.checkpoint`: a failed save turned into one error, Orbax's
background-thread tracebacks kept off the log, the stored config read without Orbax, and the
checksum comparison of a restored step.

A save that fails (a full disk, a file-size limit, a vanished mount) fails in Orbax's background
threads; each thread logs its traceback through absl at ERROR (about 1,000 lines for one failed
step) before `wait_until_finished` re-raises the error. `OrbaxErrorCapture` drops those records
(keeping their text for a debug log) while a `Checkpointer` is open, and `write_failure` turns the
error into one `CheckpointWriteError` naming the step, the folder and the free space, after
removing the step's temporary folder (`<step>.orbax-checkpoint-tmp`), so the directory holds only
complete steps and the next run resumes from the newest of them.
"""

from __future__ import annotations

import glob
import json
import logging
import os
import shutil
from typing import Any

from compose_jax._tree_digest import _json_digest, leaf_checksums

__all__ = [
    "CheckpointWriteError",
    "CorruptCheckpointError",
    "OrbaxErrorCapture",
    "quiet_closed_loop_errors",
    "stored_config",
    "verify_items",
    "write_failure",
]

log = logging.getLogger("compose_jax.checkpoint")


class CorruptCheckpointError(RuntimeError):
    """A committed checkpoint step cannot be read, or its contents fail their checksums."""


class CheckpointWriteError(OSError):
    """A checkpoint step could not be written (its partial folder has been removed)."""


def _one_line(err: BaseException, limit: int = 240) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _cause(err: BaseException) -> str:
    """The OS-level cause of a failed write: strerror, or the last clause of a TensorStore
    message (`... Failed to write N bytes to file 4: File too large [os_error_code='27']`)."""
    if isinstance(err, OSError) and err.strerror:
        return err.strerror
    text = _one_line(err, limit=10_000)
    return text if len(text) <= 160 else text.rsplit(": ", 1)[-1][:160]


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


class OrbaxErrorCapture(logging.Filter):
    """A filter on the absl logger that holds back Orbax's ERROR records (the tracebacks its save
    threads log before the error reaches `wait_until_finished`); `records` keeps their first
    lines. Installed by `Checkpointer.__init__`, removed by `close`."""

    def __init__(self):
        super().__init__()
        self.records: list[str] = []

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR and f"{os.sep}orbax{os.sep}" in record.pathname:
            if len(self.records) < 50:  # their first lines, for the debug log of the failure
                self.records.append(record.getMessage().splitlines()[0][:300])
            return False
        return True

    def install(self) -> OrbaxErrorCapture:
        logging.getLogger("absl").addFilter(self)
        return self

    def remove(self) -> None:
        logging.getLogger("absl").removeFilter(self)


def _closed_loop_error(exc_type, exc, tb) -> bool:
    """True for asyncio's `RuntimeError('Event loop is closed')` raised inside asyncio itself."""
    if exc_type is not RuntimeError or str(exc) != "Event loop is closed" or tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    return tb.tb_frame.f_code.co_filename.endswith(os.path.join("asyncio", "base_events.py"))


def quiet_closed_loop_errors() -> None:
    """Keep asyncio's "Event loop is closed" tracebacks of a failed save off stderr.

    After a save fails (a full disk), TensorStore's write callbacks of the failed step can still
    fire into the asyncio loop Orbax has already closed; each prints a 6-line
    `RuntimeError: Event loop is closed` traceback through the interpreter's hooks, not through
    logging (seen: 7 of them after the one-line error, timing-dependent). This wraps
    `sys.excepthook`, `sys.unraisablehook` and `threading.excepthook` (once per process) to drop
    exactly that error raised inside asyncio (`_closed_loop_error`); every other exception
    reaches the hook that was installed before.
    """
    import sys
    import threading

    if getattr(sys.excepthook, "_compose_jax_quiet", False):
        return
    prev_except, prev_unraisable, prev_thread = (
        sys.excepthook,
        sys.unraisablehook,
        threading.excepthook,
    )

    def excepthook(exc_type, exc, tb):
        if not _closed_loop_error(exc_type, exc, tb):
            prev_except(exc_type, exc, tb)

    def unraisablehook(u):
        if not _closed_loop_error(u.exc_type, u.exc_value, u.exc_traceback):
            prev_unraisable(u)

    def thread_excepthook(a):
        if not _closed_loop_error(a.exc_type, a.exc_value, a.exc_traceback):
            prev_thread(a)

    excepthook._compose_jax_quiet = True
    sys.excepthook, sys.unraisablehook, threading.excepthook = (
        excepthook,
        unraisablehook,
        thread_excepthook,
    )


def write_failure(
    directory: str, step: int | None, err: BaseException, latest: int | None
) -> CheckpointWriteError:
    """Remove the temporary folder(s) of the failed `step` and return the one-line error:
    the step, the folder, the cause, the free space there (`shutil.disk_usage`) and the newest
    complete step, which a rerun resumes from."""
    pattern = f"{step}.orbax-checkpoint-tmp*" if step is not None else "*.orbax-checkpoint-tmp*"
    for tmp in glob.glob(os.path.join(glob.escape(directory), pattern)):
        shutil.rmtree(tmp, ignore_errors=True)
    try:
        free = f"{_size(shutil.disk_usage(directory).free)} free there"
    except OSError as usage_err:
        free = f"free space unknown ({usage_err})"
    which = f"step {step}" if step is not None else "a step"
    resume = (
        f"the newest complete checkpoint is step {latest}; free some space and rerun the same "
        "command to resume from it"
        if latest is not None
        else "no complete checkpoint yet; free some space and rerun"
    )
    log.debug("checkpoint save failed", exc_info=err)
    return CheckpointWriteError(
        f"checkpoint {which} could not be written to {directory}: {_cause(err)} ({free}); "
        f"its partial folder was removed; {resume}"
    )


def stored_config(directory: str) -> tuple[int, dict] | None:
    """(step, config) of the newest committed step whose `config` item reads and matches its
    checksum, read straight from the files (no Orbax manager, no JAX backend: `check_run` runs
    before `jax.distributed.initialize`); None when no step has one. Writes nothing."""
    try:
        steps = sorted((int(n) for n in os.listdir(directory) if n.isdigit()), reverse=True)
    except OSError:
        return None
    for step in steps:
        folder = os.path.join(directory, str(step))
        try:
            with open(os.path.join(folder, "config", "metadata")) as f:
                config = json.load(f)
            with open(os.path.join(folder, "_CHECKPOINT_METADATA")) as f:
                custom = json.load(f).get("custom_metadata") or {}
        except (OSError, ValueError, AttributeError):
            continue
        want = (custom.get("integrity") or {}).get("config") if isinstance(custom, dict) else None
        if isinstance(config, dict) and want in (None, _json_digest(config)):
            return step, config
    return None


def verify_items(where: str, integrity: dict, state: Any, data: Any, config: Any) -> None:
    """Raise CorruptCheckpointError (prefixed by `where`) when a restored step's arrays or JSON
    items do not match the sha256 values saved with it."""
    if integrity.get("algorithm") != "sha256":
        raise CorruptCheckpointError(
            f"{where}: unknown checksum algorithm {integrity.get('algorithm')!r}"
        )
    saved = integrity.get("state") or []
    restored = leaf_checksums(state)
    if len(saved) != len(restored):
        raise CorruptCheckpointError(
            f"{where}: {len(restored)} array leaves restored, {len(saved)} were saved"
        )
    for (_, want), (path, got) in zip(saved, restored):
        if want is not None and got is not None and want != got:
            raise CorruptCheckpointError(
                f"{where}: array {path} does not match its checksum (corrupt data)"
            )
    for name, value in (("data", data), ("config", config)):
        if integrity.get(name) != _json_digest(value):
            raise CorruptCheckpointError(f"{where}: the {name} item fails its checksum")
