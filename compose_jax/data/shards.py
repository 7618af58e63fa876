"""Pre-generated sample shards: writing them in parallel, reading them as a dataset.

Layout: ``<out>/index.json`` (shard sizes, skipped count, the generating dataset's settings) and
``<out>/shard_<i:05d>/<key>.npy`` per batch-table key (plus ``frame_index``), read back with
memory maps so random access is cheap. Values are checked when a shard is written and again when
it is opened (``check_values``: finite floats, categories 0..5, proper rotations, scales > 0),
with a ValueError naming the file, the field and the row. Samples are stored un-augmented;
``ShardDataset`` applies augmentation at load time from ``default_rng([seed, 6, index, epoch])``.
"""

import concurrent.futures
import dataclasses
import json
import multiprocessing
import os

import numpy as np

from compose_jax.data._constants import BATCH_KEYS, CATEGORIES
from compose_jax.data.augment import augment_sample
from compose_jax.data.label_check import check_class_ids, check_finite, check_rotations

_FORMAT = "compose_jax.shards.v1"
# per-sample shapes of the stored arrays (after the leading sample axis); letters are sizes that
# must agree within a shard (N points, P model points, S crop size), bound from index.json's
# dataset settings when it has them, else by the first array that has the letter
_SAMPLE_SHAPES = {
    "points": ("N", 3),
    "model_points": ("P", 3),
    "rgb": ("S", "S", 3),
    "choose": ("N",),
    "model_obs": ("P", 3),
    "category": (),
    "rotation": (3, 3),
    "translation": (3,),
    "size": (3,),
    "scale": (),
    "handle_visible": (),
    "bbox": (4,),
    "frame_index": (),
}
_SETTINGS = {"N": "num_points", "P": "num_model_points", "S": "crop_size"}


def check_values(arrays, folder):
    """Raise ValueError naming the file, the field and the row of a bad value in a shard's
    arrays (``{key: (n, ...) array}``, stored or about to be): a non-finite float anywhere, a
    category outside 0..5, a rotation that is not one (orthonormal, det +1), a scale <= 0. The
    checks are the dataset readers' (``label_check``)."""
    for key in sorted(arrays):
        arr, path = arrays[key], os.path.join(folder, key + ".npy")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            check_finite(arr, path, key)  # raises, naming the index and row
        if key == "category":
            check_class_ids(np.asarray(arr).reshape(-1), CATEGORIES, path, key, first=0)
        elif key == "rotation":
            check_rotations(arr, path, key)
        elif key == "scale":
            check_finite(arr, path, key, positive=True)


def _generate(dataset, start, stop, path):
    samples, frame_of, skipped = [], [], 0
    for i in range(start, stop):
        s, k = dataset.load_item(i, 0)
        samples += s
        frame_of += [i] * len(s)
        skipped += k
    os.makedirs(path, exist_ok=True)
    if samples:
        arrays = {key: np.stack([s[key] for s in samples]) for key in samples[0]}
        arrays["frame_index"] = np.asarray(frame_of, np.int64)
        check_values(arrays, path)  # nothing of a bad shard is written
        for key, arr in arrays.items():
            np.save(os.path.join(path, f"{key}.npy"), arr)
    return len(samples), skipped


def write_shards(
    dataset,
    out_dir,
    num_frames,
    *,
    frames_per_shard=64,
    num_workers=1,
    progress=None,
    mp_context="forkserver",
):
    """Generate frames 0..num_frames-1 of ``dataset`` (augmentation off) into shards.

    Args:
      dataset: a ``ProceduralDataset`` (or any dataclass following the item protocol).
      out_dir: output folder (created).
      num_frames: frames to generate.
      frames_per_shard: frames per shard folder.
      num_workers: worker processes (0 = in-process).
      progress: optional callable(n_frames) called as shards finish.
    Returns:
      the index dict written to ``index.json``.
    """
    if dataclasses.is_dataclass(dataset) and getattr(dataset, "augment", None) is not False:
        dataset = dataclasses.replace(dataset, augment=False)
    os.makedirs(out_dir, exist_ok=True)
    bounds = [
        (a, min(a + frames_per_shard, num_frames)) for a in range(0, num_frames, frames_per_shard)
    ]
    paths = [os.path.join(out_dir, f"shard_{i:05d}") for i in range(len(bounds))]
    results = [None] * len(bounds)
    if num_workers == 0:
        for i, (a, b) in enumerate(bounds):
            results[i] = _generate(dataset, a, b, paths[i])
            if progress:
                progress(b - a)
    else:
        ctx = multiprocessing.get_context(mp_context)
        with concurrent.futures.ProcessPoolExecutor(num_workers, mp_context=ctx) as pool:
            futs = {
                pool.submit(_generate, dataset, a, b, p): i
                for i, ((a, b), p) in enumerate(zip(bounds, paths))
            }
            for fut in concurrent.futures.as_completed(futs):
                i = futs[fut]
                results[i] = fut.result()
                if progress:
                    progress(bounds[i][1] - bounds[i][0])
    settings = dataclasses.asdict(dataset) if dataclasses.is_dataclass(dataset) else {}
    index = {
        "format": _FORMAT,
        "num_frames": int(num_frames),
        "shard_sizes": [int(r[0]) for r in results],
        "skipped": int(sum(r[1] for r in results)),
        "dataset": json.loads(json.dumps(settings, default=str)),
    }
    with open(os.path.join(out_dir, "index.json"), "w") as f:
        json.dump(index, f, indent=1)
    return index


