"""Batch iterator: contract, determinism, exact resume, worker processes, shards, sharding."""

import json

import jax
import numpy as np
import pytest

from compose_jax.data import BATCH_KEYS, BatchIterator, ProceduralDataset
from compose_jax.data.shards import ShardDataset, write_shards
from compose_jax.sharding import batch_sharding, make_mesh, replicated, shard_batch


def _equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def train_ds(small):
    return ProceduralDataset(split="train", seed=3, **small)


def test_batches_follow_the_contract(train_ds):
    batch = next(BatchIterator(train_ds, 5))
    assert list(batch) == list(BATCH_KEYS)
    assert batch["points"].shape == (5, 64, 3) and batch["points"].dtype == np.float32
    assert batch["category"].dtype == np.int32 and batch["bbox"].dtype == np.int32
    assert batch["handle_visible"].dtype == np.bool_ and batch["scale"].shape == (5,)
    assert batch["category"].min() >= 0 and batch["category"].max() <= 5


def test_resume_reproduces_batches_exactly(train_ds):
    it = BatchIterator(train_ds, 4, seed=1)
    ref = [next(it) for _ in range(5)]
    it2 = BatchIterator(train_ds, 4, seed=1)
    for _ in range(2):
        next(it2)
    state = json.loads(json.dumps(it2.get_state()))  # serialisable
    resumed = BatchIterator(train_ds, 4, seed=1)
    resumed.set_state(state)
    for want in ref[2:]:
        _equal(next(resumed), want)
    assert resumed.get_state() == it.get_state()
    with pytest.raises(ValueError, match="state"):
        resumed.set_state({"position": 0})


def test_worker_processes_match_in_process(train_ds):
    ref = BatchIterator(train_ds, 6)
    want = [next(ref) for _ in range(3)]
    with BatchIterator(train_ds, 6, num_workers=2, prefetch=2) as it:
        for w in want:
            _equal(next(it), w)
        state = it.get_state()
        it.set_state({"position": 0, "offset": 0, "seed": 0})
        _equal(next(it), want[0])
    assert state == ref.get_state()


def test_shards_round_trip_and_epochs(tmp_path, small):
    ds = ProceduralDataset(split="val", **small)
    index = write_shards(ds, str(tmp_path), 5, frames_per_shard=2, num_workers=0)
    direct = [s for i in range(5) for s in ds.load_item(i)[0]]
    assert sum(index["shard_sizes"]) == len(direct) and len(index["shard_sizes"]) == 3
    shards = ShardDataset(tmp_path)
    assert shards.num_items == len(direct)
    for i in (0, len(direct) - 1):
        _equal(shards.load_item(i)[0][0], direct[i])
    # finite data: each epoch is a permutation of all samples; different epochs differ in order
    n = shards.num_items
    it = BatchIterator(shards, n, seed=0, num_epochs=2)
    e0, e1 = next(it), next(it)
    with pytest.raises(StopIteration):
        next(it)
    key = lambda b: sorted(map(tuple, b["points"][:, 0]))  # noqa: E731
    assert key(e0) == key(e1) and not np.array_equal(e0["points"], e1["points"])
    aug = ShardDataset(tmp_path, augment=True)
    assert not np.allclose(aug.load_item(0, 0)[0][0]["points"], aug.load_item(0, 1)[0][0]["points"])
    with pytest.raises(FileNotFoundError, match="index.json"):
        ShardDataset(tmp_path / "missing")


def test_sharding_over_fake_devices(train_ds):
    assert jax.device_count() == 4
    mesh = make_mesh()
    batch = next(BatchIterator(train_ds, 8))
    placed = shard_batch(batch, mesh)
    assert placed["points"].sharding == batch_sharding(mesh)
    assert len(placed["points"].addressable_shards) == 4
    assert placed["points"].addressable_shards[1].data.shape == (2, 64, 3)
    np.testing.assert_array_equal(np.asarray(placed["rotation"]), batch["rotation"])
    assert make_mesh(2).size == 2
    assert jax.device_put(np.ones(3), replicated(mesh)).sharding.is_fully_replicated
    bad = {k: v[:6] for k, v in batch.items()}
    with pytest.raises(ValueError, match="not divisible by the 4 devices"):
        shard_batch(bad, mesh)
    with pytest.raises(ValueError, match="num_devices"):
        make_mesh(5)


def test_mixture_ratio_and_determinism(tmp_path, small):
    from compose_jax.data import MixtureDataset

    a = ProceduralDataset(split="val", num_frames=4, **small)
    b = ProceduralDataset(split="test", num_frames=2, **small)
    mix = MixtureDataset([a, b], [3, 1], seed=0)
    picks = [mix.pick(i)[0] for i in range(400)]
    assert 0.68 < picks.count(0) / 400 < 0.82
    src, item, epoch = mix.pick(7)
    assert epoch == 7 // (a, b)[src].num_items
    want = (a, b)[src].load_item(item, epoch)[0]
    got = mix.load_item(7)[0]
    for w, g in zip(want, got):
        _equal(w, g)
    with pytest.raises(ValueError, match="weights"):
        MixtureDataset([a, b], [1])
    with pytest.raises(ValueError, match="finite"):
        MixtureDataset([ProceduralDataset(**small)], [1])


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory, small):
    path = tmp_path_factory.mktemp("shards")
    write_shards(ProceduralDataset(split="val", **small), str(path), 3, num_workers=0)
    return path


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst, dst / "shard_00000"


@pytest.mark.parametrize(
    "key, make, want",
    [
        ("points", lambda a: a[:, 0, :2].copy(), r"points.npy: expected shape \(\d+, N, 3\)"),
        ("points", lambda a: a[:-1], r"points.npy: expected shape \(\d+, N, 3\)"),
        ("choose", None, None),  # absent RGB keys are fine
        ("model_obs", lambda a: a[:, :5], r"model_obs.npy: .*P = \d+ .*got \(\d+, 5, 3\)"),
        ("frame_index", lambda a: a[:, None], r"frame_index.npy: expected shape \(\d+,\)"),
        ("rotation", lambda a: a.reshape(len(a), 9), r"rotation.npy: expected shape \(\d+, 3, 3\)"),
    ],
)
def test_shard_with_a_malformed_array_is_a_clear_error(shard_dir, tmp_path, key, make, want):
    root, shard = _copy(shard_dir, tmp_path / "s")
    if make is None:
        assert ShardDataset(root).load_item(0)[0][0]["points"].ndim == 2
        return
    np.save(shard / f"{key}.npy", make(np.load(shard / f"{key}.npy")))
    with pytest.raises(ValueError, match=want):
        ShardDataset(root).load_item(0)


def test_shard_index_and_files_errors_name_the_file(shard_dir, tmp_path):
    root, shard = _copy(shard_dir, tmp_path / "s")
    (shard / "points.npy").write_bytes((shard / "points.npy").read_bytes()[:200])
    with pytest.raises(ValueError, match=r"points.npy: unreadable array"):
        ShardDataset(root).load_item(0)
    (shard / "points.npy").unlink()
    with pytest.raises(FileNotFoundError, match=r"shard_00000.*points.npy"):
        ShardDataset(root).load_item(0)
    (root / "index.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"index.json: not a valid shard index"):
        ShardDataset(root)
    (root / "index.json").write_text(json.dumps({"format": "compose_jax.shards.v1"}))
    with pytest.raises(ValueError, match=r"index.json: .*shard_sizes"):
        ShardDataset(root)
