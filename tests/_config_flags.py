"""The run config a command line gives, for tests in any folder (tests/ is on sys.path through
tests/conftest.py, as pytest's default import mode puts a rootless conftest's folder there)."""

from absl import flags
from ml_collections import config_flags


def parse_config(argv):
    """The ConfigDict of ``--config=FILE.py[:variants]`` plus ``--config.key=value`` overrides,
    as ``bin/train`` parses them, through a fresh FlagValues (tests never share flag state)."""
    fv = flags.FlagValues()
    argv = ["prog", *argv]  # the override flags are found in sys_argv (sys.argv by default)
    config_flags.DEFINE_config_file("config", None, "config", flag_values=fv, sys_argv=argv)
    fv(argv)
    return fv.config
