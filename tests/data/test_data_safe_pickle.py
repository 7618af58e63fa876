"""The restricted unpickler admits numpy arrays and plain containers only."""

import os
import pickle

import numpy as np
import pytest

from compose_jax.data import UnsafePickleError, safe_load, safe_loads


class _Exploit:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


class _OpenExploit:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.mark.parametrize("exploit", [_Exploit, _OpenExploit])
def test_malicious_pickle_runs_nothing(tmp_path, exploit):
    target = tmp_path / "pwned"
    path = tmp_path / "evil_label.pkl"
    path.write_bytes(pickle.dumps({"class_ids": np.arange(3), "x": exploit(str(target))}))
    with pytest.raises(UnsafePickleError, match="evil_label.pkl.*refusing"):
        safe_load(path)
    assert not target.exists()
    # the same bytes really are dangerous with the plain unpickler
    pickle.loads(path.read_bytes())
    assert target.exists()


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_numpy_and_containers_round_trip(protocol):
    data = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": [np.int64(3), 1.5, "m"],
        "c": (np.eye(3), None, True),
        "d": {"e": np.array(["x", "yz"])},
        "f": {1, 2},
    }
    out = safe_loads(pickle.dumps(data, protocol=protocol))
    np.testing.assert_array_equal(out["a"], data["a"])
    assert out["a"].dtype == np.float32 and out["b"] == data["b"] and out["f"] == {1, 2}
    np.testing.assert_array_equal(out["d"]["e"], data["d"]["e"])


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.pkl"):
        safe_load(tmp_path / "nothere.pkl")
    bad = tmp_path / "cut.pkl"
    bad.write_bytes(pickle.dumps({"a": np.arange(100)})[:40])
    with pytest.raises(ValueError, match="cut.pkl"):
        safe_load(bad)
