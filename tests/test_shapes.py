"""The procedural shapes (nbv.geometry.shapes): their parts against analytic geometry, the committed
files against a rebuild, the roles, and the checks that keep development shapes out of training."""

from __future__ import annotations

import numpy as np
import pytest

from nbv.geometry import shapes, sources
from nbv.io import NBVError


def o3d_mesh(v, t):
    from nbv.geometry.mesh import o3d

    O = o3d()
    m = O.geometry.TriangleMesh(O.utility.Vector3dVector(v), O.utility.Vector3iVector(t.astype(np.int32)))
    return m.merge_close_vertices(1e-9)


def signed_volume(v, t):
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


@pytest.mark.parametrize("part, volume", [
    (shapes.box([-1, -2, 0], [1, 2, 0.5]), 2 * 4 * 0.5),
    # a 24-gon cylinder: (n / 2) sin(2 pi / n) r^2 h
    (shapes.revolve([(0, 0), (0.5, 0), (0.5, 2.0), (0, 2.0)]), 12 * np.sin(2 * np.pi / 24) * 0.25 * 2),
    # a tube: the outer less the inner 24-gon prism
    (shapes.revolve([(0.3, 0), (0.5, 0), (0.5, 1.0), (0.3, 1.0)]),
     12 * np.sin(2 * np.pi / 24) * (0.25 - 0.09)),
    # a hexagonal prism: (3 sqrt 3 / 2) r^2 h
    (shapes.prism(shapes.polygon(6, 0.5), 0.0, 0.7), 1.5 * np.sqrt(3) * 0.25 * 0.7),
])
def test_parts_are_closed_outward_and_of_the_analytic_volume(part, volume):
    v, t = part
    m = o3d_mesh(v, t)
    assert m.is_watertight() and m.is_edge_manifold()
    assert signed_volume(v, t) == pytest.approx(volume, rel=1e-9)      # > 0: faces point outward
    assert len(t) >= 20                                                 # the loader keeps the part


def test_torus_volume_tends_to_two_pi_squared_R_r_squared():
    v, t = shapes.torus(0.35, 0.1)
    assert o3d_mesh(v, t).is_watertight() and len(t) == 2 * shapes.SEGMENTS * 12
    v, t = shapes.torus(0.35, 0.1, n=96, m=48)         # polygon error ~ (2 pi / m)^2 / 6
    assert signed_volume(v, t) == pytest.approx(2 * np.pi ** 2 * 0.35 * 0.01, rel=5e-3)


def _same_obj(built: str, committed: str, name: str) -> None:
    if built != committed:              # another NumPy may round a last digit otherwise
        rows = lambda text, k: [l[2:] for l in text.splitlines() if l.startswith(k)]   # noqa: E731
        a, b = np.loadtxt(rows(built, "v ")), np.loadtxt(rows(committed, "v "))
        assert a.shape == b.shape and np.abs(a - b).max() <= 1.1e-5, name
        assert rows(built, "f ") == rows(committed, "f "), name


