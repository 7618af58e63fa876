"""User meshes: NOCS normalisation, orientation files, broken meshes (tiny trimesh primitives)."""

import json

import numpy as np
import pytest
import trimesh

from compose_jax.data import CATEGORIES
from compose_jax.data.mesh_dataset import MeshDataset
from compose_jax.data.meshes import (
    MESH_PROBLEMS,
    MeshOptions,
    load_mesh_library,
    parse_orientation,
)

SMALL = dict(image_size=(96, 128), num_points=32, num_model_points=64, augment=False)


def _mug_like():
    """An asymmetric test object in the NOCS frame: a box body (y up) with a block at +x."""
    body = trimesh.creation.box(extents=[0.08, 0.1, 0.08])
    handle = trimesh.creation.box(extents=[0.03, 0.05, 0.01])
    handle.apply_translation([0.06, 0.01, 0.0])
    return trimesh.util.concatenate([body, handle])


def _write(path, mesh, orient=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)
    if orient is not None:
        (path.parent / (path.name.rsplit(".", 1)[0] + ".orient.json")).write_text(
            json.dumps(orient)
        )
    return path


def _same_vertex_sets(a, b, atol=1e-6):
    from scipy.spatial import cKDTree

    va, vb = np.asarray(a.mesh.vertices), np.asarray(b.mesh.vertices)
    assert len(va) == len(vb)
    assert cKDTree(vb).query(va)[0].max() < atol and cKDTree(va).query(vb)[0].max() < atol


def test_normalisation_box_centre_unit_diagonal_labels_and_surface(tmp_path):
    box = trimesh.creation.box(extents=[120.0, 300.0, 60.0])  # millimetres, off-centre
    box.apply_translation([500.0, -40.0, 7.0])
    _write(tmp_path / "can" / "box.stl", box)
    ds = MeshDataset(mesh_root=str(tmp_path), split="val", **SMALL)
    (shape,) = ds.library.shapes
    lo, hi = shape.mesh.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(hi - lo), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        shape.extents, np.array([120, 300, 60]) / np.linalg.norm([120, 300, 60])
    )
    # model points lie on the box surface: one coordinate at +-half extent, none beyond
    pts = ds.model_points(shape)
    assert pts.shape == (64, 3) and pts.dtype == np.float32
    ratio = np.abs(pts) / (shape.extents / 2)
    assert np.all(ratio <= 1 + 1e-5) and np.allclose(ratio.max(1), 1, atol=1e-5)
    # NOCS labels of the rendered pixels sit in the unit cube, inside the normalised box
    frame = ds.frame(0)
    coord = frame.coord[frame.mask > 0]
    assert len(coord) > 50
    assert np.all(np.abs(coord) <= shape.extents / 2 + 1e-4)
    samples, _ = ds.load_item(0)
    assert samples and all(int(s["category"]) == CATEGORIES.index("can") for s in samples)
    for s in samples:  # model_obs = scale R M + t, the same M as the library's
        want = s["scale"] * pts @ s["rotation"].T + s["translation"]
        np.testing.assert_allclose(s["model_obs"], want, atol=1e-5)


def test_orientation_files_give_the_canonical_frame_of_the_unrotated_mesh(tmp_path):
    mug = _mug_like()
    _write(tmp_path / "mug" / "a_canonical.obj", mug)
    r = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3]  # canonical -> file
    rotated = mug.copy()
    rotated.vertices = mug.vertices @ r.T
    _write(tmp_path / "mug" / "b_matrix.obj", rotated, {"rotation": r.T.tolist()})
    # file frame z-up, handle towards -y: canonical y = file z, canonical x = file -y
    zup = mug.copy()
    zup.vertices = np.stack([mug.vertices[:, 2], -mug.vertices[:, 0], mug.vertices[:, 1]], 1)
    _write(tmp_path / "mug" / "c_axes.ply", zup, {"up": "+z", "front": "-y"})
    lib = load_mesh_library(MeshOptions(str(tmp_path)))
    assert lib.skipped == () and len(lib.shapes) == 3
    for shape in lib.shapes[1:]:
        _same_vertex_sets(shape, lib.shapes[0])
    # the handle (part 1) is found at +x in every copy
    for shape in lib.shapes:
        handle = shape.mesh.triangles_center[shape.part_ids == 1]
        assert len(handle) > 0 and np.all(handle[:, 0] > 0.1)


