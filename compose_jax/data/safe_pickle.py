"""A restricted unpickler for dataset pickles (untrusted input).

Only numpy arrays, numpy dtypes / scalars and plain containers (dict, list, tuple, set, str,
bytes, numbers, None) can be built; any other global (``os.system``, ``builtins.eval``,
``subprocess.Popen``, …) raises ``UnsafePickleError`` before anything is called.
"""

import io
import os
import pickle

_ALLOWED = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("builtins", "dict"),
    ("builtins", "list"),
    ("builtins", "tuple"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "bytearray"),
    ("builtins", "complex"),
    ("builtins", "slice"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # protocol-2 pickles of numpy arrays encode their bytes this way
}
_DTYPE_MODULES = ("numpy", "numpy.dtypes")


class UnsafePickleError(pickle.UnpicklingError):
    """Raised when a pickle asks for a global outside the allow-list."""


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source):
        super().__init__(file, encoding="latin1")
        self._source = source

    def find_class(self, module, name):
        if module == "__builtin__":  # protocol <= 2 (and Python 2) name of builtins
            module = "builtins"
        if (module, name) in _ALLOWED or (
            module in _DTYPE_MODULES and (name.endswith("DType") or name in _NUMPY_SCALARS)
        ):
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._source}: refusing to load global {module}.{name}; dataset and result pickles may only "
            "hold numpy arrays, numpy scalars and plain containers"
        )


_NUMPY_SCALARS = {
    "float16",
    "float32",
    "float64",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "uint16",
    "uint32",
    "uint64",
    "bool_",
    "str_",
    "bytes_",
}


def safe_loads(data, *, source="<bytes>"):
    """Unpickle ``data`` (bytes) with the allow-list; ``source`` names it in errors."""
    return _RestrictedUnpickler(io.BytesIO(data), source).load()


def safe_load(path):
    """Load a pickle file with the allow-list.

    Raises:
      FileNotFoundError naming the path when it does not exist; UnsafePickleError when the
      pickle references a disallowed global; ValueError when the file is not a valid pickle.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: pickle file not found")
    with open(path, "rb") as f:
        data = f.read()
    try:
        return safe_loads(data, source=path)
    except UnsafePickleError:
        raise
    except Exception as e:  # truncated / corrupt files
        raise ValueError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from e


def require_keys(obj, keys, source):
    """Raise KeyError naming ``source`` and the missing keys if the dict ``obj`` lacks any."""
    if not isinstance(obj, dict):
        raise ValueError(f"{source}: expected a dict, got {type(obj).__name__}")
    missing = [k for k in keys if k not in obj]
    if missing:
        raise KeyError(f"{source}: missing keys {missing} (has {sorted(obj)})")
