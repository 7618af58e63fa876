"""Frames of user meshes (``meshes``) in the procedural scene, camera and sensor model.

``MeshDataset`` is a ``ProceduralDataset`` whose scenes draw their objects from a mesh folder
(``meshes.MeshSource``) instead of the parametric families; everything else (layout, metric
scales, camera, ray casting, depth noise, sampling, OccAug, augmentation, determinism) is the
procedural pipeline's, so the samples follow the same batch table (docs/CONTRACTS.md).
"""

import dataclasses
import functools
import os

from compose_jax.data.meshes import MeshOptions, MeshSource, load_mesh_library
from compose_jax.data.procedural import ProceduralDataset
from compose_jax.data.shapes import sample_model_points
from compose_jax.data.shards import ShardDataset


@functools.lru_cache(maxsize=4096)
def _cached_mesh_points(options, index, num_points):
    """Model points of library shape ``index`` (SPD's recipe, ``shapes.sample_model_points``)."""
    return sample_model_points(load_mesh_library(options).shapes[index], num_points)


@dataclasses.dataclass(frozen=True)
class MeshDataset(ProceduralDataset):
    """Procedural scenes whose objects are the meshes of ``mesh_root`` (docs/meshes.md).

    Attributes (besides ``ProceduralDataset``'s; ``num_shapes`` is unused):
      mesh_root: folder with a sub-folder per category of mesh files.
      orientation: ((category or "*", spec), ...) per-category conventions, e.g.
        ``(("mug", "up:+z,front:-x"),)`` (``meshes.parse_orientation``).
      strict: a broken mesh raises instead of being skipped and counted.
      size_range / max_nonmanifold: the broken-mesh limits (``meshes.MeshOptions``).
      cache: keep normalised meshes in ``<mesh_root>/.mesh_cache`` (``mesh_cache``).
    """

    mesh_root: str = ""
    # the loading options (``options``) default to MeshOptions' own: one place for the limits
    orientation: tuple = MeshOptions.orientation
    strict: bool = MeshOptions.strict
    size_range: tuple = MeshOptions.size_range
    max_nonmanifold: float = MeshOptions.max_nonmanifold
    cache: bool = MeshOptions.cache

    def __post_init__(self):
        super().__post_init__()
        if not self.mesh_root:
            raise ValueError("mesh_root: expected the mesh folder, got an empty path")
        if getattr(self, "input_cloud", "partial") != "partial":
            raise ValueError("input_cloud: meshes give partial clouds only, got "
                             f"{self.input_cloud!r}")  # fmt: skip
        object.__setattr__(self, "orientation", tuple(tuple(p) for p in self.orientation))
        object.__setattr__(self, "size_range", tuple(float(x) for x in self.size_range))

    @property
    def options(self):
        return MeshOptions(str(self.mesh_root), self.orientation, bool(self.strict),
                           self.size_range, float(self.max_nonmanifold), bool(self.cache))  # fmt: skip

    @property
    def library(self):
        """The loaded ``meshes.MeshLibrary`` (memoised per process)."""
        return load_mesh_library(self.options)

    def shape_source(self):
        return MeshSource(self.options)

    def model_points(self, shape):
        index = next(i for i, s in enumerate(self.library.shapes) if s is shape)
        return _cached_mesh_points(self.options, index, self.num_model_points)


def open_mesh_source(root, **kwargs):
    """The ``meshes`` training source at ``root``: pre-rendered shards (``root/index.json``, from
    ``bin/make_dataset --meshes``) or a mesh folder rendered on the fly (``MeshDataset``).

    Args:
      root: the shard folder or the mesh folder (``config.data.roots.meshes``).
      kwargs: ``MeshDataset`` fields (split, seed, num_points, crop_size, with_rgb, augment, ...);
        for shards only ``augment`` (default: split == "train") and ``seed`` are used, and the
        shards' point count, crop size and colour must match ``num_points``, ``crop_size`` and
        ``with_rgb``.
    Raises:
      ValueError: an empty root, or shards made with other point / crop / colour settings.
    """
    if not root:
        raise ValueError(
            "config.data.roots.meshes: expected the mesh (or mesh shard) folder, got ''"
        )
    if not os.path.isfile(os.path.join(root, "index.json")):
        return MeshDataset(mesh_root=root, **kwargs)
    augment = kwargs.get("augment")
    augment = kwargs.get("split", "train") == "train" if augment is None else augment
    shards = ShardDataset(root, augment=augment, seed=kwargs.get("seed", 0))
    made = shards.index.get("dataset") or {}
    for key in ("num_points", "crop_size", "with_rgb"):
        if key in kwargs and key in made and made[key] != kwargs[key]:
            raise ValueError(f"{root}/index.json: the shards have {key}={made[key]!r}, this run "
                             f"needs {kwargs[key]!r} (re-run bin/make_dataset --meshes)")  # fmt: skip
    return shards
