"""A restricted unpickler for dataset and result pickles (untrusted input).

What a pickle may build:

- plain containers and values: dict, list, tuple, set, frozenset, ``collections.OrderedDict``,
  str, bytes, bytearray, int, float, complex, bool, None, slice;
- numpy arrays and numpy scalars of a plain numeric, bool, str (``U``) or bytes (``S``) dtype.

How that is enforced: the pickle machine is the standard library's pure-Python one with the
opcodes that call or mutate objects replaced. ``find_class`` resolves only the names above (plus
the numpy scalar types and their ``numpy.dtypes`` classes as inert values), so ``os.system``,
``builtins.eval`` and the like raise ``UnsafePickleError`` before anything is called. REDUCE /
NEWOBJ never call the resolved object itself: each admitted callable has a reconstructor here that
checks its arguments first. Dtypes come only from a plain descriptor string (``'f4'``, ``'i8'``,
``'b1'``, ``'U7'``, ``'S3'``, …) whose pickled state must match what numpy computes for it (no
structured or object dtypes, no forced flags); arrays and scalars are rebuilt from bytes whose
length must equal ``prod(shape) * itemsize``; APPEND / SETITEM / ADDITEMS only reach list, dict
and set. Everything the pickle allocates (array and scalar data, strings, bytes, containers, memo
entries) is charged to a byte budget, by default ``DEFAULT_BUDGET_FLOOR + DEFAULT_BUDGET_FACTOR *
file size`` (override with ``max_bytes=``), and the first charge over it raises
``UnsafePickleError``. What a few pickle bytes could make large (array, scalar and bytearray
data) is charged before it is allocated; strings, bytes and containers, bounded by the file
size, just after. Numbers and shared references, at most a few times their size in the file, are
not counted; pickles with many small objects load a few times slower than with ``pickle.loads``.
"""

import collections
import io
import os
import pickle
import sys

import numpy as np

from compose_jax.data._pickle_rules import (
    _DTYPE_SPEC,
    _GROW_OPS,
    _MEMO_OPS,
    _OP,
    _SIZED_OPS,
    _U,
    UnsafePickleError,
    _exact_nbytes,
    _grow,
    _memo,
    _plain_dtype,
    _raw_bytes,
    _refuse,
    _shape,
    _sized,
)

DEFAULT_BUDGET_FLOOR = 64 << 20  # bytes any pickle may allocate, however small the file
DEFAULT_BUDGET_FACTOR = 64  # plus this many bytes per byte of the file


# --- the names a pickle may resolve ---------------------------------------------------------


class _Reconstructor:
    """What ``find_class`` returns for an admitted numpy / codecs function: an inert token.

    REDUCE dispatches on it to the checking reconstructor of the same name; the real numpy
    function is never called with pickle-supplied arguments.
    """

    def __init__(self, name):
        self.name = name

    def __repr__(self):
        return f"<safe_pickle reconstructor {self.name}>"

    def __reduce__(self):
        raise pickle.PicklingError(f"{self!r} cannot be pickled")


_RECONSTRUCT = _Reconstructor("_reconstruct")
_SCALAR = _Reconstructor("scalar")
_FROMBUFFER = _Reconstructor("_frombuffer")
_ENCODE = _Reconstructor("encode")

_NUMPY_SCALARS = (
    "float16 float32 float64 int8 int16 int32 int64 uint8 uint16 uint32 uint64 bool_ "
    "complex64 complex128 str_ bytes_"
).split()
_NUMPY_DTYPE_CLASSES = (
    "Float16DType Float32DType Float64DType Int8DType Int16DType Int32DType Int64DType "
    "UInt8DType UInt16DType UInt32DType UInt64DType BoolDType Complex64DType Complex128DType "
    "StrDType BytesDType"
).split()

_GLOBALS = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("builtins", "dict"): dict,
    ("builtins", "list"): list,
    ("builtins", "tuple"): tuple,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "bytes"): bytes,  # protocol <= 2: empty bytes are bytes()
    ("builtins", "bytearray"): bytearray,
    ("builtins", "complex"): complex,
    ("builtins", "slice"): slice,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _ENCODE,  # protocol-2 pickles of numpy arrays encode their bytes so
}
for _core in ("numpy.core", "numpy._core"):
    _GLOBALS[(f"{_core}.multiarray", "_reconstruct")] = _RECONSTRUCT
    _GLOBALS[(f"{_core}.multiarray", "scalar")] = _SCALAR
    _GLOBALS[(f"{_core}.numeric", "_frombuffer")] = _FROMBUFFER
