"""User meshes as a shape source: a folder per category, normalised to the NOCS frame.

Layout (``docs/meshes.md``): ``<root>/<category>/**/<name>.{obj,ply,stl,glb,gltf,off}`` with
``category`` one of ``CATEGORIES``. Each mesh is turned into the canonical frame by a rotation
(file -> canonical, ``canonical = R @ file_point``) taken, most specific first, from

1. a sidecar ``<name>.orient.json`` next to the mesh,
2. a per-category convention given by the caller (``orientation``, e.g. the command line),
3. a folder file ``<root>/<category>/orient.json``,
4. none: the file is taken to be in the NOCS frame already (+y up, front +x).

An orientation is ``{"rotation": 3x3}``, ``{"up": "+z", "front": "-x"}`` (the file axes that
become canonical +y and +x), ``{"convention": "shapenet" | "nocs"}`` or the same as a string
(``"up:+z,front:-x"``, ``"shapenet"``). After the rotation the mesh is centred on its tight
bounding box and scaled to a unit box diagonal, the NOCS normalisation (Wang et al., CVPR 2019;
``hughw19/NOCS_CVPR2019: utils.py load_mesh``); the result is a ``shapes.Shape``, so the scene
generator, renderer and model-point sampler treat it like a procedural shape.

Broken meshes (``MESH_PROBLEMS``) are skipped and counted, or raise ``ValueError`` naming the
file and the reason when ``strict``. Loading is memoised per process (``load_mesh_library``) and
on disk per mesh (``mesh_cache``).
"""

import dataclasses
import functools
import hashlib
import json
import os
from typing import NamedTuple

import numpy as np
import trimesh

from compose_jax.data import mesh_cache
from compose_jax.data._constants import CATEGORIES, MUG_ID
from compose_jax.data.shapes import Shape

MESH_EXTENSIONS = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
ORIENT_SUFFIX = ".orient.json"
FOLDER_ORIENT = "orient.json"
MESH_PROBLEMS = ("unreadable", "no faces", "non-finite vertices", "degenerate", "wrong units",
                 "non-manifold", "bad orientation")  # fmt: skip
"""The reasons a mesh is skipped (the first word(s) of its error line)."""

_AXES = {"x": 0, "y": 1, "z": 2}
# ShapeNetCore v2 -> NOCS: x_nocs = -z, z_nocs = x, y up (CAMERA models are ShapeNet meshes with
# z negated; docs/nocs_frame.md), i.e. the file's -z is the front and +y is up
CONVENTIONS = {"nocs": {"up": "+y", "front": "+x"}, "shapenet": {"up": "+y", "front": "-z"}}


def _axis(text, field):
    t = str(text).strip().lower()
    if len(t) == 1:
        t = "+" + t
    if len(t) != 2 or t[0] not in "+-" or t[1] not in _AXES:
        raise ValueError(f"{field}: expected an axis like '+z' or '-x', got {text!r}")
    v = np.zeros(3)
    v[_AXES[t[1]]] = 1.0 if t[0] == "+" else -1.0
    return v


def parse_orientation(spec, *, where="orientation"):
    """The rotation (3, 3) float64 file -> canonical of an orientation spec.

    Args:
      spec: a dict with ``rotation`` (3x3, rows: the canonical axes in file coordinates), or
        ``up`` and ``front`` (file axes that become +y and +x), or ``convention``; or a string
        ``"up:+z,front:-x"`` / ``"shapenet"`` / ``"nocs"``.
      where: named in errors (the file or flag the spec came from).
    Raises:
      ValueError: unknown keys, a non-rotation matrix (a reflection or not orthonormal), up not
        perpendicular to front.
    """
    if isinstance(spec, str):
        text = spec.strip()
        if text.lower() in CONVENTIONS:
            spec = {"convention": text.lower()}
        else:
            try:
                spec = dict(part.split(":", 1) for part in text.replace(" ", "").split(","))
            except ValueError:
                raise ValueError(
                    f"{where}: expected 'up:<axis>,front:<axis>' or one of {sorted(CONVENTIONS)}, "
                    f"got {text!r}"
                ) from None
    if not isinstance(spec, dict):
        raise ValueError(f"{where}: expected an object or string, got {type(spec).__name__}")
    if "convention" in spec:
        name = str(spec["convention"]).lower()
        if name not in CONVENTIONS or len(spec) > 1:
            raise ValueError(f"{where}: convention: expected one of {sorted(CONVENTIONS)} alone, "
                             f"got {spec!r}")  # fmt: skip
        spec = CONVENTIONS[name]
    if set(spec) == {"rotation"}:
        r = np.asarray(spec["rotation"], np.float64)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)):
            raise ValueError(
                f"{where}: rotation: expected a finite 3x3 matrix, got {spec['rotation']!r}"
            )
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
            raise ValueError(f"{where}: rotation: expected a proper rotation (orthonormal, "
                             f"det +1), got det {np.linalg.det(r):.3f}")  # fmt: skip
        return r
    if set(spec) != {"up", "front"}:
        raise ValueError(f"{where}: expected the keys rotation, or up and front, or convention; "
                         f"got {sorted(spec)}")  # fmt: skip
    up, front = _axis(spec["up"], f"{where}: up"), _axis(spec["front"], f"{where}: front")
    if abs(up @ front) > 0:
        raise ValueError(
            f"{where}: up {spec['up']!r} and front {spec['front']!r} must differ in axis"
        )
    return np.stack([front, up, np.cross(front, up)])


