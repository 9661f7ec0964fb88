"""Analytic checks of the view sphere, the renderer and coverage."""

import numpy as np
import pytest

from nbv.recon.coverage import pack, popcount, snap, view_masks
from nbv.geometry.render import Camera, Renderer
from nbv.geometry.viewsphere import authors_classes, hemisphere_spiral, look_at, poses, random_hemisphere

from .conftest import box_mesh, sphere_mesh


def test_spiral_counts_hemisphere_and_uniformity():
    p = hemisphere_spiral(263, 0.4)
    assert p.shape == (263, 3)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.4)
    assert (p[:, 2] > 0).all()
    # uniform on the hemisphere: z / r is uniform on (0, 1), so its mean is 1/2 and var 1/12
    z = p[:, 2] / 0.4
    assert abs(z.mean() - 0.5) < 1e-9
    assert abs(z.var() - 1 / 12) < 1e-3
    # no two views closer than a fraction of the mean spacing
    d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(263)
    assert d.min() > 0.5 * 0.4 * np.sqrt(2 * np.pi / 263)


def test_authors_classes():
    p = authors_classes(0.4)
    np.testing.assert_allclose(p[:, 2], 0.38 - 0.04 * np.arange(14))
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.4)
    az = np.rad2deg(np.arctan2(p[:, 1], p[:, 0])) % 360
    np.testing.assert_allclose((az[1] - az[0]) % 360, 222.5, atol=1e-9)


@pytest.mark.parametrize("pos", [[0.4, 0, 0], [0.1, -0.2, 0.3], [0, 0, 0.4], [0.0, 0.0001, 0.4]])
def test_look_at_points_at_origin_and_is_a_rotation(pos):
    R = look_at(np.array(pos))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], -np.array(pos) / np.linalg.norm(pos), atol=1e-12)


