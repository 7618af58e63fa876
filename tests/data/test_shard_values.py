"""Shard values are checked at write and at read (issue 23, item 2): a NaN rotation row, a
category outside 0..5, a matrix that is no rotation, a non-positive scale are ValueErrors naming
the file, the field and the row, never a batch."""

import shutil

import numpy as np
import pytest

from compose_jax.data import BatchIterator, ProceduralDataset
from compose_jax.data.shards import ShardDataset, write_shards


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory, small):
    path = tmp_path_factory.mktemp("shards")
    write_shards(ProceduralDataset(split="val", **small), str(path), 3, num_workers=0)
    return path


def corrupt(shard_dir, tmp_path, key, row, edit):
    root = tmp_path / "s"
    shutil.copytree(shard_dir, root)
    path = root / "shard_00000" / f"{key}.npy"
    arr = np.load(path)
    arr[row] = edit(arr[row])
    np.save(path, arr)
    return root, path


@pytest.mark.parametrize(
    "key, row, edit, want",
    [
        ("rotation", 1, lambda r: np.full_like(r, np.nan), r"rotation: non-finite .*\(row 1\)"),
        (
            "category",
            2,
            lambda c: 7,
            r"category: class id \[7\] out of range \(row \[2\]\).*0\.\.5",
        ),
        ("category", 0, lambda c: -1, r"category: class id \[-1\] out of range \(row \[0\]\)"),
        ("rotation", 0, lambda r: 2 * r, r"rotation: row 0 is not a rotation"),
        ("rotation", 1, lambda r: -r, r"rotation: row 1 is not a rotation .*det -1"),
        ("translation", 1, lambda t: np.array([0, np.inf, 0]), r"translation: non-finite"),
        ("points", 0, lambda p: np.where(np.arange(len(p))[:, None] == 3, np.nan, p), r"\(row 0\)"),
        ("scale", 1, lambda s: 0.0, r"scale: expected values > 0"),
    ],
)
def test_a_bad_stored_value_is_refused_naming_file_field_and_row(
    shard_dir, tmp_path, key, row, edit, want
):
    root, path = corrupt(shard_dir, tmp_path, key, row, edit)
    with pytest.raises(ValueError, match=want) as err:
        next(BatchIterator(ShardDataset(root), 2, shuffle=False))
    assert str(err.value).startswith(f"{path}: {key}: "), err.value


def test_good_shards_still_read(shard_dir):
    batch = next(BatchIterator(ShardDataset(shard_dir), 2, shuffle=False))
    assert np.isfinite(batch["rotation"]).all() and set(batch["category"]) <= set(range(6))


class NanRotation:
    """A dataset whose second sample has a NaN rotation (a bug upstream of the writer)."""

    def __init__(self, small):
        self.inner = ProceduralDataset(split="val", **small)

    def load_item(self, index, epoch=0):
        samples, skipped = self.inner.load_item(index, epoch)
        if index == 0 and len(samples) > 1:
            samples[1] = dict(samples[1], rotation=np.full((3, 3), np.nan, np.float32))
        return samples, skipped


def test_write_refuses_a_bad_value_before_writing_the_shard(tmp_path, small):
    ds = NanRotation(small)
    assert len(ds.load_item(0)[0]) > 1
    with pytest.raises(ValueError, match=r"shard_00000/rotation.npy: rotation: non-finite.*row 1"):
        write_shards(ds, str(tmp_path), 2, frames_per_shard=2, num_workers=0)
    assert not list(tmp_path.rglob("*.npy")) and not (tmp_path / "index.json").exists()