@dataclasses.dataclass(frozen=True)
class MeshOptions:
    """What decides the loaded library (hashable: the per-process cache key).

    Attributes:
      root: the mesh folder (a sub-folder per category).
      orientation: ((category name or "*", spec string), ...) conventions from the caller; they
        override folder ``orient.json`` files and are overridden by sidecars.
      strict: raise on the first broken mesh instead of skipping it.
      size_range: accepted bounding-box diagonal in file units (outside: "wrong units").
      max_nonmanifold: accepted fraction of edges shared by 3 or more faces.
      cache: keep normalised meshes in ``<root>/.mesh_cache`` (``mesh_cache``).
    """

    root: str
    orientation: tuple = ()
    strict: bool = False
    size_range: tuple = (1e-3, 1e4)
    max_nonmanifold: float = 0.05
    cache: bool = True


class MeshLibrary(NamedTuple):
    """Normalised meshes of a folder: ``shapes`` (``Shape``), their files, the skipped files."""

    shapes: tuple  # Shape per usable mesh, sorted by (category, path)
    paths: tuple  # source file of each shape (relative to root)
    rotations: tuple  # (3, 3) file -> canonical rotation used for each shape
    skipped: tuple  # (relative path, reason) per broken mesh

    def by_category(self):
        """{category id: [indices into shapes]} for the categories that have meshes."""
        out = {}
        for i, s in enumerate(self.shapes):
            out.setdefault(s.category, []).append(i)
        return out

    def report(self):
        """Lines summarising the usable meshes per category and the skipped ones with reasons."""
        counts = ", ".join(
            f"{CATEGORIES[c]} {len(v)}" for c, v in sorted(self.by_category().items())
        )
        lines = [
            f"meshes: {len(self.shapes)} used ({counts or 'none'}), {len(self.skipped)} skipped"
        ]
        reasons = {}
        for _, why in self.skipped:
            key = next((p for p in MESH_PROBLEMS if why.startswith(p)), why)
            reasons[key] = reasons.get(key, 0) + 1
        if reasons:
            lines[0] += " (" + ", ".join(f"{k} {n}" for k, n in sorted(reasons.items())) + ")"
        lines += [f"  skipped {path}: {why}" for path, why in self.skipped]
        return lines


class BrokenMesh(ValueError):
    """A mesh that cannot be used; the message starts with one of ``MESH_PROBLEMS``."""


def _read(path):
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for bad files
        raise BrokenMesh(f"unreadable ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(getattr(loaded, "faces", ())) == 0:
        raise BrokenMesh("no faces (empty file or a point cloud)")
    return loaded


def check_mesh(mesh, options):
    """Clean (merge vertices, drop degenerate faces) and validate a file-frame mesh.

    Returns:
      the cleaned ``trimesh.Trimesh``.
    Raises:
      BrokenMesh: with the reason (``MESH_PROBLEMS``).
    """
    v = np.asarray(mesh.vertices, np.float64)
    if not np.all(np.isfinite(v)):
        raise BrokenMesh(f"non-finite vertices ({int(np.sum(~np.isfinite(v).all(1)))} NaN / inf)")
    mesh = trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0 or mesh.area <= 0:
        raise BrokenMesh("degenerate (no face with positive area)")
    diag = float(np.linalg.norm(mesh.extents))
    lo, hi = options.size_range
    if not lo <= diag <= hi:
        raise BrokenMesh(f"wrong units (bounding-box diagonal {diag:.3g}, expected {lo:g}..{hi:g})")
    if np.min(mesh.extents) < 1e-6 * diag:
        raise BrokenMesh(f"degenerate (flat: extents {np.round(mesh.extents, 6).tolist()})")
    edges = np.sort(mesh.edges, axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    frac = float(np.mean(uses > 2))
    if frac > options.max_nonmanifold:
        raise BrokenMesh(
            f"non-manifold ({100 * frac:.1f}% of edges are shared by 3 or more faces: overlapping "
            f"or internal surfaces put model points inside the object; at most "
            f"{100 * options.max_nonmanifold:g}% accepted)"
        )
    return mesh


def mug_handle_faces(mesh):
    """Part ids (F,) int8 of a canonical mug: 1 for faces beyond the cup body towards +x.

    The cup is taken as a solid of revolution about a vertical axis whose radius is half the
    z extent (the handle is thin in z); the axis sits that radius in from the -x side of the box.
    """
    lo, hi = mesh.bounds
    radius = 0.5 * (hi[2] - lo[2])
    axis_x = lo[0] + radius
    return (mesh.triangles_center[:, 0] > axis_x + 1.05 * radius).astype(np.int8)


def normalise(mesh, rotation, category, instance_id):
    """Rotate a cleaned file-frame mesh into the canonical frame, centre it on its box, scale
    it to a unit box diagonal; returns a ``Shape`` (mug handles get part id 1)."""
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices) @ np.asarray(rotation).T, mesh.faces,
                           process=False)  # fmt: skip
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / np.linalg.norm(hi - lo))
    parts = mug_handle_faces(mesh) if category == MUG_ID else np.zeros(len(mesh.faces), np.int8)
    return Shape(mesh, parts, int(category), int(instance_id), mesh.extents.copy())


