"""The restricted unpickler admits numpy arrays and plain containers only."""

import collections
import os
import pickle
import subprocess
import sys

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


# --- crafted numpy pickles (issue 12, item 1) ------------------------------------------------

_REFUSED = (UnsafePickleError, ValueError)


class _Reduce:
    """Pickles as ``func(*args)`` (+ BUILD ``state``): the crafted pickles below."""

    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


def _forced_dtype(fields=None, flags=0, spec="V8"):
    """A dtype pickled with a hand-written state: fields/flags of the attacker's choice."""
    if fields is None:
        fields = {"a": (np.dtype("O"), 0)}
    names = tuple(fields) or None
    return _Reduce(
        np.dtype, (spec, False, True), (3, "|", None, names, fields or None, 8, 1, flags)
    )


_CHILD = """
import sys
import numpy as np
from compose_jax.data.safe_pickle import UnsafePickleError, safe_load
try:
    out = safe_load(sys.argv[1])
except (UnsafePickleError, ValueError) as e:
    print("REFUSED", type(e).__name__, e)
    sys.exit(0)
x = out["x"]
print("LOADED", x.dtype, flush=True)
print(x["a"] if x.dtype.names else x.astype(object))  # dereferences the attacker's pointers
"""


@pytest.mark.parametrize(
    "payload",
    [
        # flags forced to "no Python objects" over an object field + an array from raw bytes
        _Reduce(np._core.numeric._frombuffer, (b"\x41" * 8, _forced_dtype(), (1,), "C")),
        # the same dtype through the protocol-2 path: _reconstruct + ndarray BUILD
        _Reduce(
            np._core.multiarray._reconstruct,
            (np.ndarray, (0,), b"b"),
            (1, (1,), _forced_dtype(), False, b"\x41" * 8),
        ),
        # an object dtype with its flags forced, then a scalar from raw bytes
        _Reduce(np._core.multiarray.scalar, (_forced_dtype(spec="O", fields={}), b"\x41" * 8)),
        # a float dtype that claims to hold objects (freeing it would decref garbage)
        _Reduce(np._core.numeric._frombuffer, (b"\x41" * 8, _forced_dtype({}, flags=63), (1,))),
    ],
    ids=["frombuffer-forced-flags", "reconstruct-forced-flags", "scalar-object", "flags-63"],
)
def test_crafted_dtype_pickle_is_refused_not_a_crash(tmp_path, payload):
    path = tmp_path / "crafted_label.pkl"
    path.write_bytes(pickle.dumps({"x": payload}, protocol=4))
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path)], capture_output=True, text=True, timeout=120
    )
    # on the old unpickler the child dies with SIGSEGV (rc -11) or loads the array
    assert proc.returncode == 0, (proc.returncode, proc.stdout, proc.stderr[-2000:])
    assert proc.stdout.startswith("REFUSED UnsafePickleError"), proc.stdout
    assert "crafted_label.pkl" in proc.stdout


_BIG = 1_500_000_000  # ~1.5 GB from a pickle of a few dozen bytes


@pytest.mark.parametrize(
    "payload",
    [
        _Reduce(bytearray, (_BIG,)),
        _Reduce(np.ndarray, ((_BIG,),)),
        _Reduce(np._core.multiarray._reconstruct, (np.ndarray, (_BIG,), b"b")),
        # a legal-looking 1.5 GB str dtype, then a scalar / an array of it from a few bytes
        _Reduce(np._core.multiarray.scalar, (np.dtype(f"U{_BIG // 4}"), b"ab")),
        _Reduce(np._core.numeric._frombuffer, (b"ab", np.dtype("u1"), (_BIG,), "C")),
        _Reduce(
            np._core.multiarray._reconstruct,
            (np.ndarray, (0,), b"b"),
            (1, (_BIG,), np.dtype("u1"), False, b""),  # shape that the data does not cover
        ),
    ],
    ids=[
        "bytearray-size",
        "ndarray-call",
        "reconstruct-shape",
        "huge-scalar",
        "huge-view",
        "short-data",
    ],
)
def test_tiny_pickle_cannot_allocate_gigabytes(payload):
    data = pickle.dumps(payload, protocol=4)
    assert len(data) < 200
    with pytest.raises(_REFUSED) as info:
        safe_loads(data, source="tiny.pkl")
    assert "tiny.pkl" in str(info.value)


def test_allocation_budget_is_proportional_and_overridable(tmp_path):
    arr = np.zeros(1 << 20, np.float32)  # 4 MiB of data in a ~4 MiB file: within the default
    path = tmp_path / "big.pkl"
    path.write_bytes(pickle.dumps({"a": arr}, protocol=4))
    np.testing.assert_array_equal(safe_load(path)["a"], arr)
    with pytest.raises(UnsafePickleError, match=r"big.pkl.*budget of 1000000 bytes"):
        safe_load(path, max_bytes=1_000_000)
    # many small containers are charged too: a few bytes of pickle per empty set
    sets = b"\x80\x04(" + b"\x8f" * 200_000 + b"l."  # MARK, EMPTY_SET x N, LIST
    assert len(safe_loads(sets)) == 200_000
    with pytest.raises(UnsafePickleError, match="budget"):
        safe_loads(sets, max_bytes=10 * len(sets))


