import os
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from nbv.app import CONF_DIR

os.environ.setdefault("NBV_TRACKING", "off")  # tests that check tracking switch it on themselves


def make_cfg(*overrides: str):
    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        return compose("config", overrides=list(overrides))


@pytest.fixture
def cfg_factory():
    return make_cfg


def sphere_mesh(radius=0.1, resolution=60):
    import open3d as o3d

    from nbv.geometry.mesh import CleanMesh

    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution)
    v = np.asarray(m.vertices)
    return CleanMesh(v, np.asarray(m.triangles), True, 0, 0, np.zeros(3))


def box_mesh(size=(0.1, 0.1, 0.1)):
    import open3d as o3d

    from nbv.geometry.mesh import CleanMesh

    m = o3d.geometry.TriangleMesh.create_box(*size)
    v = np.asarray(m.vertices) - np.asarray(size) / 2
    return CleanMesh(v, np.asarray(m.triangles), True, 0, 0, np.zeros(3))


@pytest.fixture
def repo() -> Path:
    return Path(__file__).resolve().parent.parent


def class_fields(labels, seed: int = 0) -> dict:
    """Per-class candidate arrays (schema nbv-shard/2) consistent with ``labels``: the label is
    the valid candidate of largest gain."""
    from nbv import NUM_CLASSES

    labels = np.asarray(labels, np.int64)
    rng = np.random.default_rng(seed)
    n = len(labels)
    gain = rng.random((n, NUM_CLASSES)) * 0.1
    valid = rng.random((n, NUM_CLASSES)) < 0.5
    ok = (labels >= 0) & (labels < NUM_CLASSES)       # (bad-label tests pass labels out of range)
    valid[np.arange(n)[ok], labels[ok]] = True
    gain[np.arange(n)[ok], labels[ok]] = 0.2
    return {"class_gain": gain, "class_overlap": rng.random((n, NUM_CLASSES)),
            "class_keypoints": rng.integers(0, 20, (n, NUM_CLASSES)), "class_valid": valid}
