"""The command-line modules define their absl flags when their command runs, not on import."""

import subprocess
import sys

_CODE = """
from absl import flags
import compose_jax.cli.evaluate as evaluate
import compose_jax.cli.overfit as overfit
import compose_jax.cli.predict as predict
import compose_jax.cli.train as train
assert "workdir" not in flags.FLAGS and "config" not in flags.FLAGS
train._define_flags()
train._define_flags()  # a second call is a no-op, not a DuplicateFlagError
assert {"config", "workdir", "num_processes"} <= set(flags.FLAGS)
assert "num_frames" not in flags.FLAGS  # evaluate's flags stay undefined
print("ok")
"""


def test_cli_modules_import_together():
    # a fresh interpreter: the flags land on absl's process-wide FLAGS
    out = subprocess.run([sys.executable, "-c", _CODE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "ok"
