"""Host-side batch iterator: worker processes, bounded prefetch, a resumable position.

Items (frames, or stored samples) are loaded in a fixed order, by worker processes when
``num_workers > 0`` (``forkserver`` context by default, never ``fork``: forking a process in which
JAX has started threads is unsafe; the item code is numpy-only), and their samples fill batches in
order. The position after the last yielded batch is ``get_state()`` (a small JSON-able dict);
``set_state`` on a fresh iterator over the same dataset reproduces the following batches exactly.
For finite datasets each epoch visits the items in the order
``default_rng([seed, 0x5EED, epoch]).permutation(num_items)`` (``shuffle=True``).
"""

import collections
import concurrent.futures
import multiprocessing

import numpy as np

from compose_jax.data._constants import BATCH_KEYS, RGB_KEYS

_WORKER_DATASET = None
_MAX_EMPTY_ITEMS = 1000


def _init_worker(dataset):
    global _WORKER_DATASET
    _WORKER_DATASET = dataset


def _load(index, epoch):
    return _WORKER_DATASET.load_item(index, epoch)


def collate(samples):
    """Stack a list of sample dicts into a batch dict (batch-table keys, in table order)."""
    keys = [k for k in BATCH_KEYS + RGB_KEYS if k in samples[0]]
    return {k: np.stack([s[k] for s in samples]) for k in keys}


class BatchIterator:
    """Iterate over batches of ``batch_size`` samples from a dataset (see procedural.py protocol).

    Args:
      dataset: object with ``num_items`` (int or None) and ``load_item(index, epoch)``.
      batch_size: samples per host batch.
      seed: order seed (epoch permutations); part of the state.
      num_workers: worker processes (0 = in-process, for tests and debugging).
      prefetch: items in flight per worker.
      shuffle: permute items per epoch (finite datasets only).
      num_epochs: stop after this many epochs (None = forever; endless datasets never stop).
      mp_context: "forkserver" or "spawn".
    """

    def __init__(
        self,
        dataset,
        batch_size,
        *,
        seed=0,
        num_workers=0,
        prefetch=8,
        shuffle=True,
        num_epochs=None,
        mp_context="forkserver",
    ):
        if batch_size <= 0:
            raise ValueError(f"batch_size: expected > 0, got {batch_size}")
        if num_workers < 0:
            raise ValueError(f"num_workers: expected >= 0, got {num_workers}")
        if mp_context not in ("forkserver", "spawn"):
            raise ValueError(f"mp_context: expected 'forkserver' or 'spawn', got {mp_context!r}")
        self.dataset, self.batch_size, self.seed = dataset, int(batch_size), int(seed)
        self.num_workers, self.prefetch, self.shuffle = int(num_workers), int(prefetch), shuffle
        self.num_epochs, self.mp_context = num_epochs, mp_context
        self._position, self._offset, self._skipped, self._batches = 0, 0, 0, 0
        self._perm_cache = {}
        self._pool = None
        self._pending = collections.deque()
        self._next_submit = 0
        self._last = None

    # -- position -----------------------------------------------------------------------------
    def get_state(self):
        """{"position", "offset", "seed", "skipped", "batches"} after the last yielded batch."""
        return {
            "position": self._position,
            "offset": self._offset,
            "seed": self.seed,
            "skipped": self._skipped,
            "batches": self._batches,
        }

    def set_state(self, state):
        """Resume at a ``get_state()`` position (drops prefetched items)."""
        missing = {"position", "offset", "seed"} - set(state)
        if missing:
            raise ValueError(f"state: missing keys {sorted(missing)}, got {sorted(state)}")
        self.seed = int(state["seed"])
        self._position, self._offset = int(state["position"]), int(state["offset"])
        self._skipped = int(state.get("skipped", 0))
        self._batches = int(state.get("batches", 0))
        self._perm_cache = {}
        self._last = None
        self._cancel_pending()

    @property
    def skipped_instances(self):
        """Instances skipped (<= 16 valid pixels) in the items consumed so far."""
        return self._skipped

    @property
    def epoch(self):
        n = self.dataset.num_items
        return 0 if n is None else self._position // n

    def _item(self, position):
        n = self.dataset.num_items
        if n is None:
            return position, 0
        epoch, cursor = divmod(position, n)
        if not self.shuffle:
            return cursor, epoch
        if epoch not in self._perm_cache:
            self._perm_cache = {
                epoch: np.random.default_rng([self.seed, 0x5EED, epoch]).permutation(n)
            }
        return int(self._perm_cache[epoch][cursor]), epoch

    def _exhausted(self, position):
        n = self.dataset.num_items
        return n is not None and self.num_epochs is not None and position >= n * self.num_epochs

    # -- loading ------------------------------------------------------------------------------
    def _ensure_pool(self):
        if self._pool is None and self.num_workers > 0:
            ctx = multiprocessing.get_context(self.mp_context)
            self._pool = concurrent.futures.ProcessPoolExecutor(
                self.num_workers, mp_context=ctx, initializer=_init_worker, initargs=(self.dataset,)
            )

    def _cancel_pending(self):
        for _, fut in self._pending:
            fut.cancel()
        self._pending.clear()
        self._next_submit = self._position

    def _fetch(self, position):
        """(samples, skipped) of the item at ``position`` (prefetching ahead with workers)."""
        if self._last is not None and self._last[0] == position:
            return self._last[1]
        if self.num_workers == 0:
            result = self.dataset.load_item(*self._item(position))
            self._last = (position, result)
            return result
        self._ensure_pool()
        if not self._pending or self._pending[0][0] != position:
            self._cancel_pending()
            self._next_submit = position
        depth = self.num_workers * self.prefetch
        while len(self._pending) < depth and not self._exhausted(self._next_submit):
            idx, epoch = self._item(self._next_submit)
            self._pending.append((self._next_submit, self._pool.submit(_load, idx, epoch)))
            self._next_submit += 1
        result = self._pending.popleft()[1].result()
        self._last = (position, result)
        return result

    def __iter__(self):
        return self

    def __next__(self):
        """The next batch dict (host numpy, batch-table keys)."""
        batch, pos, off, skipped, empty = [], self._position, self._offset, 0, 0
        while len(batch) < self.batch_size:
            if self._exhausted(pos):
                raise StopIteration
            samples, n_skip = self._fetch(pos)
            empty = empty + 1 if not samples else 0
            if empty > _MAX_EMPTY_ITEMS:
                raise RuntimeError(
                    f"dataset: {empty} consecutive items without a usable instance "
                    f"(at position {pos}); check the data and the skip counts"
                )
            if off == 0:
                skipped += n_skip
            take = samples[off : off + self.batch_size - len(batch)]
            batch.extend(take)
            off += len(take)
            if off >= len(samples):
                pos, off = pos + 1, 0
        self._position, self._offset = pos, off
        self._skipped += skipped
        self._batches += 1
        return collate(batch)

    def close(self):
        """Shut the worker processes down."""
        self._cancel_pending()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