for _name in _NUMPY_SCALARS:
    _GLOBALS[("numpy", _name)] = getattr(np, _name)
for _name in _NUMPY_DTYPE_CLASSES:
    if hasattr(np, "dtypes") and hasattr(np.dtypes, _name):
        _GLOBALS[("numpy.dtypes", _name)] = getattr(np.dtypes, _name)

# --- dtypes ---------------------------------------------------------------------------------


# the descriptor strings numpy writes for plain dtypes (byte order travels in the state)
class _RestrictedUnpickler(_U):
    dispatch = dict(_U.dispatch)

    def __init__(self, file, source, budget):
        super().__init__(file, encoding="latin1")
        self._source = source
        self._budget = budget
        self._used = 0

    def _charge(self, nbytes, what):
        self._used += int(nbytes)
        if self._used > self._budget:
            raise UnsafePickleError(
                f"{self._source}: {what}: the pickle would allocate more than its budget of "
                f"{self._budget} bytes (pass max_bytes= to safe_load to raise it)"
            )

    def find_class(self, module, name):
        if module == "__builtin__":  # protocol <= 2 (and Python 2) name of builtins
            module = "builtins"
        key = (module, name)
        if key in _GLOBALS:
            return _GLOBALS[key]
        raise UnsafePickleError(
            f"{self._source}: refusing to load global {module}.{name}; dataset and result pickles "
            "may only hold numpy arrays, numpy scalars and plain containers"
        )

    # REDUCE / NEWOBJ: never call what the pickle names, call the checking reconstructor
    def load_reduce(self):
        args = self.stack.pop()
        func = self.stack[-1]
        if type(args) is not tuple:
            raise UnsafePickleError(f"{self._source}: REDUCE arguments must be a tuple")
        self.stack[-1] = self._call(func, args)

    def load_newobj(self):
        args = self.stack.pop()
        cls = self.stack.pop()
        if cls is not complex or type(args) is not tuple:  # protocol >= 2 complex numbers
            raise UnsafePickleError(f"{self._source}: refusing NEWOBJ of {cls!r:.80}")
        self.append(self._call(complex, args))

    def _call(self, func, args):
        src = self._source
        if func is np.dtype:
            return self._dtype(*args)
        if func is _RECONSTRUCT:
            return self._reconstruct(*args)
        if func is _FROMBUFFER:
            return self._frombuffer(*args)
        if func is _SCALAR:
            return self._scalar(*args)
        if func is _ENCODE:
            if len(args) != 2 or type(args[0]) is not str or args[1] not in ("latin1", "latin-1"):
                raise UnsafePickleError(f"{src}: _codecs.encode: only (str, 'latin1')")
            self._charge(len(args[0]) + 33, "_codecs.encode")
            return args[0].encode("latin1")
        if func is bytes:
            if args:
                raise UnsafePickleError(f"{src}: bytes: only bytes() (others come as opcodes)")
            return b""
        if func is bytearray:
            if len(args) == 0 or (len(args) == 1 and type(args[0]) is bytes):
                data = args[0] if args else b""
            elif len(args) == 2 and type(args[0]) is str and args[1] in ("latin1", "latin-1"):
                data = args[0].encode("latin1")
            else:
                raise UnsafePickleError(f"{src}: bytearray: only from bytes (no sizes)")
            self._charge(len(data) + 57, "bytearray")
            return bytearray(data)
        if any(func is t for t in (set, frozenset, list, tuple, dict, collections.OrderedDict)):
            if len(args) > 1 or (args and type(args[0]) not in (list, tuple)):
                raise UnsafePickleError(f"{src}: {func.__name__}: only from a list or tuple")
            out = func(*args)
            self._charge(sys.getsizeof(out), func.__name__)
            return out
        if func is complex:
            if len(args) > 2 or any(type(a) not in (int, float) for a in args):
                raise UnsafePickleError(f"{src}: complex: only from two numbers")
            return complex(*args)
        if func is slice:
            if not 1 <= len(args) <= 3 or any(a is not None and type(a) is not int for a in args):
                raise UnsafePickleError(f"{src}: slice: only from ints and None")
            return slice(*args)
        raise UnsafePickleError(f"{src}: refusing to call {func!r:.80}")

    def _dtype(self, spec=None, align=False, copy=True, *extra):
        if (
            type(spec) is not str
            or not _DTYPE_SPEC.fullmatch(spec)
            or extra
            or align not in (False, 0)
            or copy not in (True, 1)
        ):
            raise UnsafePickleError(
                f"{self._source}: refusing dtype {spec!r:.40} (only plain numeric, bool and str "
                "dtypes built from their descriptor, e.g. 'f4', 'i8', 'b1', 'U7')"
            )
        return np.dtype(spec, align=False, copy=True)

    # BUILD: only a dtype's state (checked field by field) and an ndarray's (checked sizes)
    def load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        if type(inst) is np.ndarray:
            self._array_state(inst, state)
        elif isinstance(inst, np.dtype):
            self._dtype_state(inst, state)
        else:
            raise UnsafePickleError(f"{self._source}: refusing BUILD on {type(inst).__name__}")

    def _dtype_state(self, dtype, state):
        src = f"{self._source}: dtype {dtype.str!r} state"
        if type(state) is not tuple or len(state) not in (8, 9):
            raise UnsafePickleError(f"{src}: expected an 8- or 9-tuple, got {state!r:.80}")
        version, order, subarray, names, fields, elsize, alignment, flags = state[:8]
        canonical = np.dtype(dtype.str)
        if (
            (version, len(state)) not in ((3, 8), (4, 9))
            or (len(state) == 9 and state[8] not in (None, {}))
            or order not in ("<", ">", "|", "=")
            or (subarray, names, fields) != (None, None, None)
            or elsize not in (-1, canonical.itemsize)
            or alignment not in (-1, canonical.alignment)
            or type(flags) is not int
            or flags != canonical.flags
        ):
            raise UnsafePickleError(
                f"{src}: {state!r:.160} is not the state numpy writes for this dtype "
                "(no fields, subarrays or forced flags)"
            )
        if (order == "|") != (canonical.itemsize == 1 or canonical.kind == "S"):
            raise UnsafePickleError(f"{src}: byte order {order!r} for a {canonical} dtype")
        # every field now equals what numpy computes for this descriptor; only the order differs
        np.dtype.__setstate__(dtype, (3, order, None, None, None, elsize, alignment, flags))
        _plain_dtype(dtype, self._source, "dtype")

    def _reconstruct(self, cls=None, shape=None, typecode=None, *extra):
        if cls is not np.ndarray or shape != (0,) or typecode not in (b"b", "b") or extra:
            raise UnsafePickleError(
                f"{self._source}: refusing _reconstruct({cls!r:.40}, {shape!r:.40}, "
                f"{typecode!r:.20}): numpy pickles always start from an empty ndarray"
            )
        return np.ndarray.__new__(np.ndarray, (0,), np.dtype("b"))

    def _array_state(self, arr, state):
        src = f"{self._source}: ndarray state"
        if type(state) is tuple and len(state) == 4:
            state = (1, *state)
        if type(state) is not tuple or len(state) != 5 or state[0] not in (0, 1):
            raise UnsafePickleError(f"{src}: expected (version, shape, dtype, fortran, data)")
        _, shape, dtype, fortran, data = state
        shape = _shape(shape, self._source, "ndarray shape")
        dtype = _plain_dtype(dtype, self._source, "ndarray dtype")
        data = _raw_bytes(data, self._source, "ndarray data")
        nbytes = _exact_nbytes(src, data, shape, dtype)
        if fortran not in (True, False, 0, 1):
            raise UnsafePickleError(f"{src}: bad fortran flag {fortran!r:.40}")
        self._charge(nbytes + 112, "ndarray")
        arr.__setstate__((1, shape, dtype, bool(fortran), data))

    def _frombuffer(self, buf=None, dtype=None, shape=None, order="C", *extra):
        src = f"{self._source}: _frombuffer"
        if extra or order not in ("C", "F"):
            raise UnsafePickleError(f"{src}: bad arguments (order {order!r:.20})")
        if type(buf) not in (bytes, bytearray):
            raise UnsafePickleError(f"{src}: expected bytes, got {type(buf).__name__}")
        shape = _shape(shape, self._source, "_frombuffer shape")
        dtype = _plain_dtype(dtype, self._source, "_frombuffer dtype")
        _exact_nbytes(src, buf, shape, dtype)
        self._charge(112, "_frombuffer")  # a view of the buffer already charged
        return np.frombuffer(buf, dtype=dtype).reshape(shape, order=order)

    def _scalar(self, dtype=None, data=None, *extra):
        dtype = _plain_dtype(dtype, self._source, "scalar dtype")
        data = _raw_bytes(data, self._source, "scalar data")
        if extra or len(data) != dtype.itemsize:
            raise UnsafePickleError(
                f"{self._source}: scalar: {len(data)} bytes for {dtype} ({dtype.itemsize})"
            )
        self._charge(dtype.itemsize + 32, "scalar")
        return np.frombuffer(data, dtype=dtype)[0]


