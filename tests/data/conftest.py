"""Shared small-size fixtures for the data tests (tiny images, few points)."""

import pytest

from compose_jax.data import ProceduralDataset
from compose_jax.data.nocs_writer import export_camera25

SMALL = dict(image_size=(120, 160), num_points=64, num_model_points=128, crop_size=32)


@pytest.fixture(scope="session")
def small_val():
    """Un-augmented validation frames with colour."""
    return ProceduralDataset(split="val", with_rgb=True, augment=False, **SMALL)


@pytest.fixture(scope="session")
def camera_root(tmp_path_factory, small_val):
    """Six procedural frames exported in the CAMERA25 layout (with detections)."""
    root = tmp_path_factory.mktemp("camera25")
    export_camera25(small_val, str(root), 6, split="val", frames_per_scene=4, with_detections=True)
    return root


@pytest.fixture(scope="session")
def small():
    """Small image / point settings shared by the data tests."""
    return dict(SMALL)
