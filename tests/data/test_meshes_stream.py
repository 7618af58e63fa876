"""Meshes in the training stream (mixed with procedural shapes by ratio) and bin/make_dataset
--meshes end to end (shards, preview sheet, strict errors). Tiny trimesh primitives, no network."""

import pathlib

import numpy as np
import pytest
import trimesh
from PIL import Image

from compose_jax.data import BATCH_KEYS, CATEGORIES, ShardDataset
from compose_jax.data.mesh_dataset import MeshDataset, open_mesh_source
from compose_jax.data.mesh_preview import VIEWS
from compose_jax.data.mixture import MixedBatchIterator

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")

CONFIGS = pathlib.Path(__file__).resolve().parents[2] / "configs"
LAPTOP = CATEGORIES.index("laptop")


def _laptop(depth, lid):
    base = trimesh.creation.box(extents=[depth, 0.02, 0.3])
    screen = trimesh.creation.box(extents=[0.015, lid, 0.3])
    screen.apply_translation([-depth / 2, lid / 2, 0.0])
    return trimesh.util.concatenate([base, screen])


@pytest.fixture(scope="module")
def mesh_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("meshes")
    (root / "laptop").mkdir()
    _laptop(0.22, 0.2).export(root / "laptop" / "a.obj")
    _laptop(0.25, 0.17).export(root / "laptop" / "b.stl")
    return root


def _config(mesh_root, **data):
    from _config_flags import parse_config

    c = parse_config([f"--config={CONFIGS / 'default.py'}:runlocal"])
    c.data.roots.meshes = str(mesh_root)
    for key, value in data.items():
        setattr(c.data, key, value)
    return c


def _is_mesh_sample(model_points, library_points):
    return any(np.allclose(model_points, p) for p in library_points)


def test_mixed_stream_holds_both_sources_at_the_ratio_in_every_batch(mesh_root):
    from compose_jax.train import model_config
    from compose_jax.train.config import validate_config
    from compose_jax.train.data import make_iterators

    c = _config(mesh_root, sources=("procedural", "meshes"), ratios=(3, 1), batch_size=8,
                num_workers=0, max_objects=2)  # fmt: skip
    validate_config(c)
    model = model_config(c)
    train_iter, _ = make_iterators(c, model)
    assert isinstance(train_iter, MixedBatchIterator)
    proc, meshes = train_iter.iterators
    assert (proc.batch_size, meshes.batch_size) == (6, 2)
    assert isinstance(meshes.dataset, MeshDataset) and meshes.dataset.augment is None
    lib = meshes.dataset.library
    library_points = [meshes.dataset.model_points(s) for s in lib.shapes]
    for _ in range(2):
        batch = next(train_iter)
        assert list(batch) == list(BATCH_KEYS)
        assert batch["points"].shape == (8, model.num_points, 3)
        assert batch["points"].dtype == np.float32 and batch["bbox"].dtype == np.int32
        assert batch["category"].dtype == np.int32 and batch["handle_visible"].dtype == np.bool_
        assert all(np.all(np.isfinite(batch[k])) for k in ("points", "model_obs", "rotation"))
        r = batch["rotation"]
        np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape),
                                   atol=1e-4)  # fmt: skip
        np.testing.assert_allclose(np.linalg.norm(batch["size"], axis=1), batch["scale"], rtol=1e-4)
        # rows 6, 7: the mesh stream (laptops, the library's model points); rows 0-5 procedural
        assert np.all(batch["category"][6:] == LAPTOP)
        assert all(_is_mesh_sample(m, library_points) for m in batch["model_points"][6:])
        assert not any(_is_mesh_sample(m, library_points) for m in batch["model_points"][:6])


def test_meshes_as_the_dataset_and_a_missing_root(mesh_root):
    from compose_jax.train import model_config
    from compose_jax.train.data import make_dataset

    c = _config(mesh_root, dataset="meshes")
    val = make_dataset(c.data, model_config(c), "val", 0)
    assert isinstance(val, MeshDataset) and val.num_items == c.data.val_frames
    samples, _ = val.load_item(0)
    assert samples and all(int(s["category"]) == LAPTOP for s in samples)
    c.data.roots.meshes = ""
    with pytest.raises(ValueError, match="roots.meshes"):
        make_dataset(c.data, model_config(c), "train", 0)


TINY = ["--height", "96", "--width", "128", "--num_points", "32", "--num_model_points", "64",
        "--workers", "0"]  # fmt: skip


def test_make_dataset_meshes_writes_shards_and_a_preview(mesh_root, tmp_path, capsys):
    from compose_jax.cli.make_dataset import main

    out, png = tmp_path / "shards", tmp_path / "preview.png"
    argv = ["--meshes", str(mesh_root), "--out", str(out), "--num_frames", "2",
            "--frames_per_shard", "1", "--preview", str(png)]  # fmt: skip
    assert main(argv + TINY) == 0
    printed = capsys.readouterr().out
    assert "meshes: 2 used (laptop 2), 0 skipped" in printed and "preview: 2 meshes" in printed
    shards = ShardDataset(out)
    assert shards.num_items > 0 and len(shards.index["shard_sizes"]) == 2
    assert shards.index["dataset"]["mesh_root"] == str(mesh_root)
    sample = shards.load_item(0)[0][0]
    assert sample["points"].shape == (32, 3) and int(sample["category"]) == LAPTOP
    img = Image.open(png)
    assert img.size == (220 + 160 * len(VIEWS), 18 + 160 * 2)
    pixels = np.asarray(img.convert("RGB"))[18:, 220:]
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50  # rendered, not blank
    # the shards serve as the `meshes` training source when their settings match the run's
    assert isinstance(open_mesh_source(str(out), num_points=32, split="train"), ShardDataset)
    with pytest.raises(ValueError, match="num_points=32, this run needs 1024"):
        open_mesh_source(str(out), num_points=1024)


def test_make_dataset_meshes_strict_and_report(mesh_root, tmp_path, capsys):
    import shutil

    from compose_jax.cli.make_dataset import main

    root = tmp_path / "m"
    shutil.copytree(mesh_root, root)
    (root / "laptop" / "broken.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert main(["--meshes", str(root), "--preview", str(tmp_path / "p.png"), "--strict"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "broken.obj: non-finite vertices" in err[0]
    assert (
        main(["--meshes", str(root), "--out", str(tmp_path / "s"), "--num_frames", "1"] + TINY) == 0
    )
    out = capsys.readouterr().out.splitlines()
    assert out[-2].startswith("meshes: 2 used (laptop 2), 1 skipped (non-finite vertices 1)")
    assert out[-1].startswith("  skipped laptop/broken.obj: non-finite vertices")
    assert main(["--meshes", str(root), "--orient", "lap=shapenet", "--preview", "x.png"]) == 2
    assert "unknown category 'lap'" in capsys.readouterr().err
