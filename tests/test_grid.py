"""Occupancy-grid semantics on a box seen from above, clamping, and in-order integration."""

from dataclasses import replace

import numpy as np

from nbv.recon.grid import (HIT, MISS, NONE, GridSettings, GridSpec, integrate, probabilities,
                            update_codes)
from nbv.geometry.render import Camera, Renderer
from nbv.geometry.viewsphere import poses

from .conftest import box_mesh

GCFG = GridSettings(resolution=16, margin=0.0, p_hit=0.7, p_miss=0.4, p_min=0.12, p_max=0.97)


def setup_box():
    mesh = box_mesh((0.16, 0.16, 0.16))   # voxel size 0.01 m, grid == the box
    spec = GridSpec.for_extent(mesh.vertices.min(0), mesh.vertices.max(0),
                               replace(GCFG, margin=0.5))
    cam = Camera(320, 240, 300.0, 300.0)
    return mesh, spec, cam


def test_box_from_above():
    mesh, spec, cam = setup_box()
    P, R = poses(np.array([[0.0, 0.0, 0.4]]))
    per = Renderer(mesh, cam).render(P[0], R[0])
    codes = update_codes(spec, cam, per).reshape(16, 16, 16)
    vs = spec.voxel_size                       # 0.02 m; grid spans -0.16..0.16
    z_of = lambda k: spec.origin[2] + (k + 0.5) * vs  # noqa: E731
    top = int(np.floor((0.08 - spec.origin[2]) / vs))   # voxel layer holding the top face z = 0.08
    c = slice(5, 11)                           # columns well inside the box footprint
    assert (codes[c, c, top] == HIT).all()
    assert (codes[c, c, top + 1:] == MISS).all()        # free above the surface
    assert (codes[c, c, :top] == NONE).all()            # hidden below it: no update
    # a column beside the box (x = -0.11 m): free where the sensor sees past the box, no update
    # low down, where the ray to the voxel centre crosses the top face first (its shadow)
    assert (codes[2, 8, 8:] == MISS).all()
    assert (codes[2, 8, :4] == NONE).all()
    assert codes[0, 8, -1] == NONE                     # outside the field of view
    assert z_of(top) < 0.08 + vs


def test_log_odds_and_clamping():
    mesh, spec, cam = setup_box()
    codes = np.array([HIT, MISS, NONE] * 2, dtype=np.int8)
    codes = np.pad(codes, (0, 16 ** 3 - len(codes)))
    L = integrate(spec, [codes])
    p = probabilities(spec, L).ravel()
    np.testing.assert_allclose(p[:3], [0.7, 0.4, 0.5])
    L = integrate(spec, [codes] * 20)
    p = probabilities(spec, L).ravel()
    np.testing.assert_allclose(p[:3], [0.97, 0.12, 0.5])


def test_clamping_makes_order_matter_and_integrate_is_sequential():
    mesh, spec, cam = setup_box()
    hit = np.full(16 ** 3, HIT, np.int8)
    miss = np.full(16 ** 3, MISS, np.int8)
    seq = [hit] * 6 + [miss]
    L = integrate(spec, seq)
    # direct: clamp after every perception
    lo, hi = spec.l_bounds
    x = 0.0
    for c in seq:
        x = min(max(x + (spec.l_hit if c[0] == HIT else spec.l_miss), lo), hi)
    np.testing.assert_allclose(L, x)
    assert not np.allclose(integrate(spec, [miss] + [hit] * 6), L)


def test_codes_match_a_direct_per_voxel_loop():
    mesh, spec, cam = setup_box()
    P, R = poses(np.array([[0.25, -0.2, 0.2]]))
    per = Renderer(mesh, cam).render(P[0], R[0])
    fast = update_codes(spec, cam, per)
    hits = set(map(int, spec.voxel_index(per.points)))
    for n, x in enumerate(spec.centres):
        pc = R[0].T @ (x - P[0])
        u = int(np.rint(cam.fx * pc[0] / pc[2] + cam.ppx))
        v = int(np.rint(cam.fy * pc[1] / pc[2] + cam.ppy))
        if n in hits:
            want = HIT
        elif pc[2] > cam.near and 0 <= u < cam.width and 0 <= v < cam.height:
            d = per.depth[v, u]
            d = cam.far if not np.isfinite(d) else d
            want = MISS if pc[2] + spec.voxel_size / 2 < d else NONE
        else:
            want = NONE
        assert fast[n] == want, n
