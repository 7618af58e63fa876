"""Issue 23 (reliability, second round), the subprocess parts: two bin/train on one workdir,
bin/evaluate on a workdir it cannot write, a full disk during a checkpoint save, and a truncated
entry of the JAX compilation cache."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import pytest
from flax import nnx

from compose_jax import train
from compose_jax._compile_cache import drop_broken_cache_entries
from compose_jax.train.lock import LOCK_FILE, read_record

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parents[1]
pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")
# test_train_main's run (8 steps, one device): its compiled steps are in the persistent cache
ARGS = [
    f"--config={ROOT / 'configs' / 'default.py'}:runlocal",
    "--config.train.num_steps=8",
    "--config.num_devices=1",
    "--config.train.eval_every=0",
    "--config.train.checkpoint_every=2",
    "--config.train.log_every=1",
    "--config.train.progress=False",
]


def env():
    return dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        JAX_NUM_CPU_DEVICES=str(len(jax.devices())),
        JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
    )


def bin_train(workdir, *extra):
    return [sys.executable, str(ROOT / "bin" / "train"), *ARGS, *extra, f"--workdir={workdir}"]


@pytest.fixture(scope="module")
def two_trainers(tmp_path_factory):
    """bin/train started twice on one workdir (the second with another data seed) while the
    first runs: returns (workdir, first's pid, first's output, second's CompletedProcess)."""
    wd = tmp_path_factory.mktemp("two") / "run"
    first = subprocess.Popen(
        bin_train(wd), env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    deadline = time.time() + 300
    while time.time() < deadline and first.poll() is None:
        record = read_record(str(wd / LOCK_FILE))
        if record and record.get("pid") == first.pid:
            break
        time.sleep(0.2)
    second = subprocess.run(bin_train(wd, "--config.data.seed=7"), env=env(),
                            capture_output=True, text=True, timeout=300)  # fmt: skip
    out = first.communicate(timeout=600)[0]
    assert first.returncode == 0, out[-3000:]
    return wd, first.pid, out, second


@pytest.mark.slow
def test_two_trainers_one_trains_the_other_exits_2_naming_it(two_trainers):
    wd, pid, _, second = two_trainers
    assert second.returncode == 2, second.stderr[-3000:]
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1 and f"pid {pid}" in lines[0] and "since" in lines[0], lines
    rows = [json.loads(line) for line in open(wd / "metrics.jsonl")]
    keys = [(r["split"], r["step"]) for r in rows]
    assert len(keys) == len(set(keys))  # not interleaved: every row once
    assert [r["step"] for r in rows if r["split"] == "train"] == list(range(1, 9))
    assert json.load(open(wd / "config.json"))["data"]["seed"] == 0  # the first run's record
    assert sorted(os.listdir(wd / "checkpoints")) == ["6", "8", "CHECKSUMS_SINCE"]
    for step in (6, 8):  # complete and verified: no mixed step
        model, config = train.load_model(str(wd), step=step)
        assert config.data.seed == 0
    assert not (wd / LOCK_FILE).exists()
    nnx.split(model)  # a usable module


def test_bin_evaluate_on_a_workdir_it_cannot_write_is_one_line(two_trainers):
    """The tests run as root, where chmod does not stop writes: os.makedirs raises the
    PermissionError a read-only workdir gives a normal user, for paths inside the workdir."""
    wd = two_trainers[0]
    before = sorted(os.listdir(wd))
    code = (
        "import errno, os, sys\n"
        "real, workdir = os.makedirs, sys.argv[1]\n"
        "def makedirs(path, *a, **k):\n"
        "    if os.path.abspath(path).startswith(workdir):\n"
        "        raise PermissionError(errno.EACCES, 'Permission denied', path)\n"
        "    return real(path, *a, **k)\n"
        "os.makedirs = makedirs\n"
        "sys.argv = ['bin/evaluate', '--workdir=' + workdir, '--num_frames=1']\n"
        "from compose_jax.cli.evaluate import run\n"
        "run()\n"
    )
    out = subprocess.run([sys.executable, "-c", code, str(wd)], env=env(),
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert out.returncode == 2, out.stderr[-3000:]
    errors = [ln for ln in out.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert f"{wd}/eval_8" in errors[0] and "--out_dir" in errors[0], errors
    assert sorted(os.listdir(wd)) == before


def test_full_disk_during_a_save_is_one_line_and_the_rerun_resumes(tmp_path):
    cmd = [sys.executable, str(HERE / "_full_disk_run.py"), str(tmp_path)]
    cut = subprocess.run([*cmd, str(256 * 1024)], env=env(), capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert cut.returncode == 1, cut.stderr[-3000:]
    lines = cut.stderr.strip().splitlines()
    assert len(lines) == 1, cut.stderr[-3000:]  # no Orbax / asyncio tracebacks
    line = lines[0]
    assert "checkpoint step 4" in line and str(tmp_path / "checkpoints") in line, line
    assert "File too large" in line and "free there" in line and "step 2" in line, line
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["2", "CHECKSUMS_SINCE"]  # no tmp
    rerun = subprocess.run([*cmd, "0"], env=env(), capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "resumed from step 2" in rerun.stderr
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["2", "4", "6", "CHECKSUMS_SINCE"]


_COMPILE = (
    "import os, sys, jax, jax.numpy as jnp\n"
    "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0)\n"
    "jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)\n"
    "if sys.argv[1] == 'project':\n"
    "    from compose_jax.cli import use_compile_cache\n"
    "    use_compile_cache()\n"
    "else:\n"
    "    jax.config.update('jax_compilation_cache_dir', os.environ['JAX_COMPILATION_CACHE_DIR'])\n"
    "print(float(jax.jit(lambda x: jnp.sin(x) * 3 + jnp.cos(x))(jnp.float32(0.5))))\n"
)


def _compile(cache, how):
    e = dict(env(), JAX_COMPILATION_CACHE_DIR=str(cache), JAX_NUM_CPU_DEVICES="1")
    out = subprocess.run([sys.executable, "-c", _COMPILE, how], env=e, capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    return sorted(cache.glob("*-cache"))


def _decompresses(path):
    from jax._src import compilation_cache

    try:
        compilation_cache.decompress_executable(path.read_bytes())
    except Exception:  # noqa: BLE001
        return False
    return True


def test_truncated_compile_cache_entry_is_replaced_not_recompiled_forever(tmp_path):
    entries = _compile(tmp_path, "jax")
    sizes = {e: e.stat().st_size for e in entries}
    assert entries and all(_decompresses(e) for e in entries)
    old = time.time() - 60
    for entry, size in sizes.items():  # writes cut by a full disk
        entry.write_bytes(entry.read_bytes()[: size // 2])
        os.utime(entry, (old, old))
    # what JAX 0.10.2 does by itself: a short entry fails to read, the function is compiled
    # again, and the entry is not rewritten (put() skips an existing key): every run recompiles
    assert _compile(tmp_path, "jax") == entries
    assert all(e.stat().st_size == sizes[e] // 2 and not _decompresses(e) for e in entries)
    # the project's cache set-up removes them first, so this compilation writes them again
    assert _compile(tmp_path, "project") == entries
    assert all(e.stat().st_size == sizes[e] and _decompresses(e) for e in entries)
    assert drop_broken_cache_entries(str(tmp_path)) == []  # and good entries stay
    assert all(e.exists() for e in entries)


def test_cache_check_leaves_young_entries_and_missing_folders_alone(tmp_path):
    young = tmp_path / "abc-cache"
    young.write_bytes(b"\x00" * 10)  # being written by another process right now, perhaps
    assert drop_broken_cache_entries(str(tmp_path)) == [] and young.exists()
    old = time.time() - 60
    os.utime(young, (old, old))
    assert drop_broken_cache_entries(str(tmp_path)) == [str(young)] and not young.exists()
    assert drop_broken_cache_entries(str(tmp_path / "absent")) == []


@pytest.mark.slow
def test_after_kill_9_of_the_holder_bin_train_takes_the_workdir(two_trainers):
    """The flock dies with the process: the next bin/train takes the lock over from the dead
    holder's record (here on the finished run: it resumes at step 8 of 8 and adds no row)."""
    from test_reliability import _holder

    wd = two_trainers[0]
    rows = (wd / "metrics.jsonl").read_text()
    holder = _holder(wd)
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert read_record(str(wd / LOCK_FILE))["pid"] == holder.pid  # the dead holder's record
    rerun = subprocess.run(bin_train(wd), env=env(), capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert f"pid {holder.pid}" in rerun.stderr and "taking over" in rerun.stderr
    assert "resumed from step 8" in rerun.stderr
    assert not (wd / LOCK_FILE).exists() and (wd / "metrics.jsonl").read_text() == rows
