"""Voxel drawing: the faces drawn for a grid are exactly the faces between an occupied voxel and a
free one (or the grid's edge), checked against a direct loop over voxels and directions."""

from __future__ import annotations

import itertools

import numpy as np

from nbv.figures import draw_grid, voxel_faces


def direct_faces(mask: np.ndarray) -> set:
    out = set()
    n = mask.shape
    for i, j, k in zip(*np.nonzero(mask)):
        for axis, step in itertools.product(range(3), (-1, 1)):
            nb = [i, j, k]
            nb[axis] += step
            if all(0 <= nb[a] < n[a] for a in range(3)) and mask[tuple(nb)]:
                continue
            # the face's four corners: the voxel's corners on that side
            corners = [c for c in itertools.product(*[(v, v + 1) for v in (i, j, k)])
                       if c[axis] == (i, j, k)[axis] + (step > 0)]
            out.add(tuple(sorted(corners)))
    return out


def as_set(quads: np.ndarray) -> set:
    return {tuple(sorted(tuple(int(round(x)) for x in q) for q in quad)) for quad in quads}


def test_voxel_faces_are_the_exposed_faces():
    one = np.zeros((3, 3, 3), bool)
    one[1, 1, 1] = True
    assert len(voxel_faces(one)) == 6
    cube = np.zeros((5, 5, 5), bool)
    cube[1:4, 1:4, 1:4] = True
    assert len(voxel_faces(cube)) == 54                       # 6 sides x 3 x 3
    assert len(voxel_faces(np.ones((4, 4, 4), bool))) == 96   # the grid's edge bounds it
    rng = np.random.default_rng(3)
    for _ in range(3):
        m = rng.random((6, 7, 5)) < 0.4
        q = voxel_faces(m)
        assert len(as_set(q)) == len(q)                       # no face twice
        assert as_set(q) == direct_faces(m)
        # each quad is a unit square in an axis plane, corners in order around it
        edges = np.linalg.norm(np.roll(q, -1, axis=1) - q, axis=2)
        assert np.allclose(edges, 1.0)
    assert voxel_faces(np.zeros((4, 4, 4), bool)).shape == (0, 4, 3)


def test_draw_grid_draws_one_collection_of_the_occupied_faces():
    import matplotlib.pyplot as plt

    g = np.full((8, 8, 8), 0.5)
    g[2:5, 2:5, 2:5] = 0.9
    g[6, 6, 6] = 0.1
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    draw_grid(ax, g)
    fig.canvas.draw()                                          # projects the 3-D polygons
    polys = [c for c in ax.collections if hasattr(c, "get_paths") and len(c.get_paths()) == 54]
    assert len(polys) == 1
    plt.close(fig)
