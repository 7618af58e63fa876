"""One trainer per workdir: `WorkdirLock`, an OS file lock plus a record of its holder.

`<workdir>/train.lock` is locked with `fcntl.flock` for as long as the trainer runs. The kernel
drops the lock with the process, so a `kill -9`, an OOM kill or a crash leaves no stale lock: the
next trainer simply takes it. The file also holds a JSON record of the holder (host, pid, start
time, heartbeat), rewritten in place every `heartbeat_s` seconds by a daemon thread, so that a
refused trainer can name who holds the workdir.

Shared filesystems: on NFS v4 `flock` is forwarded to the server and holds across machines; on
others (NFS mounted with `nolock`/`local_lock=all`, some FUSE and parallel filesystems) it only
excludes processes of one machine. The record covers that case: a trainer that gets the flock but
finds the record of a live-looking holder on another host refuses as well. Such a record stays
behind when the machine that wrote it crashed; `break_stale=True` (`bin/train --break_lock`)
takes it over once its heartbeat is older than `stale_s` (default 10 minutes, env
`COMPOSE_JAX_LOCK_STALE_S`). A record of this host whose pid is gone is taken over without asking
(the flock already proved its holder dead).

Readers (`bin/evaluate`, `bin/predict`, `restore_run`) take no lock: they read committed
checkpoint steps only, which Orbax renames into place atomically.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
import threading
import time

__all__ = ["LOCK_FILE", "WorkdirLock", "WorkdirLockedError"]

LOCK_FILE = "train.lock"
_RECORD_BYTES = 512  # the record is rewritten in place at a fixed size: never torn, never shorter

log = logging.getLogger("compose_jax.train")


class WorkdirLockedError(RuntimeError):
    """Another trainer holds the workdir (its host, pid and start time are in the message)."""


def _stale_s() -> float:
    return float(os.environ.get("COMPOSE_JAX_LOCK_STALE_S", 600))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _when(t) -> str:
    try:
        return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(float(t)))
    except (TypeError, ValueError, OverflowError):
        return "an unknown time"


def describe(record: dict | None) -> str:
    """'host H, pid P, since T (heartbeat Ns ago)' of a lock record."""
    if not record:
        return "a trainer that left no record"
    text = (
        f"host {record.get('host')!s}, pid {record.get('pid')}, since {_when(record.get('since'))}"
    )
    beat = record.get("heartbeat")
    if isinstance(beat, (int, float)):
        text += f" (heartbeat {max(0.0, time.time() - beat):.0f} s ago)"
    return text


def read_record(path: str) -> dict | None:
    """The holder record of a lock file, or None (no file, empty, unreadable)."""
    try:
        with open(path, "rb") as f:
            data = f.read(_RECORD_BYTES * 2).strip()
        record = json.loads(data) if data else None
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


class WorkdirLock:
    """Exclusive lock of a workdir for one trainer (see the module docstring).

    `acquire()` creates the workdir if needed and raises WorkdirLockedError naming the holder
    when another trainer has it; `release()` removes the lock file (and the workdir again when
    the lock created it and nothing else was written). Use it as a context manager.

    Args:
      workdir: the run folder.
      break_stale: take over a record left by another host once its heartbeat is older than
        `stale_s` (for filesystems whose flock does not reach across machines).
      heartbeat_s: how often the record's heartbeat is refreshed (0: never after the first).
      stale_s: heartbeat age after which `break_stale` may take a record over (default
        `COMPOSE_JAX_LOCK_STALE_S`, 600 s).
    """

    def __init__(
        self,
        workdir: str,
        *,
        break_stale: bool = False,
        heartbeat_s: float = 30.0,
        stale_s: float | None = None,
    ):
        self.workdir = os.path.abspath(os.fspath(workdir))
        self.path = os.path.join(self.workdir, LOCK_FILE)
        self.break_stale = bool(break_stale)
        self.heartbeat_s = float(heartbeat_s)
        self.stale_s = _stale_s() if stale_s is None else float(stale_s)
        self._fd: int | None = None
        self._created: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.record: dict = {}

    def acquire(self) -> WorkdirLock:
        """Take the lock, or raise WorkdirLockedError naming the holder."""
        if self._fd is not None:
            return self
        self._created = []  # the folders this lock creates, the workdir first
        folder = self.workdir
        while not os.path.isdir(folder) and folder != os.path.dirname(folder):
            self._created.append(folder)
            folder = os.path.dirname(folder)
        os.makedirs(self.workdir, exist_ok=True)
        try:
            self._fd = self._open_locked()
            self._check_record(read_record(self.path))
        except BaseException:
            self._close(remove=False)
            self._remove_created_workdir()
            raise
        now = time.time()
        self.record = {"host": socket.gethostname(), "pid": os.getpid(), "since": now}
        self.beat(now)
        if self.heartbeat_s > 0:
            self._thread = threading.Thread(target=self._beat_loop, name="lock-heartbeat")
            self._thread.daemon = True
            self._thread.start()
        return self

    def _open_locked(self) -> int:
        """An fd of the lock file holding its flock; retried when the file was replaced meanwhile
        (a releasing holder unlinks it: a lock on the unlinked inode would exclude nobody)."""
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                os.close(fd)
                if err.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise
                raise WorkdirLockedError(self._held_message(read_record(self.path))) from None
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                return fd
            os.close(fd)
        raise WorkdirLockedError(f"{self.path}: the lock file keeps being replaced")

    def _held_message(self, record: dict | None) -> str:
        return (
            f"workdir {self.workdir!r} is in use by another trainer: {describe(record)}; "
            f"wait for it to finish or stop it, or use another --workdir"
        )

    def _check_record(self, record: dict | None) -> None:
        """With the flock held: refuse a record that says another machine still runs here."""
        if not record or record.get("pid") is None:
            return
        host, pid = record.get("host"), record.get("pid")
        beat = record.get("heartbeat")
        age = time.time() - beat if isinstance(beat, (int, float)) else float("inf")
        if host == socket.gethostname():
            alive = isinstance(pid, int) and pid != os.getpid() and _pid_alive(pid)
            if alive and age < self.stale_s:
                raise WorkdirLockedError(
                    f"{self._held_message(record)} (the lock file was replaced while it ran?)"
                )
            log.info("taking over %s from %s, which ended without releasing it", self.path,
                     describe(record))  # fmt: skip
            return
        if self.break_stale and age >= self.stale_s:
            log.warning("breaking the lock %s of %s (heartbeat older than %.0f s)", self.path,
                        describe(record), self.stale_s)  # fmt: skip
            return
        hint = (
            f"its heartbeat is younger than {self.stale_s:.0f} s, so it looks alive: stop it first"
            if self.break_stale
            else "if that run is dead (its machine crashed), rerun with --break_lock: it takes "
            f"over once the heartbeat is older than {self.stale_s:.0f} s (COMPOSE_JAX_LOCK_STALE_S)"
        )
        raise WorkdirLockedError(
            f"workdir {self.workdir!r} is recorded as in use by a trainer on another machine: "
            f"{describe(record)}; this filesystem's flock may not reach across machines; {hint}"
        )

    def beat(self, now: float | None = None) -> None:
        """Rewrite the record with a fresh heartbeat (in place, fixed size)."""
        if self._fd is None:
            return
        self.record["heartbeat"] = time.time() if now is None else now
        data = json.dumps(self.record).encode().ljust(_RECORD_BYTES)
        try:
            os.pwrite(self._fd, data, 0)
        except OSError as err:  # a full disk must not stop training; the flock still holds
            log.warning("could not refresh the heartbeat of %s: %s", self.path, err)

    def _beat_loop(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            self.beat()

    def release(self) -> None:
        """Drop the lock and remove its file (and a workdir the lock created that stayed empty)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._close(remove=True)
        self._remove_created_workdir()

    def _close(self, *, remove: bool) -> None:
        if self._fd is None:
            return
        if remove:
            try:
                os.unlink(self.path)  # while still locked: a waiting opener re-checks the inode
            except FileNotFoundError:
                pass
        os.close(self._fd)
        self._fd = None

    def _remove_created_workdir(self) -> None:
        for folder in self._created:  # only while empty: a refused run leaves nothing behind
            try:
                os.rmdir(folder)
            except OSError:
                break
        self._created = []

    def __enter__(self) -> WorkdirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
