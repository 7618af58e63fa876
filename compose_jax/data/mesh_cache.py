"""On-disk cache of normalised meshes: ``<root>/.mesh_cache/<key>.npz``.

Loading and checking a large mesh folder (parsing, vertex merging, the non-manifold count) takes
seconds to minutes, and every loader process of a run repeats it; the cache keeps the result per
mesh, keyed by the sha256 of the file's bytes, the orientation used and the broken-mesh limits,
so a changed file, orientation or limit is a miss. A broken mesh is cached with its reason. The
folder is hidden, so ``meshes.mesh_files`` never lists it. A folder that cannot be written (e.g.
read-only) just goes uncached; an unreadable entry is a miss and is rewritten.
"""

import hashlib
import os
import tempfile

import numpy as np

CACHE_DIR = ".mesh_cache"
_VERSION = "compose_jax.mesh_cache.v1"


def cache_key(file_digest, rotation, options):
    """Hex key of a mesh file (its sha256 hex), the (3, 3) rotation and the check limits."""
    h = hashlib.sha256(_VERSION.encode())
    h.update(file_digest.encode())
    h.update(np.ascontiguousarray(rotation, np.float64).tobytes())
    h.update(repr((tuple(options.size_range), float(options.max_nonmanifold))).encode())
    return h.hexdigest()


def _path(root, key):
    return os.path.join(root, CACHE_DIR, key + ".npz")


def read_entry(root, key):
    """(vertices, faces, part_ids) of a cached mesh, its reason string if cached as broken, or
    None on a miss."""
    try:
        with np.load(_path(root, key), allow_pickle=False) as z:
            if "reason" in z:
                return str(z["reason"])
            return np.array(z["vertices"]), np.array(z["faces"]), np.array(z["part_ids"])
    except (OSError, ValueError, KeyError, EOFError):
        return None


def write_entry(root, key, *, shape=None, reason=None):
    """Store a normalised ``shapes.Shape`` or a broken mesh's ``reason`` (atomic replace)."""
    folder = os.path.join(root, CACHE_DIR)
    if shape is not None:
        arrays = dict(vertices=np.asarray(shape.mesh.vertices, np.float64),
                      faces=np.asarray(shape.mesh.faces, np.int64), part_ids=shape.part_ids)  # fmt: skip
    else:
        arrays = dict(reason=np.array(str(reason)))
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, _path(root, key))
    except OSError:
        return False
    return True
