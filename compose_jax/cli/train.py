"""Train ComPose: bin/train --config configs/default.py --workdir runs/demo [--config.a.b=value].

Re-running the same command resumes from the newest checkpoint in the workdir. SIGTERM / Ctrl-C
save a checkpoint and exit cleanly. One trainer per workdir: a second one exits with status 2
naming the holder (host, pid, start); --break_lock takes over a lock record left by a crashed
machine on a shared filesystem once its heartbeat is stale (docs/reliability.md). Several hosts: run the same command on each with
--coordinator_address=HOST0:PORT --num_processes=N --process_id=I (or in a SLURM / MPI job).
"""

import errno
import functools
import logging
import os
import re
import shutil
import sys

from absl import app, flags
from ml_collections import config_flags

from compose_jax.cli import prepare_process


@functools.cache
def _define_flags() -> None:
    """This command's flags, defined on first call (see `compose_jax.cli`)."""
    global _CONFIG, _WORKDIR, _COORD, _NPROC, _PID, _BREAK_LOCK
    _CONFIG = config_flags.DEFINE_config_file("config", None, "Config file (file.py[:variant]).")
    _WORKDIR = flags.DEFINE_string("workdir", None, "Folder for checkpoints, metrics and plots.")
    _COORD = flags.DEFINE_string("coordinator_address", "", "Multi-host: HOST:PORT of process 0.")
    _NPROC = flags.DEFINE_integer("num_processes", 0, "Multi-host: number of processes.")
    _PID = flags.DEFINE_integer("process_id", -1, "Multi-host: index of this process.")
    _BREAK_LOCK = flags.DEFINE_bool(
        "break_lock",
        False,
        "Take over the workdir lock record of a trainer on another machine whose heartbeat is "
        "older than COMPOSE_JAX_LOCK_STALE_S (600 s): for shared filesystems without a "
        "cross-machine flock, after that machine crashed.",
    )
    flags.mark_flags_as_required(["config", "workdir"])


def _fail(message: str) -> None:
    """A usage error: one line on stderr, exit status 2 (before anything is written)."""
    head, name = os.path.split(sys.argv[0])
    prog = f"bin/{name}" if os.path.basename(head) == "bin" else (name or "compose-train")
    print(f"{prog}: error: {' '.join(str(message).split())}", file=sys.stderr)
    sys.exit(2)


def _config_path(argv) -> str | None:
    for i, arg in enumerate(argv):
        if arg.startswith("--config="):
            return arg.split("=", 1)[1]
        if arg == "--config" and i + 1 < len(argv):
            return argv[i + 1]
    return None


def _parse_flags(argv):
    """absl's flag parsing, with every failure (a bad flag, a missing or broken config file, an
    unknown --config. key) turned into one line naming the flag, key or path."""
    path = _config_path(argv[1:])
    if path is not None and not os.path.isfile(path.split(":", 1)[0]):
        _fail(f"--config: no such config file: {path.split(':', 1)[0]!r}")
    try:
        rest = flags.FLAGS(argv)
        _CONFIG.value  # noqa: B018  (loads the file and applies the overrides now)
    except flags.Error as err:
        text = str(err)
        if "Traceback (most recent call last)" in text:  # keep the head and the exception line
            last = [ln for ln in text.splitlines() if ln.strip()][-1].strip()
            text = f"{text.split('Traceback')[0].strip()} {last}"
        _fail(text)
    except Exception as err:  # noqa: BLE001  (ml_collections raises many kinds)
        name = str(err).strip("\"' ")
        for arg in argv[1:]:
            m = re.match(r"--config\.([\w.]+)", arg)
            if m and name in m.group(1).split("."):
                _fail(f"unknown config key config.{m.group(1)} (in {arg!r})")
        _fail(f"cannot load --config {path!r}: {type(err).__name__}: {err}")
    return rest


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("compose_jax").setLevel(logging.INFO)  # Orbax's INFO chatter stays off
    logging.getLogger("absl").setLevel(logging.WARNING)
    from compose_jax import train

    prepare_process()

    try:  # everything that needs no device, before the backend starts or a file is written
        train.check_run(_CONFIG.value, _WORKDIR.value)
    except train.ConfigError as err:
        _fail(str(err))
    train.initialize_distributed(_COORD.value, _NPROC.value, _PID.value)
    try:
        train.train_and_evaluate(_CONFIG.value, _WORKDIR.value, break_lock=_BREAK_LOCK.value)
    except (train.ConfigError, train.WorkdirLockedError) as err:
        _fail(str(err))
    except (
        train.NonFiniteLossError,
        train.CorruptCheckpointError,
        train.CheckpointWriteError,
    ) as err:
        logging.error("%s", err)
        return 1
    except OSError as err:
        if err.errno not in _WRITE_ERRNOS:
            raise
        logging.error("%s", _write_error(err, _WORKDIR.value))  # metrics.jsonl, config.json, PNG
        return 1
    return 0


# a full disk or quota, a file-size limit, a read-only or forbidden folder
_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM)


def _write_error(err: OSError, workdir: str) -> str:
    """One line for a run file that could not be written: the path, the cause, the free space."""
    try:
        free = f"{shutil.disk_usage(workdir).free / 2**30:.2f} GiB free there"
    except OSError:
        free = "free space unknown"
    return (
        f"cannot write {err.filename or workdir}: {err.strerror} ({free}); the checkpoints on "
        "disk are complete: free some space and rerun the same command to resume"
    )


def run() -> None:
    """Entry point of `compose-train` (and `bin/train`)."""
    _define_flags()
    app.run(lambda argv: sys.exit(main(argv)), flags_parser=_parse_flags)


if __name__ == "__main__":
    run()