def test_orientation_precedence_sidecar_then_caller_then_folder(tmp_path):
    zup = trimesh.creation.cylinder(radius=0.03, height=0.12)  # axis along file z
    _write(tmp_path / "bottle" / "plain.stl", zup)
    _write(tmp_path / "bottle" / "side.stl", zup, {"up": "+x", "front": "+z"})
    (tmp_path / "bottle" / "orient.json").write_text(json.dumps({"up": "+z", "front": "+x"}))
    tall = 0.12 / np.linalg.norm([0.06, 0.12, 0.06])
    lib = load_mesh_library(MeshOptions(str(tmp_path)))
    by_name = dict(zip(lib.paths, lib.shapes))
    assert np.isclose(by_name["bottle/plain.stl"].extents[1], tall, atol=1e-3)  # folder file
    assert np.isclose(by_name["bottle/side.stl"].extents[0], tall, atol=1e-3)  # sidecar wins
    lib = load_mesh_library(MeshOptions(str(tmp_path), orientation=(("bottle", "nocs"),)))
    by_name = dict(zip(lib.paths, lib.shapes))
    assert np.isclose(by_name["bottle/plain.stl"].extents[2], tall, atol=1e-3)  # caller > folder
    assert np.isclose(by_name["bottle/side.stl"].extents[0], tall, atol=1e-3)  # sidecar > caller


def test_parse_orientation_conventions_and_errors():
    np.testing.assert_allclose(parse_orientation("shapenet") @ [0, 0, -1], [1, 0, 0])
    np.testing.assert_allclose(parse_orientation("shapenet") @ [1, 0, 0], [0, 0, 1])
    np.testing.assert_allclose(parse_orientation("up:+z,front:-x") @ [0, 0, 1], [0, 1, 0])
    np.testing.assert_allclose(parse_orientation({"up": "y", "front": "x"}), np.eye(3))
    with pytest.raises(ValueError, match="proper rotation"):
        parse_orientation({"rotation": np.diag([1.0, 1.0, -1.0]).tolist()})
    with pytest.raises(ValueError, match="must differ in axis"):
        parse_orientation("up:+z,front:-z")
    with pytest.raises(ValueError, match="sidecar.json: expected the keys"):
        parse_orientation({"up": "+y"}, where="sidecar.json")
    with pytest.raises(ValueError, match="axis like"):
        parse_orientation("up:+w,front:+x")


def _broken_folder(root):
    good = trimesh.creation.box(extents=[0.1, 0.2, 0.1])
    _write(root / "can" / "good.stl", good)
    (root / "can" / "unreadable.glb").write_bytes(b"\x00garbage" * 10)
    (root / "can" / "empty.obj").write_text("")
    (root / "can" / "nan.obj").write_text(
        "v nan 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n"
    )
    _write(root / "bowl" / "huge.stl", trimesh.creation.box(extents=[1e5, 2e5, 1e5]))
    _write(root / "bowl" / "tiny.stl", trimesh.creation.box(extents=[1e-5, 2e-5, 1e-5]))
    twin = trimesh.creation.box()
    twin.apply_translation([1.0, 0.0, 0.0])
    _write(root / "bowl" / "twins.obj", trimesh.util.concatenate([trimesh.creation.box(), twin]))
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    _write(root / "mug" / "flat.stl", flat)
    _write(root / "mug" / "mirror.stl", good, {"rotation": np.diag([1.0, 1.0, -1.0]).tolist()})
    return {
        "can/unreadable.glb": "unreadable",
        "can/empty.obj": "no faces",
        "can/nan.obj": "non-finite vertices",
        "bowl/huge.stl": "wrong units",
        "bowl/tiny.stl": "wrong units",
        "bowl/twins.obj": "non-manifold",
        "mug/flat.stl": "degenerate",
        "mug/mirror.stl": "bad orientation",
    }


