"""A restricted unpickler: numpy arrays, numpy scalars and plain Python containers only.

Result pickles come from other tools; `pickle.load` on them would run any callable they name.
This unpickler resolves only the globals that NumPy's own array, dtype and scalar pickles use,
plus a few builtin containers, and refuses every other global.
"""

from __future__ import annotations

import io
import pickle
from typing import Any

_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "bytearray"),
    ("builtins", "complex"),
    ("collections", "OrderedDict"),
    ("__builtin__", "set"),  # Python 2 pickles, read with encoding="latin1"
}


class SafeUnpickler(pickle.Unpickler):
    """`pickle.Unpickler` that admits only the globals in `_ALLOWED`."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            if module == "__builtin__":
                module = "builtins"
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"refusing to load global {module}.{name}: result pickles may hold only numpy "
            "arrays and plain containers"
        )


def safe_load(data: bytes) -> Any:
    """Unpickle `data` with `SafeUnpickler`; Python 2 pickles are retried with latin1 strings."""
    try:
        return SafeUnpickler(io.BytesIO(data)).load()
    except UnicodeDecodeError:
        return SafeUnpickler(io.BytesIO(data), encoding="latin1").load()
