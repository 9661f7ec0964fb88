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