def _json(path):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable orientation file ({e})") from None


def _rotation_for(path, category, options, folder_spec):
    side = path[: -len(os.path.splitext(path)[1])] + ORIENT_SUFFIX
    if os.path.isfile(side):
        return parse_orientation(_json(side), where=side)
    given = dict(options.orientation)
    for key in (CATEGORIES[category], "*"):
        if key in given:
            return parse_orientation(given[key], where=f"orientation {key}={given[key]}")
    if folder_spec is not None:
        return parse_orientation(folder_spec[1], where=folder_spec[0])
    return np.eye(3)


def mesh_files(root):
    """[(category id, absolute path)] of the mesh files under ``root``, sorted.

    Raises:
      ValueError: ``root`` missing, or a non-hidden sub-folder that is not a category name.
    """
    if not os.path.isdir(root):
        raise ValueError(f"meshes: {root}: not a folder")
    out = []
    for name in sorted(os.listdir(root)):
        full = os.path.join(root, name)
        if name.startswith(".") or not os.path.isdir(full):
            continue
        if name not in CATEGORIES:
            raise ValueError(f"meshes: {full}: not a category folder (expected {CATEGORIES})")
        for d, subdirs, files in sorted(os.walk(full)):
            subdirs.sort()
            out += [(CATEGORIES.index(name), os.path.join(d, f)) for f in sorted(files)
                    if f.lower().endswith(MESH_EXTENSIONS)]  # fmt: skip
    return out


def _load_one(path, category, rotation, options):
    """The normalised ``Shape`` of one file (through the on-disk cache); raises BrokenMesh."""
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read())
    instance_id = int.from_bytes(digest.digest()[:4], "little") >> 1
    key = mesh_cache.cache_key(digest.hexdigest(), rotation, options)
    hit = mesh_cache.read_entry(options.root, key) if options.cache else None
    if isinstance(hit, str):
        raise BrokenMesh(hit)
    if hit is not None:
        mesh = trimesh.Trimesh(hit[0], hit[1], process=False)
        return Shape(mesh, hit[2].astype(np.int8), int(category), instance_id, mesh.extents.copy())
    try:
        shape = normalise(check_mesh(_read(path), options), rotation, category, instance_id)
    except BrokenMesh as e:
        if options.cache:
            mesh_cache.write_entry(options.root, key, reason=str(e))
        raise
    if options.cache:
        mesh_cache.write_entry(options.root, key, shape=shape)
    return shape


@functools.lru_cache(maxsize=8)
def load_mesh_library(options):
    """Load, validate and normalise every mesh under ``options.root`` (memoised per process).

    Args:
      options: ``MeshOptions``.
    Returns:
      ``MeshLibrary``. A shape's ``instance_id`` is taken from the file's sha256, so it names the
      same mesh (and the same model-point draw) on every machine.
    Raises:
      ValueError: a bad folder or orientation file; with ``strict``, the first broken mesh
        (``"<file>: <reason>"``).
    """
    shapes, paths, rotations, skipped = [], [], [], []
    folder_specs = {}
    for category, path in mesh_files(options.root):
        rel = os.path.relpath(path, options.root)
        if category not in folder_specs:
            f = os.path.join(options.root, CATEGORIES[category], FOLDER_ORIENT)
            folder_specs[category] = (f, _json(f)) if os.path.isfile(f) else None
        try:
            try:
                rotation = _rotation_for(path, category, options, folder_specs[category])
            except ValueError as e:
                raise BrokenMesh(f"bad orientation ({e})") from None
            shape = _load_one(path, category, rotation, options)
        except BrokenMesh as e:
            if options.strict:
                raise ValueError(f"{path}: {e}") from None
            skipped.append((rel, str(e)))
            continue
        shapes.append(shape)
        paths.append(rel)
        rotations.append(rotation)
    return MeshLibrary(tuple(shapes), tuple(paths), tuple(rotations), tuple(skipped))


@dataclasses.dataclass(frozen=True)
class MeshSource:
    """A scene shape source (``scenes.make_scene(shape_source=...)``) drawing library meshes:
    per object a category uniformly among those with meshes, then one of its meshes uniformly.
    Pickles as its options; the library is loaded in each process on first use."""

    options: MeshOptions

    @property
    def library(self):
        return load_mesh_library(self.options)

    def __call__(self, rng, n):
        groups = self.library.by_category()
        if not groups:
            lines = self.library.report()
            raise ValueError(f"meshes: {self.options.root}: no usable mesh; " + "; ".join(lines))
        cats = sorted(groups)
        out = []
        for c in rng.choice(cats, int(n)):
            members = groups[int(c)]
            out.append(self.library.shapes[members[int(rng.integers(len(members)))]])
        return out