def test_broken_meshes_are_skipped_and_counted_or_raise_in_strict_mode(tmp_path):
    want = _broken_folder(tmp_path)
    lib = load_mesh_library(MeshOptions(str(tmp_path)))
    assert lib.paths == ("can/good.stl",)
    got = {path: next(p for p in MESH_PROBLEMS if why.startswith(p)) for path, why in lib.skipped}
    assert got == want
    report = lib.report()
    assert report[0].startswith("meshes: 1 used (can 1), 8 skipped (")
    assert "wrong units 2" in report[0] and "non-manifold 1" in report[0]
    assert sum(line.startswith("  skipped ") for line in report) == 8
    for path, reason in want.items():  # strict: the first broken file, named with its reason
        only = tmp_path / "strict" / path
        only.parent.mkdir(parents=True, exist_ok=True)
        only.write_bytes((tmp_path / path).read_bytes())
        side = (tmp_path / path).with_name(
            (tmp_path / path).name.rsplit(".", 1)[0] + ".orient.json"
        )
        if side.exists():
            only.with_name(side.name).write_bytes(side.read_bytes())
        with pytest.raises(ValueError, match=f"{only.name}: {reason}"):
            load_mesh_library(MeshOptions(str(tmp_path / "strict"), strict=True))
        only.unlink()


def test_folder_errors_and_an_empty_library(tmp_path):
    (tmp_path / "mugs").mkdir()
    with pytest.raises(ValueError, match="mugs: not a category folder"):
        load_mesh_library(MeshOptions(str(tmp_path)))
    with pytest.raises(ValueError, match="not a folder"):
        load_mesh_library(MeshOptions(str(tmp_path / "missing")))
    (tmp_path / "mugs").rmdir()
    (tmp_path / "can").mkdir()
    (tmp_path / "can" / "empty.obj").write_text("")
    ds = MeshDataset(mesh_root=str(tmp_path), **SMALL)
    with pytest.raises(ValueError, match="no usable mesh.*no faces"):
        ds.frame(0)
    with pytest.raises(ValueError, match="mesh_root"):
        MeshDataset(**SMALL)


def test_normalised_meshes_are_cached_on_disk_per_file_orientation_and_limits(
    tmp_path, monkeypatch
):
    from compose_jax.data import meshes

    _write(tmp_path / "can" / "good.stl", trimesh.creation.box(extents=[0.1, 0.2, 0.1]))
    (tmp_path / "can" / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    first = load_mesh_library(MeshOptions(str(tmp_path)))
    assert len(list((tmp_path / ".mesh_cache").glob("*.npz"))) == 2
    load_mesh_library.cache_clear()

    def no_parsing(path):
        raise AssertionError(f"{path} parsed again")

    monkeypatch.setattr(meshes, "_read", no_parsing)
    again = load_mesh_library(MeshOptions(str(tmp_path)))  # both from the cache
    assert again.skipped == first.skipped and again.paths == first.paths
    np.testing.assert_array_equal(again.shapes[0].mesh.vertices, first.shapes[0].mesh.vertices)
    assert again.shapes[0].instance_id == first.shapes[0].instance_id
    for changed in (MeshOptions(str(tmp_path), orientation=(("can", "up:+z,front:+x"),)),
                    MeshOptions(str(tmp_path), max_nonmanifold=0.1),
                    MeshOptions(str(tmp_path), cache=False)):  # fmt: skip
        with pytest.raises(AssertionError, match="parsed again"):
            load_mesh_library(changed)
