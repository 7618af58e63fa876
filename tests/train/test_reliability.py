"""Issue 23 (reliability, second round), the fast parts: the workdir lock, the network comparison
against the checkpoints' own config when config.json is missing or unreadable, a refused resume
that writes nothing, and the (split, step) key of the `first_step_s` row.

The subprocess parts (two bin/train on one workdir, a full disk during a save, the compilation
cache) are in test_reliability_proc.py."""

import json
import logging
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import jax.numpy as jnp
import pytest
from test_loop import rows, train

from compose_jax import train as ctrain
from compose_jax.checkpoint import Checkpointer, stored_config
from compose_jax.train.lock import LOCK_FILE, WorkdirLock, WorkdirLockedError, read_record

ROOT = pathlib.Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")
CONFIG = f"--config={ROOT / 'configs' / 'default.py'}:runlocal"


def runlocal(*overrides):
    from test_configs import parse

    return parse([CONFIG, *overrides])


def fake_run(workdir, config_dict, steps=(2, 4)):
    """A workdir whose checkpoints carry `config_dict` (a stand-in state: check_run reads only
    the config item), as a trained run's do."""
    with Checkpointer(os.path.join(workdir, "checkpoints"), save_every=1) as ckpt:
        for step in steps:
            ckpt.save(step, {"w": jnp.full((3,), float(step))}, data_state={}, config=config_dict)


def listing(folder):
    return sorted(str(p.relative_to(folder)) for p in pathlib.Path(folder).rglob("*"))


# --- item 1: the workdir lock -------------------------------------------------------------------


def test_second_lock_is_refused_naming_the_holder_and_release_removes_the_file(tmp_path):
    wd = tmp_path / "run"
    with WorkdirLock(wd, heartbeat_s=0) as held:
        record = read_record(held.path)
        assert record["pid"] == os.getpid() and record["host"] == socket.gethostname()
        with pytest.raises(WorkdirLockedError) as err:
            WorkdirLock(wd).acquire()  # another open file description: flock excludes it
        text = str(err.value)
        assert f"pid {os.getpid()}" in text and socket.gethostname() in text and "since" in text
    assert not (wd / LOCK_FILE).exists()
    WorkdirLock(wd, heartbeat_s=0).acquire().release()  # free again


def test_a_run_refused_after_the_lock_leaves_no_workdir_behind(tmp_path):
    fresh = tmp_path / "new"
    WorkdirLock(fresh / "deeper", heartbeat_s=0).acquire().release()  # its data did not open
    assert not fresh.exists()
    lock = WorkdirLock(fresh, heartbeat_s=0).acquire()
    (fresh / "metrics.jsonl").write_text("")  # a run that wrote something keeps its folder
    lock.release()
    assert listing(fresh) == ["metrics.jsonl"]


def test_heartbeat_is_refreshed_while_held(tmp_path):
    with WorkdirLock(tmp_path, heartbeat_s=0.05) as lock:
        first = read_record(lock.path)["heartbeat"]
        time.sleep(0.3)
        assert read_record(lock.path)["heartbeat"] > first