@pytest.mark.parametrize(
    "payload",
    [
        _Reduce(np.dtype, ("O", False, True)),
        _Reduce(np.dtype, ("f8,i4", False, True)),
        _Reduce(np.dtype, ("V8", False, True)),
        _Reduce(np.dtype, ("f8", False, True), (3, "<", None, None, None, -1, -1, 1)),
        _Reduce(np.dtype, ("f8", False, True), (3, "<", None, ("a",), {}, -1, -1, 0)),
        _Reduce(np._core.multiarray.scalar, (np.dtype("f8"), b"\x00" * 3)),
        _Reduce(np._core.numeric._frombuffer, (b"\x00" * 12, np.dtype("f8"), (2,), "C")),
        _Reduce(
            np._core.multiarray._reconstruct, (np.ndarray, (0,), b"b"), (1, (2,), "f8", 0, b"")
        ),
        _Reduce(list, ("abc",)),
        _Reduce(dict, (), {"x": 1}),  # BUILD on a dict
    ],
)
def test_malformed_numpy_reconstructions_are_refused(payload):
    with pytest.raises(UnsafePickleError, match="m.pkl"):
        safe_loads(pickle.dumps(payload, protocol=4), source="m.pkl")


def _same(a, b):
    assert type(a) is type(b), (a, b)
    if isinstance(a, np.ndarray):
        assert (
            a.dtype == b.dtype
            and a.shape == b.shape
            and a.flags.f_contiguous == b.flags.f_contiguous
        )
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
    elif isinstance(a, float) and a != a:
        assert b != b
    else:
        assert a == b


def _legit():
    rng = np.random.default_rng(0)
    arrays = {
        str(dt): rng.normal(size=(3, 4)).astype(dt)
        for dt in ("f2", "f4", "f8", ">f8", "i1", "i2", "i4", "i8", ">i4", "u1", "u2", "u4", "u8")
    }
    arrays |= {
        "bool": rng.normal(size=(5, 2)) > 0,
        "c8": (rng.normal(size=3) + 1j).astype(np.complex64),
        "c16": rng.normal(size=3) * 1j,
        "U": np.array(["bottle", "mug", "laptop"]),
        "S": np.array([b"a", b"bc"]),
        "fortran": np.asfortranarray(rng.normal(size=(4, 3))),
        "strided": np.arange(24.0).reshape(4, 6)[:, ::2],
        "empty": np.zeros((0, 3), np.float32),
        "0d": np.array(2.5),
        "masks": rng.normal(size=(12, 16, 3)) > 0.5,
    }
    shared = np.arange(4)
    return {
        # a NOCS-style label and a SPD/DPDN/AG-Pose-style result
        "class_ids": np.array([1, 6, 3], np.int32),
        "rotations": rng.normal(size=(3, 3, 3)),
        "model_list": ["bottle_red_stanford_norm", "mug2_scene3_norm", "can_arizona_tea_norm"],
        "image_path": "data/real/test/scene_1/0000",
        "pred_scores": np.float32([0.9, 0.5, 0.1]),
        "scalars": [np.float32(1.5), np.float64(-2.0), np.int64(7), np.bool_(True), np.str_("ab")],
        "numbers": [1, -(2**70), 3.5, float("nan"), 1 + 2j, True, None, b"raw", bytearray(b"ba")],
        "containers": ({1, 2}, frozenset({"a"}), collections.OrderedDict(b=1, a=2), slice(1, 9, 2)),
        "types": [np.float32, np.int64, np.dtype("f4"), np.dtype(">i2"), np.dtype("U3")],
        "shared": [shared, shared],
        "arrays": arrays,
        "list_of_results": [{"gt_RTs": np.eye(4)[None]}, {"gt_RTs": np.zeros((0, 4, 4))}],
    }


@pytest.mark.parametrize("protocol", [0, 1, 2, 3, 4, 5])
def test_legitimate_pickles_load_identically(protocol):
    data = pickle.dumps(_legit(), protocol=protocol)
    got, want = safe_loads(data), pickle.loads(data)
    _same(got, want)
    assert got["shared"][0] is got["shared"][1]  # shared references stay shared
    assert got["arrays"]["f4"].flags.writeable
    got["arrays"]["f4"][0, 0] = 1.0
    looped = []
    looped.append(looped)
    out = safe_loads(pickle.dumps(looped, protocol=protocol))
    assert out[0] is out


def test_python2_style_numpy_pickle():
    # what a Python 2 numpy pickle reads as with encoding="latin1": str typecode, str data
    data = (
        b"cnumpy.core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(I0\ntS'b'\ntR"
        b"(I1\n(I2\ntcnumpy\ndtype\n(S'f4'\nI0\nI1\ntR(I3\nS'<'\nNNNI-1\nI-1\nI0\ntb"
        b"I00\nS'\\x00\\x00\\x80?\\x00\\x00\\x00@'\ntb."
    )
    out = safe_loads(data)
    np.testing.assert_array_equal(out, np.float32([1, 2]))
    assert out.dtype == np.float32
