"""HouseCat6D reader on a small tree written in its layout from procedural frames."""

import os
import pickle

import numpy as np
import pytest

from compose_jax.data import HOUSECAT_CATEGORIES, ProceduralDataset
from compose_jax.data.housecat import HouseCat6DDataset
from compose_jax.data.nocs_io import write_png

# NOCS category -> HouseCat6D class id (1-based): bottle, cup, box, can, box, cup
_TO_HOUSECAT = {0: 2, 1: 4, 2: 1, 3: 3, 4: 1, 5: 4}


def _write_scene(root, scene, ds, frames):
    d = os.path.join(root, scene)
    fx, fy, cx, cy = ds.k
    np.savetxt(
        os.path.join(os.makedirs(d, exist_ok=True) or d, "intrinsics.txt"),
        [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
    )
    meta = {}
    for n in frames:
        fr = ds.frame(n, with_color=True)
        name = f"{n:06d}"
        write_png(os.path.join(d, "rgb", name + ".png"), fr.color)
        write_png(
            os.path.join(d, "depth", name + ".png"), np.round(fr.depth * 1000).astype(np.uint16)
        )
        ids = [100 * n + i.mask_id for i in fr.instances]
        inst = np.zeros(fr.mask.shape, np.uint8)
        for i, iid in zip(fr.instances, ids):
            inst[fr.mask == i.mask_id] = iid % 256
        write_png(os.path.join(d, "instance", name + ".png"), np.repeat(inst[..., None], 3, -1))
        labels = {
            "class_ids": np.array([_TO_HOUSECAT[i.category] for i in fr.instances]),
            "instance_ids": [iid % 256 for iid in ids],
            "rotations": np.array([i.rotation for i in fr.instances]),
            "translations": np.array([i.translation for i in fr.instances]),
            "gt_scales": np.array([i.size for i in fr.instances]),
            "bboxes": np.zeros((len(ids), 4)),
        }
        os.makedirs(os.path.join(d, "labels"), exist_ok=True)
        with open(os.path.join(d, "labels", name + "_label.pkl"), "wb") as f:
            pickle.dump(labels, f)
        for i, iid in zip(fr.instances, ids):
            cls = HOUSECAT_CATEGORIES[_TO_HOUSECAT[i.category] - 1]
            model = f"{cls}-proc{n}_{i.mask_id}"
            meta[iid % 256] = (_TO_HOUSECAT[i.category], model)
            mesh = i.shape.mesh.copy()
            mesh.apply_scale(i.scale)  # metric mesh, centred
            os.makedirs(os.path.join(root, "obj_models_small_size_final", cls), exist_ok=True)
            mesh.export(os.path.join(root, "obj_models_small_size_final", cls, model + ".obj"))
    with open(os.path.join(d, "meta.txt"), "w") as f:
        f.writelines(f"{k} {c} {m}\n" for k, (c, m) in sorted(meta.items()))


@pytest.fixture(scope="module")
def housecat_root(tmp_path_factory, small):
    root = str(tmp_path_factory.mktemp("housecat"))
    ds = ProceduralDataset(split="test", augment=False, depth_noise=False, **small)
    _write_scene(root, "test_scene1", ds, [0, 1])
    _write_scene(root, "test_scene2", ds, [2])
    return root, ds


def test_reader_recovers_poses_and_models(housecat_root, small):
    root, ds = housecat_root
    reader = HouseCat6DDataset(
        root,
        split="test",
        image_size=(120, 160),
        num_points=64,
        num_model_points=128,
        crop_size=32,
        with_rgb=True,
    )
    assert reader.num_items == 3
    for n in range(3):
        got, _ = reader.load_item(n)
        gen, _ = ds.load_item(n)
        assert len(got) == len(gen)
        for r, g in zip(got, gen):
            assert int(r["category"]) == _TO_HOUSECAT[int(g["category"])] - 1
            np.testing.assert_allclose(r["rotation"], g["rotation"], atol=1e-6)
            np.testing.assert_allclose(r["size"], g["size"], rtol=1e-6)
            # ‖s‖ R M + t from the metric mesh lands on the observed points
            d = np.linalg.norm(r["points"][:, None] - r["model_obs"][None], axis=-1).min(1)
            assert np.median(d) < 0.1 * float(r["scale"])
            assert r["rgb"].shape == (32, 32, 3)


def test_missing_parts_are_reported(housecat_root, tmp_path):
    root, _ = housecat_root
    with pytest.raises(FileNotFoundError, match="scene"):
        HouseCat6DDataset(str(tmp_path), split="test")
    reader = HouseCat6DDataset(root, split="test", image_size=(100, 160))
    with pytest.raises(ValueError, match="expected a depth image of size"):
        reader.load_item(0)
    with pytest.raises(ValueError, match="split"):
        HouseCat6DDataset(root, split="dev")


def _broken_copy(housecat_root, tmp_path):
    import shutil

    root = tmp_path / "hc"
    shutil.copytree(housecat_root[0], root)
    return root, root / "test_scene1"


def _reader(root, **kw):
    args = dict(split="test", image_size=(120, 160), num_points=64, num_model_points=128)
    return HouseCat6DDataset(str(root), crop_size=32, **(args | kw))


def _edit(path, **changes):
    labels = pickle.loads(path.read_bytes())
    for key, fn in changes.items():
        labels[key] = fn(labels[key])
    path.write_bytes(pickle.dumps(labels))


def test_invalid_class_ids_name_id_file_and_range(housecat_root, tmp_path):
    root, scene = _broken_copy(housecat_root, tmp_path)
    _edit(scene / "labels" / "000000_label.pkl", class_ids=lambda x: np.r_[0, 11, x[2:]][: len(x)])
    _edit(scene / "labels" / "000001_label.pkl", class_ids=lambda x: np.full(len(x), 1.5))
    with pytest.raises(ValueError, match=r"000000_label.pkl: class_ids: .*\[0(, 11)?\].*1\.\.10"):
        _reader(root, on_error="raise").load_item(0)
    with pytest.raises(ValueError, match=r"000001_label.pkl: class_ids: class id 1\.5"):
        _reader(root, on_error="raise").load_item(1)
    skipping = _reader(root, on_error="skip")
    assert skipping.load_item(0) == ([], 1) and skipping.load_item(1) == ([], 1)
    assert skipping.load_item(2)[0]


@pytest.mark.parametrize("key", ["translations", "rotations", "gt_scales"])
def test_non_finite_pose_is_skipped_or_a_clear_error(housecat_root, tmp_path, key):
    root, scene = _broken_copy(housecat_root, tmp_path)

    def poison(x):
        x = np.array(x, np.float64)
        x.reshape(-1)[0] = np.nan
        return x

    _edit(scene / "labels" / "000000_label.pkl", **{key: poison})
    with pytest.raises(ValueError, match=rf"000000_label.pkl: {key}: non-finite"):
        _reader(root, on_error="raise").load_item(0)
    assert _reader(root, on_error="skip").load_item(0) == ([], 1)


def test_text_parse_errors_name_file_and_line(housecat_root, tmp_path):
    root, scene = _broken_copy(housecat_root, tmp_path)
    k = (scene / "intrinsics.txt").read_text().splitlines()
    (scene / "intrinsics.txt").write_text("\n".join([k[0], k[1].replace(k[1].split()[0], "x")]))
    with pytest.raises(ValueError, match=r"intrinsics.txt:2: .*'x'"):
        _reader(root, on_error="raise").load_item(0)
    (scene / "intrinsics.txt").write_text("\n".join(k[:2]))
    with pytest.raises(ValueError, match=r"intrinsics.txt: expected a 3x3"):
        _reader(root, on_error="raise").load_item(0)
    (scene / "intrinsics.txt").write_text("\n".join(k))
    meta = (scene / "meta.txt").read_text().splitlines()
    (scene / "meta.txt").write_text("\n".join([meta[0], "7 x model"]))
    with pytest.raises(ValueError, match=r"meta.txt:2: .*'x'"):
        _reader(root, on_error="raise").load_item(0)
    (scene / "meta.txt").write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(ValueError, match=r"meta.txt: not a UTF-8 text file"):
        _reader(root, on_error="raise").load_item(0)
    assert _reader(root, on_error="skip").load_item(0) == ([], 1)