def test_committed_files_are_the_rebuild(tmp_path):
    for i, name in enumerate(shapes.all_shapes()):
        _same_obj(shapes.obj_text(*shapes.build(i), name), shapes.mesh_path(name).read_text(), name)
    assert shapes.main(["--out", str(tmp_path), "--only", "shp_007", "shp_599"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shp_007.obj", "shp_599.obj"]
    _same_obj((tmp_path / "shp_599.obj").read_text(), shapes.mesh_path("shp_599").read_text(), "")
    with pytest.raises(NBVError, match="--only shp_600"):
        shapes.main(["--out", str(tmp_path), "--only", "shp_600"])


def _loads_whole(names):
    from nbv.geometry.mesh import load_mesh

    for name in names:
        m = load_mesh(shapes.mesh_path(name), scale="auto", auto_extent=0.166, watertight=False)
        assert m.removed_components == 0 and m.removed_faces == 0, name
        assert m.extent.max() == pytest.approx(0.166, abs=1e-6)
        assert m.extent.min() > 0.005, name       # no degenerate, paper-thin object


def test_the_development_shapes_load_whole_at_the_auto_extent():
    _loads_whole(shapes.roles()["dev"])


@pytest.mark.slow
def test_every_shape_loads_whole_at_the_auto_extent():
    _loads_whole(shapes.all_shapes())
    fams = {}
    for name in shapes.all_shapes():
        fams.setdefault(shapes.family(name), []).append(name)
    assert sorted(fams) == sorted(shapes.FAMILIES) and {len(v) for v in fams.values()} == {50}


def test_shapes_differ_within_a_family():
    a, b = (shapes.build(i) for i in (0, 12))            # two boxes
    assert shapes.family(shapes.shape_name(0)) == shapes.family(shapes.shape_name(12)) == "box"
    ea, eb = (np.ptp(v, 0) for v, _ in (a, b))
    assert not np.allclose(np.sort(ea), np.sort(eb), atol=1e-3)


def test_roles_are_disjoint_and_cover_every_family():
    r = shapes.roles()
    assert set(r["dev"]).isdisjoint(r["train"])
    assert sorted(r["dev"] + r["train"]) == shapes.all_shapes()
    assert len(r["dev"]) == shapes.N_DEV_PER_FAMILY * len(shapes.FAMILIES) == 24
    assert sorted({shapes.family(n) for n in r["dev"]}) == sorted(shapes.FAMILIES)
    assert r["dev"][:4] == ["shp_051", "shp_053", "shp_055", "shp_060"]    # the seeded draw
    assert max(r["dev"]) < shapes.shape_name(shapes.N_FIRST)     # of the first set: the later train
    small, large = shapes.training_shapes(50), shapes.training_shapes(200)
    assert len(small) == 50 and set(small) <= set(large) <= set(r["train"])
    # the first set's 276 come first, as drawn before the later 300 were added
    first = shapes.training_shapes(276)
    assert first == [n for n in shapes.all_shapes()[:shapes.N_FIRST] if n not in r["dev"]]
    assert set(large) <= set(first)
    more = shapes.training_shapes(300)
    assert set(first) < set(more) and len([n for n in more if n >= "shp_300"]) == 24
    assert shapes.training_shapes(576) == r["train"]
    with pytest.raises(NBVError, match="objects.shapes_train=577"):
        shapes.training_shapes(577)


def test_shapes_are_a_source_with_roles_and_never_test():
    dev, train = shapes.roles()["dev"][0], shapes.roles()["train"][0]
    assert sources.is_source_object(dev) and sources.is_source_object(f"{train}.pose2")
    assert sources.role_of(dev) == "dev" and sources.role_of(train) == "train"
    assert sources.mesh_path(train) == shapes.mesh_path(train)
    assert not set(shapes.all_shapes()) & set(sources.roles()["test"])
    sources.check_not_test([train, dev], "objects.train")               # not test objects
    with pytest.raises(NBVError, match=dev):
        sources.check_not_test([train, dev], "a selection", also_dev=True)
    assert not shapes.is_shape("shp_600") and not shapes.is_shape("shp_01")
    with pytest.raises(NBVError, match="not a procedural shape"):
        shapes.mesh_path("shp_600")


def test_a_development_shape_never_trains():
    from nbv.learn.splits import SplitSpec, make_split

    dev = shapes.roles()["dev"][0]
    objs = np.repeat(shapes.roles()["train"][:6] + [dev], 5)
    with pytest.raises(NBVError, match=dev):
        make_split(objs, SplitSpec("example", 0.2, 0))
    _, _, va, _ = make_split(objs, SplitSpec("example", 0.2, 0, val_objects=(dev,)))
    assert sorted(set(objs[va.numpy()])) == [dev]       # as a validation object it only chooses


def test_objects_ycb_pybullet_shapes_draws_training_shapes_and_labels_one_dev_shape_per_family(
        cfg_factory):
    from nbv.checks import check_objects
    from nbv.geometry.mesh import object_scale, resolve_object
    from nbv.workflow import object_sets

    cfg = cfg_factory("objects=ycb_pybullet_shapes")
    assert cfg.objects.shapes_train == 276 and cfg.objects.random_train == 200
    dev = [n for n in cfg.objects.train if shapes.is_shape(n)]
    assert dev == sorted(dev) and set(dev) <= set(shapes.roles()["dev"])
    assert sorted(shapes.family(n) for n in dev) == sorted(shapes.FAMILIES)
    check_objects(cfg)
    assert cfg_factory("objects=ycb_pybullet").objects.shapes_train == 0     # N3's objects as before
    shp = shapes.training_shapes(3)[0]
    with pytest.raises(NBVError, match="objects.shapes_train"):
        check_objects(cfg_factory("objects=ycb_pybullet", "objects.shapes_train=3",
                                  f"objects.train=[{shp}]"))
    assert resolve_object(shp, "mixed", None) == shapes.mesh_path(shp)
    assert object_scale(f"{shp}.pose1", "mixed", None) == "auto"
    train, _ = object_sets("t", {"name": "t", "hydra": ["objects=ycb_pybullet",
                                                          "objects.shapes_train=5",
                                                          "objects.random_train=0"]})
    assert [n for n in train if shapes.is_shape(n)] == shapes.training_shapes(5)


def test_shapes_poses_pose_the_shapes_alone_on_other_faces(cfg_factory):
    """objects.shapes_poses=N: every training shape in N instances whose posed ones rest on
    another face (the rotation of objects.pose_faces=true), the other objects in objects.poses;
    with objects.poses above 1 too: refused; at 1 the data stages' digest is the one without it."""
    from nbv.checks import check_objects
    from nbv.geometry.poses import pose_rotation, turns_face
    from nbv.workflow import config_digest, object_sets

    base = ["objects=ycb_pybullet", "objects.shapes_train=3", "objects.random_train=2"]
    train, _ = object_sets("t", {"name": "t", "hydra": base + ["objects.shapes_poses=2"]})
    plain, _ = object_sets("t", {"name": "t", "hydra": base})
    shp = shapes.training_shapes(3)
    assert [n for n in train if n.startswith("shp_")] == [i for s in shp for i in (s, f"{s}.pose1")]
    assert [n for n in train if not n.startswith("shp_")] == [n for n in plain
                                                               if not n.startswith("shp_")]
    cfg = cfg_factory(*base, "objects.shapes_poses=2")
    check_objects(cfg)
    assert turns_face(f"{shp[0]}.pose1", cfg.objects) and not turns_face("rnd_001.pose1", cfg.objects)
    assert not turns_face(f"{shp[0]}.pose1", cfg_factory(*base).objects)
    rots = [pose_rotation(f"{s}.pose1", 0, turns_face(f"{s}.pose1", cfg.objects)) for s in shp]
    assert all(np.allclose(r, pose_rotation(f"{s}.pose1", 0, True)) for r, s in zip(rots, shp))
    with pytest.raises(NBVError, match="objects.shapes_poses=2 with objects.poses=3"):
        check_objects(cfg_factory(*base, "objects.shapes_poses=2", "objects.poses=3"))
    with pytest.raises(NBVError, match="objects.shapes_poses=0"):
        check_objects(cfg_factory(*base, "objects.shapes_poses=0"))
    d1 = config_digest("t", {"name": "t", "hydra": base + ["objects.shapes_poses=1"]}, "data")
    assert d1 == config_digest("t", {"name": "t", "hydra": base}, "data") != config_digest(
        "t", {"name": "t", "hydra": base + ["objects.shapes_poses=2"]}, "data")