_D = _RestrictedUnpickler.dispatch
_D[_OP["REDUCE"]] = _RestrictedUnpickler.load_reduce
_D[_OP["BUILD"]] = _RestrictedUnpickler.load_build
_D[_OP["NEWOBJ"]] = _RestrictedUnpickler.load_newobj
for _name in ("NEWOBJ_EX", "INST", "OBJ", "READONLY_BUFFER", "NEXT_BUFFER"):
    _D[_OP[_name]] = _refuse(_name)
for _name in _SIZED_OPS:
    _D[_OP[_name]] = _sized(_name)
for _name in _MEMO_OPS:
    _D[_OP[_name]] = _memo(_name)
for _name, (_kinds, _marked) in _GROW_OPS.items():
    _D[_OP[_name]] = _grow(_name, _kinds, _marked)
del _D, _name, _kinds, _marked, _core


def default_budget(nbytes):
    """Bytes a pickle of ``nbytes`` bytes may allocate by default."""
    return DEFAULT_BUDGET_FLOOR + DEFAULT_BUDGET_FACTOR * int(nbytes)


def safe_loads(data, *, source="<bytes>", max_bytes=None):
    """Unpickle ``data`` (bytes) under the rules above; ``source`` names it in errors.

    Args:
      data: the pickle's bytes.
      source: a name (usually the path) for error messages.
      max_bytes: the allocation budget in bytes; None = ``default_budget(len(data))``.
    Raises:
      UnsafePickleError for a refused global, dtype, call or opcode, or an exceeded budget;
      ValueError naming ``source`` when the bytes are not a valid pickle.
    """
    budget = default_budget(len(data)) if max_bytes is None else max_bytes
    try:
        return _RestrictedUnpickler(io.BytesIO(data), source, budget).load()
    except UnsafePickleError:
        raise
    except MemoryError as e:
        raise UnsafePickleError(f"{source}: out of memory while unpickling") from e
    except Exception as e:  # truncated / corrupt pickles
        raise ValueError(f"{source}: not a readable pickle ({type(e).__name__}: {e})") from e


def safe_load(path, *, max_bytes=None):
    """Load a pickle file under the rules above (see ``safe_loads`` for ``max_bytes``).

    Raises:
      FileNotFoundError: naming the path, when it does not exist.
      UnsafePickleError: when the pickle references a disallowed global / dtype / call or
        exceeds its allocation budget.
      ValueError: naming the path, when the file is not a valid pickle.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: pickle file not found")
    with open(path, "rb") as f:
        data = f.read()
    return safe_loads(data, source=path, max_bytes=max_bytes)


def require_keys(obj, keys, source):
    """Raise KeyError naming ``source`` and the missing keys if the dict ``obj`` lacks any."""
    if not isinstance(obj, dict):
        raise ValueError(f"{source}: expected a dict, got {type(obj).__name__}")
    missing = [k for k in keys if k not in obj]
    if missing:
        raise KeyError(f"{source}: missing keys {missing} (has {sorted(obj)})")