def _holder(workdir):
    """A process holding the lock of `workdir` until killed; returns (process, pid)."""
    code = (
        "import sys, time\n"
        "from compose_jax.train.lock import WorkdirLock\n"
        "WorkdirLock(sys.argv[1], heartbeat_s=0).acquire()\n"
        "print('held', flush=True)\n"
        "time.sleep(600)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(workdir)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_kill_9_of_the_holder_leaves_no_stale_lock(tmp_path, caplog):
    proc = _holder(tmp_path)
    try:
        with pytest.raises(WorkdirLockedError, match=f"pid {proc.pid}"):
            ctrain.WorkdirLock(tmp_path).acquire()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert read_record(str(tmp_path / LOCK_FILE))["pid"] == proc.pid  # its record stays ...
    with caplog.at_level(logging.INFO, logger="compose_jax.train"):
        lock = WorkdirLock(tmp_path, heartbeat_s=0).acquire()  # ... but the flock died with it
    assert read_record(lock.path)["pid"] == os.getpid() and "taking over" in caplog.text
    lock.release()


def test_record_of_another_machine_needs_break_lock_and_a_stale_heartbeat(tmp_path):
    """A shared filesystem whose flock does not reach across machines: the record refuses."""
    path = tmp_path / LOCK_FILE
    beat = time.time() - 30
    path.write_text(json.dumps({"host": "node-7", "pid": 4242, "since": beat, "heartbeat": beat}))
    with pytest.raises(WorkdirLockedError, match="host node-7, pid 4242.*--break_lock"):
        WorkdirLock(tmp_path, heartbeat_s=0).acquire()
    with pytest.raises(WorkdirLockedError, match="looks alive"):  # heartbeat 30 s < 60 s
        WorkdirLock(tmp_path, break_stale=True, heartbeat_s=0, stale_s=60).acquire()
    lock = WorkdirLock(tmp_path, break_stale=True, heartbeat_s=0, stale_s=10).acquire()
    assert read_record(lock.path)["host"] == socket.gethostname()
    lock.release()


def test_bin_train_on_a_held_workdir_exits_2_naming_the_holder_and_writes_nothing(tmp_path):
    wd = tmp_path / "run"
    proc = _holder(wd)
    try:
        before = listing(wd)
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        cmd = [sys.executable, str(ROOT / "bin" / "train"), CONFIG, f"--workdir={wd}"]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        assert out.returncode == 2, out.stderr[-2000:]
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1, out.stderr[-2000:]
        assert f"pid {proc.pid}" in lines[0] and socket.gethostname() in lines[0], lines[0]
        assert "since" in lines[0] and "in use by another trainer" in lines[0]
        assert listing(wd) == before == [LOCK_FILE]
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()


# --- items 3 and 6: config.json missing or unreadable -------------------------------------------


@pytest.fixture(scope="module")
def run32(tmp_path_factory):
    """A workdir of a feature_dim-32 network with config.json gone (issue 23, item 3)."""
    wd = str(tmp_path_factory.mktemp("run32"))
    fake_run(wd, json.loads(runlocal().to_json()))
    return wd


def test_missing_config_json_compares_with_the_checkpoint_and_names_the_field(run32):
    assert stored_config(os.path.join(run32, "checkpoints"))[0] == 4
    before = listing(run32)
    with pytest.raises(ctrain.ConfigError) as err:
        ctrain.check_run(runlocal("--config.model.feature_dim=48"), run32)
    assert "model.feature_dim: 32 in checkpoint step 4, 48 requested" in str(err.value)
    ctrain.check_run(runlocal(), run32)  # the run's own network still resumes
    assert listing(run32) == before  # the checks wrote nothing


def test_bin_train_refused_on_a_missing_config_json_writes_nothing(run32):
    before = listing(run32)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    cmd = [sys.executable, str(ROOT / "bin" / "train"), CONFIG, f"--workdir={run32}",
           "--config.model.feature_dim=48"]  # fmt: skip
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "model.feature_dim: 32 in checkpoint step 4" in lines[0], lines
    assert listing(run32) == before and not os.path.exists(os.path.join(run32, "config.json"))


def test_unreadable_config_json_resumes_from_the_checkpoints_config(run32, tmp_path, caplog):
    wd = tmp_path / "run"
    wd.mkdir()
    (wd / "config.json").write_text('{"model": {"feature_dim": 3')  # torn
    with pytest.raises(ctrain.ConfigError, match="no checkpoint .* holds a readable config"):
        ctrain.check_run(runlocal(), str(wd))
    os.symlink(os.path.join(run32, "checkpoints"), wd / "checkpoints")
    with caplog.at_level(logging.WARNING, logger="compose_jax.train"):
        ctrain.check_run(runlocal(), str(wd))  # the same network: resumes
    assert "checkpoints still hold the run's config" in caplog.text
    assert "checkpoint step 4" in caplog.text
    with pytest.raises(ctrain.ConfigError, match="feature_dim: 32 in checkpoint step 4, 64"):
        ctrain.check_run(runlocal("--config.model.feature_dim=64"), str(wd))


def test_a_refused_resume_writes_no_config_json(tmp_path):
    wd = str(tmp_path)
    train(wd)  # checkpoints 4, 8, 12 of the tiny model
    os.remove(os.path.join(wd, "config.json"))
    for step in ("4", "8", "12"):  # every step unreadable: the resume is refused
        for chunk in pathlib.Path(wd, "checkpoints", step, "state").rglob("manifest.ocdbt"):
            chunk.write_bytes(b"garbage")
    before = listing(wd)
    with pytest.raises(ctrain.CorruptCheckpointError, match="no restorable checkpoint"):
        train(wd)
    assert listing(wd) == before  # no config.json, no metrics row, nothing moved aside


def test_config_json_is_written_back_once_a_resume_restores(tmp_path):
    wd = str(tmp_path)
    train(wd)
    os.remove(os.path.join(wd, "config.json"))
    train(wd)  # nothing to do (step 12 of 12) but the record is restored
    assert json.load(open(os.path.join(wd, "config.json"))) == {"note": "tiny"}


# --- item 6: the first_step_s row has a key of its own ------------------------------------------


def test_first_step_row_never_shares_its_split_and_step_with_a_logging_row(tmp_path):
    wd = str(tmp_path)
    train(wd, stop_at=5, log_every=1)  # a start and a resume, each first step a logging step
    train(wd, log_every=1)
    keys = [(r["split"], r["step"]) for r in rows(wd)]
    assert len(keys) == len(set(keys)), sorted(k for k in keys if keys.count(k) > 1)
    startup = [r for r in rows(wd) if "first_step_s" in r]
    assert [(r["split"], r["step"]) for r in startup] == [("startup", 1), ("startup", 7)]
    train_steps = [r["step"] for r in rows(wd) if r["split"] == "train"]
    assert train_steps == list(range(1, 13))


_CLOSED_LOOP_CHILD = """
import asyncio, sys, threading
from compose_jax._checkpoint_io import quiet_closed_loop_errors
quiet_closed_loop_errors(); quiet_closed_loop_errors()  # once per process, however often called
loop = asyncio.new_event_loop(); loop.close()
def closed():  # what a failed save's late TensorStore callback does: asyncio raises inside itself
    loop.call_soon_threadsafe(print)
def other():  # the same text raised by other code is a real error and must still be printed
    raise RuntimeError("Event loop is closed")
for target in (closed, other):
    t = threading.Thread(target=target); t.start(); t.join()
try:
    closed()
except RuntimeError:
    sys.excepthook(*sys.exc_info())
print("done")
"""


def test_closed_event_loop_tracebacks_of_a_failed_save_stay_off_stderr():
    # a full-disk save printed seven of these 6-line tracebacks after its one-line error (CI,
    # timing-dependent); only asyncio's own "Event loop is closed" is dropped
    out = subprocess.run([sys.executable, "-c", _CLOSED_LOOP_CHILD], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0 and out.stdout.strip() == "done", out.stderr
    assert out.stderr.count("Traceback") == 1 and "in other" in out.stderr, out.stderr
    assert "base_events.py" not in out.stderr, out.stderr
