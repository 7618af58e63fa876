"""Training sources (issue 13, items 1-2): the REAL275 config mixes CAMERA25 + REAL275 at 3:1 in
every batch, `:real_only` reads REAL275 alone, data.* fields are validated, and depth hole
filling follows the peers per source. No network is built or compiled here."""

import dataclasses
import pathlib

import numpy as np
import pytest
from _config_flags import parse_config

from compose_jax.data import BatchIterator, ProceduralDataset
from compose_jax.data.mixture import MixedBatchIterator, split_batch
from compose_jax.data.nocs_writer import export_nocs
from compose_jax.train import model_config
from compose_jax.train.config import ConfigError, validate_config
from compose_jax.train.data import make_dataset, make_iterators, resolve_fill_holes

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")

CONFIGS = pathlib.Path(__file__).resolve().parents[2] / "configs"


def parse(spec, *overrides):
    return parse_config([f"--config={CONFIGS / spec}", *overrides])


def test_real275_trains_on_camera_and_real_at_3_to_1():
    c = parse("real275.py")
    validate_config(c)
    assert (c.data.dataset, c.data.sources, c.data.ratios) == (
        "real275", ("camera25", "real275"), (3, 1)
    )  # fmt: skip
    assert split_batch(c.data.batch_size, c.data.ratios) == (18, 6)  # DPDN's syn_bs / real_bs
    assert c.data.val_split == "test" and c.data.fill_holes == "auto"
    only = parse("real275.py:real_only,runlocal")
    validate_config(only)
    assert only.data.sources == ("real275",) and only.data.batch_size == 4
    assert parse("camera25.py").data.sources == ()  # data.dataset alone
    c = parse("real275.py", "--config.data.roots.camera25=/elsewhere")
    assert c.data.roots.camera25 == "/elsewhere" and c.data.roots.real275 == ""


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("sources", ("camera25", "nope"), "data.sources"),
        ("sources", ("real275", "real275"), "data.sources"),
        ("sources", ("housecat6d", "real275"), "HouseCat6D"),
        ("ratios", (3,), "data.ratios"),
        ("ratios", (3, 0), r"data.ratios\[real275\]"),
        ("fill_holes", "sometimes", "data.fill_holes"),
    ],
)
def test_bad_data_fields_name_the_key(field, value, match):
    c = parse("real275.py")
    c.data[field] = value
    with pytest.raises(ConfigError, match=match):
        validate_config(c)


def test_batch_too_small_for_the_sources_and_unknown_root_key():
    c = parse("real275.py", "--config.data.batch_size=1")
    with pytest.raises(ConfigError, match="batch_size"):
        validate_config(c)
    c = parse("real275.py")
    with c.unlocked():  # (the command line already refuses it: the config is locked)
        c.data.roots.shapenet = ""
    with pytest.raises(ConfigError, match="data.roots"):
        validate_config(c)


def test_split_batch():
    assert split_batch(24, (3, 1)) == (18, 6)
    assert split_batch(40, (3, 1)) == (30, 10)  # AG-Pose's syn_bs / real_bs
    assert split_batch(10, (3, 1)) == (8, 2)  # not divisible: largest remainder
    with pytest.raises(ValueError, match="at least one"):
        split_batch(2, (3, 1, 1))


def test_fill_holes_follows_the_peers_per_source():
    assert [resolve_fill_holes("auto", s) for s in ("procedural", "camera25", "real275")] == [
        False, True, True
    ]  # fmt: skip
    assert resolve_fill_holes("off", "real275") is False
    assert resolve_fill_holes("on", "procedural") is True


@pytest.fixture(scope="module")
def nocs_root(tmp_path_factory):
    """A 640x480 NOCS tree: 3 CAMERA25 train frames, 2 REAL275 train, 1 REAL275 test."""
    root = tmp_path_factory.mktemp("nocs")
    src = ProceduralDataset(split="val", augment=False, max_objects=2, num_model_points=128)
    export_nocs(src, str(root), 3, source="camera", split="train")
    real = dataclasses.replace(src, intrinsics="real275", split="test")
    export_nocs(real, str(root), 2, source="real", split="train")
    export_nocs(real, str(root), 1, source="real", split="test")
    return root


def test_mixed_batches_hold_both_sources_at_the_ratio(nocs_root):
    auto = parse("real275.py:runlocal", f"--config.data.root={nocs_root}")
    model = model_config(auto)
    for source in ("camera25", "real275"):  # "auto": filled, as DPDN / AG-Pose do
        assert make_dataset(auto.data, model, "train", 0, source).fill_holes
    # (the batches below skip the fill: 0.2 s per 640x480 frame)
    c = parse("real275.py:runlocal", f"--config.data.root={nocs_root}",
              "--config.data.fill_holes=off", "--config.data.batch_size=8")  # fmt: skip
    validate_config(c)
    train_iter, make_val = make_iterators(c, model)
    assert isinstance(train_iter, MixedBatchIterator)
    cam, real = train_iter.iterators  # 6 CAMERA25 + 2 REAL275 samples per batch
    assert (cam.batch_size, real.batch_size) == (6, 2)
    assert (cam.dataset.source, real.dataset.source) == ("camera", "real")
    batch = next(train_iter)
    assert batch["points"].shape == (8, model.num_points, 3)
    # the first 6 rows are the CAMERA25 stream's batch, the last 2 the REAL275 stream's
    ref_cam = BatchIterator(cam.dataset, 6, seed=cam.seed)
    ref_real = BatchIterator(real.dataset, 2, seed=real.seed)
    np.testing.assert_array_equal(batch["points"][:6], next(ref_cam)["points"])
    np.testing.assert_array_equal(batch["points"][6:], next(ref_real)["points"])
    # resumable: a fresh iterator set to the state gives the same next batch
    state = train_iter.get_state()
    expected = next(train_iter)
    again, _ = make_iterators(c, model)
    again.set_state(state)
    np.testing.assert_array_equal(next(again)["points"], expected["points"])
    with pytest.raises(ValueError, match="sources"):
        again.set_state(cam.get_state())  # a single-source checkpoint
    val = make_val().dataset  # validation: REAL275 test
    assert (val.source, val.split) == ("real", "test")


def test_real_only_reads_one_source_and_fill_holes_off(nocs_root):
    c = parse("real275.py:real_only,runlocal", f"--config.data.root={nocs_root}",
              "--config.data.fill_holes=off")  # fmt: skip
    train_iter, _ = make_iterators(c, model_config(c))
    assert isinstance(train_iter, BatchIterator)
    assert train_iter.dataset.source == "real" and not train_iter.dataset.fill_holes
    assert next(train_iter)["points"].shape[0] == 4


def test_missing_source_root_fails_when_the_dataset_opens(nocs_root, tmp_path):
    c = parse("real275.py:runlocal", f"--config.data.root={nocs_root}",
              f"--config.data.roots.camera25={tmp_path / 'missing'}")  # fmt: skip
    validate_config(c)  # folders are checked when they are opened, as for data.root
    with pytest.raises(FileNotFoundError, match="missing"):
        make_dataset(c.data, model_config(c), "train", 0, "camera25")
