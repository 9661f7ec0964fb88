"""Mesh formats, cleaning, canonical frame and bad meshes."""

import numpy as np
import open3d as o3d
import pytest

from nbv.io import NBVError
from nbv.geometry.mesh import list_mesh_dir, load_mesh, resolve_object, sample_surface


def write_box(path, size=0.1, offset=(1.0, 2.0, 3.0), extra_sliver=False):
    m = o3d.geometry.TriangleMesh.create_box(size, size, size)
    m.translate(offset)
    if extra_sliver:  # a tiny loose component of 2 faces
        s = o3d.geometry.TriangleMesh()
        s.vertices = o3d.utility.Vector3dVector(np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]]) + offset + 0.3)
        s.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 1, 3]]))
        m += s
    m.compute_vertex_normals()
    assert o3d.io.write_triangle_mesh(str(path), m)
    return path


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "off"])
def test_formats_clean_and_centre(tmp_path, ext):
    m = load_mesh(write_box(tmp_path / f"box.{ext}", extra_sliver=True))
    np.testing.assert_allclose(m.vertices.min(0), -0.05, atol=1e-6)
    np.testing.assert_allclose(m.vertices.max(0), 0.05, atol=1e-6)
    np.testing.assert_allclose(m.offset, [-1.05, -2.05, -3.05], atol=1e-6)
    assert m.watertight and m.removed_components == 1
    assert len(m.vertices) == 8 and len(m.triangles) == 12   # STL duplicates merged
    assert m.area() == pytest.approx(0.06, rel=1e-5)   # float32 formats


def test_watertight_check_can_be_skipped_without_changing_the_mesh(tmp_path):
    box = write_box(tmp_path / "box.ply")
    open_box = tmp_path / "open.ply"
    m = o3d.io.read_triangle_mesh(str(box))
    m.triangles = o3d.utility.Vector3iVector(np.asarray(m.triangles)[:-1])   # one face missing
    assert o3d.io.write_triangle_mesh(str(open_box), m)
    assert load_mesh(box).watertight is True and load_mesh(open_box).watertight is False
    for p in (box, open_box):
        full, fast = load_mesh(p), load_mesh(p, watertight=False)
        assert fast.watertight is None
        np.testing.assert_array_equal(full.vertices, fast.vertices)
        np.testing.assert_array_equal(full.triangles, fast.triangles)
        np.testing.assert_array_equal(full.offset, fast.offset)


def test_surface_sample_is_dense_and_deterministic(tmp_path):
    m = load_mesh(write_box(tmp_path / "b.ply"))
    a, b = sample_surface(m, 0.0025, seed=1), sample_surface(m, 0.0025, seed=1)
    np.testing.assert_array_equal(a, b)
    assert np.abs(np.abs(a).max(1) - 0.05).max() < 1e-6     # on the faces
    from scipy.spatial import cKDTree

    probe = np.random.default_rng(0).uniform(-0.05, 0.05, (500, 3))
    probe[:, 2] = 0.05                                       # points on the top face
    d, _ = cKDTree(a).query(probe)
    assert d.max() < 0.0025 * 1.8                            # spacing below the voxel size


def test_ycb_objects_are_found_without_download():
    p = resolve_object("006_mustard_bottle", "ycb", None)
    assert p.name == "006_mustard_bottle.stl" and p.is_file()
    m = load_mesh(p)
    assert 0.15 < m.extent.max() < 0.25                      # metres


def bad(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("make,match", [
    (lambda d: d / "missing.obj", "file not found"),
    (lambda d: bad(d, "empty.obj", ""), "file is empty"),
    (lambda d: bad(d, "junk.obj", "this is not a mesh\n"), "no triangles"),
    (lambda d: bad(d, "nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n"), "NaN"),
    (lambda d: bad(d, "flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n"), "degenerate|zero"),
    (lambda d: write_box(d / "mm.ply", size=100.0), "absurd scale"),
    (lambda d: write_box(d / "tiny.ply", size=0.001), "absurd scale"),
    (lambda d: bad(d, "x.fbx", "x"), "unsupported format"),
])
def test_bad_meshes_name_the_file(tmp_path, make, match):
    path = make(tmp_path)
    with pytest.raises(NBVError, match=match) as e:
        load_mesh(path)
    assert str(path) in str(e.value)


def test_unknown_object_and_empty_folder(tmp_path):
    with pytest.raises(NBVError, match="not a YCB object"):
        resolve_object("999_teapot", "ycb", None)
    with pytest.raises(NBVError, match="no mesh files"):
        list_mesh_dir(tmp_path)
    with pytest.raises(NBVError, match="not a valid object name"):
        resolve_object("../etc/passwd", "ycb", None)


def test_open3d_loads_without_its_plotly_viewer():
    """nbv imports Open3D without Dash/Plotly (~1 s a job); ray casting still works and the
    viewer's functions raise."""
    import subprocess
    import sys

    code = ("import sys; from nbv.geometry.mesh import o3d; o = o3d(); "
            "s = o.t.geometry.RaycastingScene(); "
            "s.add_triangles(o.t.geometry.TriangleMesh.from_legacy(o.geometry.TriangleMesh.create_box())); "
            "print('dash' in sys.modules, 'plotly' in sys.modules)\n"
            "try:\n    o.visualization.draw_plotly([])\nexcept RuntimeError as e:\n    print(e)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0] == "False False" and "without its Plotly viewer" in lines[1]