def test_random_hemisphere_seeded():
    a = random_hemisphere(10, 0.4, np.random.default_rng(3))
    b = random_hemisphere(10, 0.4, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert (a[:, 2] >= 0).all()


def test_depth_of_a_plane_is_known_everywhere():
    # camera 0.4 m above the top face (z = 0.05) of a 1 m wide slab, looking straight down
    mesh = box_mesh((1.0, 1.0, 0.1))
    cam = Camera(160, 120, 100.0, 100.0, near=0.01, far=3.0)
    P, R = poses(np.array([[0.0, 0.0, 0.45]]))
    per = Renderer(mesh, cam).render(P[0], R[0])
    assert np.isfinite(per.depth).all()           # the slab fills the view
    np.testing.assert_allclose(per.depth, 0.4, atol=1e-5)
    np.testing.assert_allclose(per.points[:, 2], 0.05, atol=1e-5)


def test_depth_of_a_sphere_matches_ray_intersection():
    r, d = 0.1, 0.4
    mesh = sphere_mesh(r, resolution=120)
    cam = Camera(201, 151, 150.0, 150.0)   # odd sizes: the principal point is a pixel centre
    P, R = poses(np.array([[d, 0.0, 0.0]]))
    per = Renderer(mesh, cam).render(P[0], R[0])
    # centre pixel: depth d - r; a pixel at offset u has ray (x, 0, 1): solve |o + t dir| = r
    cu, cv = 100, 75
    assert per.depth[cv, cu] == pytest.approx(d - r, abs=2e-4)   # facet error
    for du in (10.0, 25.0):
        x = du / cam.fx
        a, b, c = 1 + x * x, -2 * d, d * d - r * r   # along the optical axis z: o = d
        t = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
        assert per.depth[cv, cu + int(du)] == pytest.approx(t, abs=5e-4)
    np.testing.assert_allclose(np.linalg.norm(per.points, axis=1), r, atol=5e-4)


def sphere_surface(r, n=40000, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return r * v / np.linalg.norm(v, axis=1, keepdims=True)


def test_coverage_of_a_sphere_is_the_visible_cap():
    r, d, gap = 0.1, 0.4, 0.004
    mesh = sphere_mesh(r, resolution=120)
    cam = Camera(640, 480, 300.0, 300.0)
    P, R = poses(np.array([[0.0, 0.0, d]]))
    per = Renderer(mesh, cam).render(P[0], R[0])
    W = sphere_surface(r)
    m = view_masks([snap(per.points, 0.001)], W, 0.001, gap)
    frac = popcount(m.seen[0]) / len(W)
    assert frac == pytest.approx((1 - r / d) / 2, abs=0.03)   # 0.375 analytic


def test_masks_equal_kdtree_answers():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    W = rng.random((3000, 3)) * 0.05
    views = [rng.random((800, 3)) * 0.05 for _ in range(3)]
    leaf, gap = 0.002, 0.005
    cells = [snap(v, leaf) for v in views]
    m = view_masks(cells, W, leaf, gap)
    for i, c in enumerate(cells):
        centres = (c + 0.5) * leaf
        d, _ = cKDTree(centres).query(W, distance_upper_bound=gap + 1e-12)
        np.testing.assert_array_equal(np.unpackbits(m.seen[i])[:len(W)].astype(bool), d <= gap)
        other = (cells[(i + 1) % 3] + 0.5) * leaf
        d2, _ = cKDTree(centres).query(other, distance_upper_bound=gap + 1e-12)
        near_bits = m.cell_bits(cells[(i + 1) % 3]) & m.near[i]
        assert popcount(near_bits) == (d2 <= gap).sum()
    assert popcount(pack(np.ones(10, bool))) == 10


def test_axial_noise_is_seeded_and_has_the_configured_spread():
    mesh = box_mesh((1.0, 1.0, 0.1))
    cam = Camera(160, 120, 100.0, 100.0, near=0.01, far=3.0, noise_base=0.002, noise_quad=0.0)
    P, R = poses(np.array([[0.0, 0.0, 0.45]]))
    r = Renderer(mesh, cam)
    a = r.render(P[0], R[0], rng=np.random.default_rng(7))
    b = r.render(P[0], R[0], rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a.depth, b.depth)
    err = a.depth - 0.4
    assert abs(err.mean()) < 3e-4 and err.std() == pytest.approx(0.002, rel=0.05)
    from nbv.io import NBVError

    with pytest.raises(NBVError, match="seeded generator"):
        r.render(P[0], R[0])


def test_colliding_class_views_are_refused(cfg_factory):
    from nbv.io import NBVError
    from nbv.recon.renders import RenderSpec, render_object
    from nbv.specs import plain

    cfg = cfg_factory("viewsphere.radius=0.11", "viewsphere.n_initial=4", "sensor.width=64",
                      "sensor.height=48", "sensor.fx=52.5", "sensor.fy=52.5")
    with pytest.raises(NBVError, match="collide with the object"):
        render_object(box_mesh((0.2, 0.2, 0.2)), RenderSpec.from_config(plain(cfg)), "box",
                      progress=False)


def test_pose_instances_rotations_and_grouping():
    """objects.poses: instance names, seeded proper rotations (yaw about z; with faces, another
    face down), the mesh rotated about its centre, and splits keeping every pose together."""
    from nbv.geometry.poses import base_name, instances, pose_rotation, posed, split_pose
    from nbv.learn.splits import SplitSpec, make_split

    from .conftest import box_mesh

    assert instances(["a", "b"], 3) == ["a", "a.pose1", "a.pose2", "b", "b.pose1", "b.pose2"]
    assert split_pose("025_mug.pose12") == ("025_mug", 12) and split_pose("x.y") == ("x.y", 0)
    assert base_name("a.pose2") == "a"
    assert np.array_equal(pose_rotation("a", 0), np.eye(3))
    for faces in (False, True):
        R = pose_rotation("025_mug.pose2", 0, faces)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        assert np.array_equal(R, pose_rotation("025_mug.pose2", 0, faces))      # seeded
        assert not np.allclose(R, pose_rotation("025_mug.pose3", 0, faces))
    assert np.allclose(pose_rotation("a.pose1", 0)[2], [0, 0, 1])               # yaw keeps z up
    mesh = box_mesh((0.2, 0.1, 0.05))
    m2, shift = posed(mesh, pose_rotation("box.pose1", 0))
    assert np.allclose(m2.vertices.max(0) + m2.vertices.min(0), 0)             # re-centred
    assert np.isclose(m2.extent[2], 0.05) and not np.allclose(m2.extent[:2], [0.2, 0.1])
    objs = np.array([o for o in instances(["a", "b", "c", "d", "e"], 3) for _ in range(4)])
    tr, te, va, info = make_split(objs, SplitSpec("object", 0.2, 0, val_fraction=0.2))
    for part in (tr, te, va):
        bases = {base_name(o) for o in objs[part.numpy()]}
        for other in (tr, te, va):
            if other is not part:
                assert not bases & {base_name(o) for o in objs[other.numpy()]}