def _load(path):
    try:
        return np.load(path, mmap_mode="r")
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path}: unreadable array ({type(e).__name__}: {e})") from None


class ShardDataset:
    """Samples stored by ``write_shards``; one item = one sample."""

    def __init__(self, path, *, augment=False, seed=0):
        self.path, self.augment, self.seed = os.fspath(path), bool(augment), int(seed)
        index_path = os.path.join(self.path, "index.json")
        if not os.path.isfile(index_path):
            raise FileNotFoundError(f"{index_path}: shard index not found (run bin/make_dataset)")
        try:
            with open(index_path, encoding="utf-8") as f:
                self.index = json.load(f)
        except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
            raise ValueError(f"{index_path}: not a valid shard index ({e})") from None
        if not isinstance(self.index, dict) or self.index.get("format") != _FORMAT:
            got = self.index.get("format") if isinstance(self.index, dict) else self.index
            raise ValueError(f"{index_path}: expected format {_FORMAT!r}, got {got!r:.80}")
        sizes = self.index.get("shard_sizes")
        if not isinstance(sizes, list) or any(type(n) is not int or n < 0 for n in sizes):
            raise ValueError(
                f"{index_path}: shard_sizes: expected a list of sample counts, got {sizes!r:.80}"
            )
        if type(self.index.get("skipped", 0)) is not int:
            raise ValueError(f"{index_path}: skipped: expected an int")
        self.offsets = np.cumsum([0] + sizes)
        self._maps = {}

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_maps"} | {"_maps": {}}

    @property
    def num_items(self):
        return int(self.offsets[-1])

    @property
    def skipped(self):
        """Instances skipped at generation time."""
        return int(self.index["skipped"])

    def _arrays(self, shard):
        if shard not in self._maps:
            folder = os.path.join(self.path, f"shard_{shard:05d}")
            if not os.path.isdir(folder):
                raise FileNotFoundError(f"{folder}: shard folder not found (see index.json)")
            names = [n[:-4] for n in sorted(os.listdir(folder)) if n.endswith(".npy")]
            n = int(self.index["shard_sizes"][shard])
            for key in (*BATCH_KEYS, "frame_index"):
                if n and key not in names:
                    raise FileNotFoundError(
                        f"{os.path.join(folder, key)}.npy: shard array not found"
                    )
            arrays = {n: _load(os.path.join(folder, n + ".npy")) for n in names}
            self._check(arrays, folder, n)
            check_values(arrays, folder)
            self._maps[shard] = arrays
        return self._maps[shard]

    def _check(self, arrays, folder, n):
        """Raise ValueError naming the file when an array's shape breaks ``_SAMPLE_SHAPES``."""
        settings = self.index.get("dataset") or {}
        sizes = {k: settings[v] for k, v in _SETTINGS.items() if type(settings.get(v)) is int}
        bound_by = dict.fromkeys(sizes, "index.json")
        order = [k for k in _SAMPLE_SHAPES if k in arrays] + sorted(
            set(arrays) - set(_SAMPLE_SHAPES)
        )
        for key in order:
            arr, path = arrays[key], os.path.join(folder, key + ".npy")
            if arr.dtype.kind not in "biuf":
                raise ValueError(f"{path}: expected a numeric array, got dtype {arr.dtype}")
            spec = _SAMPLE_SHAPES.get(key)
            want = (n,) + (tuple(spec) if spec is not None else tuple(arr.shape[1:]))
            for dim, letter in zip(arr.shape[1:], spec or ()):
                if isinstance(letter, str) and letter not in sizes:
                    sizes[letter], bound_by[letter] = int(dim), key + ".npy"
            pretty = "(" + ", ".join(str(d) for d in want) + ("," if len(want) == 1 else "") + ")"
            letters = [d for d in dict.fromkeys(want) if isinstance(d, str)]
            resolved = tuple(sizes.get(d, d) if isinstance(d, str) else d for d in want)
            if tuple(arr.shape) != resolved:
                known = ", ".join(f"{d} = {sizes[d]} as in {bound_by[d]}" for d in letters)
                raise ValueError(
                    f"{path}: expected shape {pretty} ({n} samples"
                    + (f"; {known}" if known else "")
                    + f"), got {tuple(arr.shape)}"
                )

    def load_item(self, index, epoch=0):
        """([sample], 0) for stored sample ``index`` (augmented when ``augment``)."""
        if not 0 <= index < self.num_items:
            raise ValueError(f"index: expected 0..{self.num_items - 1}, got {index}")
        shard = int(np.searchsorted(self.offsets, index, side="right") - 1)
        arrays = self._arrays(shard)
        row = index - int(self.offsets[shard])
        sample = {k: np.array(v[row]) for k, v in arrays.items() if k != "frame_index"}
        if self.augment:
            sample = augment_sample(
                sample, np.random.default_rng([self.seed, 6, int(index), int(epoch)])
            )
        return [sample], 0
