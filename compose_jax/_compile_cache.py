"""Keep JAX's persistent compilation cache usable after a full disk or a kill mid-write.

What JAX 0.10.2 does with a truncated entry (read in `jax/_src/lru_cache.py` and
`jax/_src/compiler.py`): `LRUCache.put` writes `<key>-cache` in place with `Path.write_bytes`, so
a write cut by a full disk, a file-size limit or a kill leaves a short file; `get` then returns
the short bytes, their decompression fails, `_cache_read` turns that into a one-time warning
("Error reading persistent compilation cache entry") and the function is recompiled; the new
executable is not written back, because `put` returns early when `<key>-cache` already exists.
Every later run therefore recompiles that function, once per process, with nothing but that
warning.

`drop_broken_cache_entries` runs before the cache is used (`compose_jax.cli.use_compile_cache`,
tests/conftest.py): every entry it has not verified before is decompressed with JAX's own
decompressor; one that fails is deleted with its `-atime` file, so the next compilation writes
it again. Verified entries are remembered by (size, mtime) in `.compose_jax_checked.json`, so a
start reads only the entries that are new since the last one.
"""

from __future__ import annotations

import json
import logging
import os
import time

__all__ = ["drop_broken_cache_entries"]

log = logging.getLogger("compose_jax")

_CHECKED = ".compose_jax_checked.json"


def _decompressor():
    try:
        from jax._src import compilation_cache
    except ImportError:  # a JAX without that module: nothing to check with
        return None
    return getattr(compilation_cache, "decompress_executable", None)


def drop_broken_cache_entries(folder: str, *, min_age_s: float = 10.0) -> list[str]:
    """Delete the entries of the JAX compilation cache in `folder` that do not decompress (cut
    short by a full disk or a kill); returns their paths.

    Entries younger than `min_age_s` are left alone (another process may still be writing
    them); a missing or unreadable folder is not an error.
    """
    decompress = _decompressor()
    try:
        names = sorted(n for n in os.listdir(folder) if n.endswith("-cache"))
    except OSError:
        return []
    if decompress is None:
        return []
    checked_path = os.path.join(folder, _CHECKED)
    try:
        with open(checked_path) as f:
            checked = json.load(f)
    except (OSError, ValueError):
        checked = {}
    checked = checked if isinstance(checked, dict) else {}
    verified, removed, now = {}, [], time.time()
    for name in names:
        path = os.path.join(folder, name)
        try:
            stat = os.stat(path)
        except OSError:
            continue
        stamp = [stat.st_size, stat.st_mtime_ns]
        if checked.get(name) == stamp:
            verified[name] = stamp
            continue
        if now - stat.st_mtime < min_age_s:
            continue
        try:
            with open(path, "rb") as f:
                decompress(f.read())
        except Exception as err:  # noqa: BLE001  (zlib.error, zstd errors, EOF)
            for broken in (path, path.removesuffix("-cache") + "-atime"):
                try:
                    os.remove(broken)
                except OSError:
                    pass
            log.warning("removed a broken JAX compilation cache entry %s (%s)", path, err)
            removed.append(path)
            continue
        verified[name] = stamp
    if verified != checked:
        tmp = f"{checked_path}.{os.getpid()}.tmp"
        try:
            with open(tmp, "w") as f:
                json.dump(verified, f)
            os.replace(tmp, checked_path)
        except OSError:  # a full or read-only cache folder: checked again next time
            pass
    return removed
