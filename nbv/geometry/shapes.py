"""Procedural everyday shapes: a third source of objects for training and development, made by nbv
itself with a fixed seed (never a benchmark test object; docs/evaluation.md, "Procedural shapes").

The random objects of pybullet_data are blobs, unions of a few convex pieces; the everyday objects
people scan are more often boxes, bricks with studs, bins, frames, cylinders, cups, cones, prisms,
rings and stacks of blocks: flat faces at right angles, holes and hollows, long thin parts. This
module builds :data:`N_SHAPES` such objects from twelve parametric families (:data:`FAMILIES`),
each object's parameters drawn by ``numpy.random.default_rng([SEED, i])`` from the family's ranges,
as unions of closed triangle meshes (a union by concatenation, as pybullet's random objects are:
the surfaces inside another part are never seen, and the benchmark's coverage counts only the
observable surface). Every part has at least 20 triangles, so the mesh loader keeps them all
(:class:`nbv.geometry.mesh.MeshLimits`).

Names ``shp_000`` .. ``shp_599``; object ``i`` is of family ``FAMILIES[i % 12]``. Files
(``nbv/data/shapes/shp_NNN.obj``, text OBJ with five decimals, in file units of about one across:
they load with ``objects.scale=auto`` as pybullet's meshes do) are written by
``python -m nbv.geometry.shapes`` (the same bytes again for the same NumPy) and committed; a test
rebuilds them and compares. Roles (:func:`roles`): :data:`N_DEV_PER_FAMILY` objects of each family
of the first :data:`N_FIRST` are *development* objects (for choices), the others *training*
objects (the later 300 all train, added without moving a role or a smaller draw); none is a test
object (the benchmark's test objects are pybullet_data's, :mod:`.sources`).

Frames: z up, the object resting on z = 0 before the loader centres its bounding box.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from ..io import NBVError

PREFIX = "shp_"
N_SHAPES = 600
N_FIRST = 300                # shp_000 .. shp_299: the first set, which the development shapes are of
SEED = 3232                  # the shapes' seed (issue 32)
N_DEV_PER_FAMILY = 2         # development objects of each family (24 in all)
FAMILIES = ("box", "brick", "bin", "lidded_box", "frame", "cylinder", "cup", "cone", "prism",
            "torus", "blocks", "round")
SEGMENTS = 24                # around a circle


def shape_name(i: int) -> str:
    return f"{PREFIX}{int(i):03d}"


def is_shape(name: str) -> bool:
    """Whether ``name`` is ``shp_000`` .. ``shp_599``."""
    name = str(name)
    tail = name[len(PREFIX):]
    return name.startswith(PREFIX) and len(tail) == 3 and tail.isdigit() and int(tail) < N_SHAPES


def family(name: str) -> str:
    return FAMILIES[int(str(name)[len(PREFIX):]) % len(FAMILIES)]


def shapes_dir() -> Path:
    return Path(__file__).resolve().parent.parent / "data" / "shapes"


def mesh_path(name: str) -> Path:
    """The committed OBJ file of shape ``name``."""
    if not is_shape(name):
        raise NBVError(f"object={name!r}: not a procedural shape ({shape_name(0)} .. "
                       f"{shape_name(N_SHAPES - 1)})")
    p = shapes_dir() / f"{name}.obj"
    if not p.is_file():
        raise NBVError(f"object={name!r}: {p} is missing (python -m nbv.geometry.shapes writes it)")
    return p


def all_shapes() -> list[str]:
    return [shape_name(i) for i in range(N_SHAPES)]


def roles(seed: int = SEED) -> dict[str, list[str]]:
    """``{"dev": [...], "train": [...]}``: per family, the :data:`N_DEV_PER_FAMILY` objects of the
    first :data:`N_FIRST` of the smallest SHA-256 of ``"<seed>:dev:<name>"`` develop, the rest
    train (sorted by name)."""
    dev: list[str] = []
    for f in FAMILIES:
        names = [n for n in all_shapes()[:N_FIRST] if family(n) == f]
        key = lambda n: hashlib.sha256(f"{seed}:dev:{n}".encode()).hexdigest()   # noqa: E731
        dev += sorted(names, key=key)[:N_DEV_PER_FAMILY]
    dev = sorted(dev)
    return {"dev": dev, "train": [n for n in all_shapes() if n not in set(dev)]}


def training_shapes(n: int, seed: int = SEED) -> list[str]:
    """``n`` shapes of the ``train`` role (``objects.shapes_train``), drawn by ``seed`` and sorted
    by name; a larger ``n`` keeps the shapes of a smaller one. The first set's 276 come first (so
    ``n`` <= 276 draws what it drew before the later shapes were added), then the later ones."""
    from .sources import nested_draw

    what = "the procedural shapes of the train role, nbv.geometry.shapes"
    train = roles()["train"]
    first = [x for x in train if int(x[len(PREFIX):]) < N_FIRST]
    later = [x for x in train if int(x[len(PREFIX):]) >= N_FIRST]
    n = int(n)
    if not 0 <= n <= len(train):
        raise NBVError(f"objects.shapes_train={n}: expected 0 .. {len(train)} ({what})")
    return sorted(nested_draw(first, min(n, len(first)), seed, "objects.shapes_train", what)
                  + nested_draw(later, max(0, n - len(first)), seed, "objects.shapes_train", what))


# ----------------------------------------------------------------------------- closed parts
# Each part is (vertices (V, 3) float64, triangles (T, 3) int), closed, counter-clockwise seen
# from outside, at least 20 triangles.

Part = tuple[np.ndarray, np.ndarray]


def box(lo, hi, k: int = 2) -> Part:
    """An axis-aligned box from corner ``lo`` to ``hi``, each face a k x k grid of quads."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    verts, tris = [], []
    u = np.linspace(0.0, 1.0, k + 1)
    for axis in range(3):
        for side in (0, 1):
            a, b = (axis + 1) % 3, (axis + 2) % 3     # e_a x e_b = +e_axis
            if side == 0:
                a, b = b, a                       # the face at lo looks the other way
            g = np.zeros((k + 1, k + 1, 3))
            g[..., axis] = hi[axis] if side else lo[axis]
            g[..., a] = lo[a] + (hi[a] - lo[a]) * u[:, None]
            g[..., b] = lo[b] + (hi[b] - lo[b]) * u[None, :]
            base = sum(len(v) for v in verts)
            verts.append(g.reshape(-1, 3))
            idx = np.arange((k + 1) ** 2).reshape(k + 1, k + 1) + base
            q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
            tris += [q[:, [0, 1, 2]], q[:, [0, 2, 3]]]
    v = np.concatenate(verts)
    t = np.concatenate(tris)
    return _outward(v, t)


def revolve(profile, n: int = SEGMENTS) -> Part:
    """A closed surface of revolution about z from a closed profile ``[(r, z), ...]`` (a loop in
    the r-z half plane; points with r = 0 become the poles)."""
    prof = np.asarray(profile, float)
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = lambda r, z: np.stack([r * np.cos(ang), r * np.sin(ang), np.full(n, z)], 1)   # noqa: E731
    verts, index = [], []
    for r, z in prof:
        if r <= 1e-12:
            index.append(np.full(n, sum(len(v) for v in verts)))
            verts.append(np.array([[0.0, 0.0, z]]))
        else:
            index.append(np.arange(n) + sum(len(v) for v in verts))
            verts.append(ring(r, z))
    tris = []
    m = len(prof)
    for i in range(m):
        a, b = index[i], index[(i + 1) % m]
        a1, b1 = np.roll(a, -1), np.roll(b, -1)
        for t in np.stack([a, b, b1], 1), np.stack([a, b1, a1], 1):
            keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])
            tris.append(t[keep])
    return _outward(np.concatenate(verts), np.concatenate(tris))


def prism(polygon, z0: float, z1: float, rows: int = 3) -> Part:
    """A straight prism over a convex polygon ``[(x, y), ...]`` (counter-clockwise) from z0 to z1,
    its sides in ``rows`` bands and its caps fanned from the centre."""
    p = np.asarray(polygon, float)
    n = len(p)
    zs = np.linspace(z0, z1, rows + 1)
    verts = [np.column_stack([p, np.full(n, z)]) for z in zs]
    c = p.mean(0)
    verts += [np.array([[c[0], c[1], z0]]), np.array([[c[0], c[1], z1]])]
    v = np.concatenate(verts)
    tris = []
    for r in range(rows):
        a = np.arange(n) + r * n
        b = a + n
        tris += [np.stack([a, np.roll(a, -1), np.roll(b, -1)], 1),
                 np.stack([a, np.roll(b, -1), b], 1)]
    bottom, top = (rows + 1) * n, (rows + 1) * n + 1
    a = np.arange(n)
    tris.append(np.stack([np.full(n, bottom), np.roll(a, -1), a], 1))
    a = np.arange(n) + rows * n
    tris.append(np.stack([np.full(n, top), a, np.roll(a, -1)], 1))
    return _outward(v, np.concatenate(tris))


def torus(R: float, r: float, n: int = SEGMENTS, m: int = 12) -> Part:
    """A torus about z through the origin: tube radius ``r`` around a circle of radius ``R``."""
    u = np.linspace(0, 2 * np.pi, n, endpoint=False)
    w = np.linspace(0, 2 * np.pi, m, endpoint=False)
    U, W = np.meshgrid(u, w, indexing="ij")
    v = np.stack([(R + r * np.cos(W)) * np.cos(U), (R + r * np.cos(W)) * np.sin(U),
                  r * np.sin(W)], -1).reshape(-1, 3)
    idx = np.arange(n * m).reshape(n, m)
    i1, j1 = np.roll(idx, -1, 0), np.roll(idx, -1, 1)
    ij1 = np.roll(i1, -1, 1)
    t = np.concatenate([np.stack([idx, i1, ij1], -1).reshape(-1, 3),
                        np.stack([idx, ij1, j1], -1).reshape(-1, 3)])
    return _outward(v, t)


def _outward(v: np.ndarray, t: np.ndarray) -> Part:
    """Flip every triangle if the part's signed volume is negative (closed parts only)."""
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        t = t[:, ::-1]
    return v, np.ascontiguousarray(t, dtype=np.int64)


def polygon(n: int, radius: float, phase: float = 0.0) -> np.ndarray:
    a = phase + np.arange(n) * 2 * np.pi / n
    return np.column_stack([radius * np.cos(a), radius * np.sin(a)])


# ----------------------------------------------------------------------------- the families
# Each family maps a Generator to its parts, roughly one unit across, resting on z = 0.

def _box_family(rng) -> list[Part]:
    dims = np.array([1.0, rng.uniform(0.3, 1.0), rng.uniform(0.08, 1.0)])
    rng.shuffle(dims)
    return [box(-dims / 2 * [1, 1, 0], dims / 2 * [1, 1, 2])]


def _brick(rng) -> list[Part]:
    nx, ny = int(rng.integers(1, 5)), int(rng.integers(1, 3))
    pitch = 1.0 / max(nx, 2)
    w, d, h = nx * pitch, ny * pitch, pitch * rng.uniform(0.6, 1.3)
    parts = [box([-w / 2, -d / 2, 0], [w / 2, d / 2, h])]
    rs, hs = pitch * rng.uniform(0.25, 0.35), pitch * rng.uniform(0.12, 0.25)
    for i in range(nx):
        for j in range(ny):
            x, y = -w / 2 + (i + 0.5) * pitch, -d / 2 + (j + 0.5) * pitch
            v, t = revolve([(0, h - 0.01 * pitch), (rs, h - 0.01 * pitch), (rs, h + hs), (0, h + hs)])
            parts.append((v + [x, y, 0], t))
    return parts


def _walls(w, d, h, th, floor=True) -> list[Part]:
    parts = [box([-w / 2, -d / 2, 0], [w / 2, d / 2, th])] if floor else []
    parts += [box([-w / 2, -d / 2, 0], [w / 2, -d / 2 + th, h]),
              box([-w / 2, d / 2 - th, 0], [w / 2, d / 2, h]),
              box([-w / 2, -d / 2 + th, 0], [-w / 2 + th, d / 2 - th, h]),
              box([w / 2 - th, -d / 2 + th, 0], [w / 2, d / 2 - th, h])]
    return parts


def _bin(rng) -> list[Part]:
    w, d, h = 1.0, rng.uniform(0.4, 1.0), rng.uniform(0.15, 0.8)
    return _walls(w, d, h, rng.uniform(0.04, 0.1))


def _lidded_box(rng) -> list[Part]:
    """A closed box whose lid has one to three rectangular or round openings (a shape sorter)."""
    w, d, h = 1.0, rng.uniform(0.5, 1.0), rng.uniform(0.3, 0.9)
    th = rng.uniform(0.04, 0.08)
    parts = _walls(w, d, h - th, th)
    k = int(rng.integers(1, 4))
    cell = (w - 2 * th) / k
    xs = -w / 2 + th + cell * np.arange(k + 1)
    hd = rng.uniform(0.2, 0.35) * min(cell, d)
    for i in range(k):                 # each cell of the lid: a plate with a square opening
        x0, x1 = xs[i], xs[i + 1]
        cx = (x0 + x1) / 2
        parts += [box([x0, -d / 2, h - th], [cx - hd, d / 2, h]),
                  box([cx + hd, -d / 2, h - th], [x1, d / 2, h]),
                  box([cx - hd, -d / 2, h - th], [cx + hd, -hd, h]),
                  box([cx - hd, hd, h - th], [cx + hd, d / 2, h])]
    parts += [box([-w / 2, -d / 2, h - th], [-w / 2 + th, d / 2, h]),
              box([w / 2 - th, -d / 2, h - th], [w / 2, d / 2, h])]
    return parts


def _frame(rng) -> list[Part]:
    """A rectangular ring (a box with a hole through it), standing or lying."""
    w, h = 1.0, rng.uniform(0.4, 1.0)
    d, th = rng.uniform(0.08, 0.4), rng.uniform(0.08, 0.2) * h
    parts = [box([-w / 2, -d / 2, 0], [w / 2, d / 2, th]),
             box([-w / 2, -d / 2, h - th], [w / 2, d / 2, h]),
             box([-w / 2, -d / 2, th], [-w / 2 + th, d / 2, h - th]),
             box([w / 2 - th, -d / 2, th], [w / 2, d / 2, h - th])]
    return parts if rng.random() < 0.5 else _lie(parts)


def _cylinder(rng) -> list[Part]:
    r, h = 0.5, rng.uniform(0.1, 2.0)
    parts = [revolve([(0, 0), (r, 0), (r, h / 3), (r, 2 * h / 3), (r, h), (0, h)])]
    return parts if rng.random() < 0.6 else _lie(parts)


def _cup(rng) -> list[Part]:
    """A tube with or without a bottom, with or without a handle."""
    r, h = 0.5, rng.uniform(0.4, 1.6)
    ri = r * rng.uniform(0.75, 0.92)
    bottom = rng.random() < 0.7
    b = 0.06 * h
    parts = [revolve([(0, 0), (r, 0), (r, h), (ri, h), (ri, b), (0, b)] if bottom else
                     [(ri, 0), (r, 0), (r, h), (ri, h)])]
    if rng.random() < 0.5:              # a handle: a torus standing beside the tube
        R, rr = 0.22 * h, 0.05 * h
        v, t = torus(R, rr, 16, 8)
        v = v[:, [0, 2, 1]] + [r + R * 0.6, 0, h / 2]
        parts.append((v, t[:, ::-1]))
    return parts


def _cone(rng) -> list[Part]:
    r0, h = 0.5, rng.uniform(0.3, 1.5)
    r1 = r0 * (0.0 if rng.random() < 0.4 else rng.uniform(0.2, 0.8))
    prof = [(0, 0), (r0, 0), ((2 * r0 + r1) / 3, h / 3), ((r0 + 2 * r1) / 3, 2 * h / 3), (r1, h)]
    parts = [revolve(prof + ([(0, h)] if r1 > 0 else []))]
    return parts if rng.random() < 0.7 else _lie(parts)


def _prism(rng) -> list[Part]:
    n = int(rng.choice([3, 4, 5, 6, 8]))
    h = rng.uniform(0.2, 1.8)
    parts = [prism(polygon(n, 0.5, rng.uniform(0, np.pi)), 0, h)]
    return parts if rng.random() < 0.6 else _lie(parts)


def _torus(rng) -> list[Part]:
    R = 0.35
    v, t = torus(R, R * rng.uniform(0.15, 0.6))
    parts = [(v - [0, 0, v[:, 2].min()], t)]
    return parts if rng.random() < 0.7 else _lie(parts)


def _blocks(rng) -> list[Part]:
    """Two to four boxes: an L, a T, stairs or a stack."""
    parts, z = [], 0.0
    kind = int(rng.integers(0, 3))
    k = int(rng.integers(2, 5))
    if kind == 0:                         # a stack of shrinking blocks
        w, d = 1.0, rng.uniform(0.4, 1.0)
        for _ in range(k):
            h = rng.uniform(0.1, 0.35)
            dx, dy = rng.uniform(-0.15, 0.15, 2) * [w, d]
            parts.append(box([dx - w / 2, dy - d / 2, z], [dx + w / 2, dy + d / 2, z + h]))
            z += h
            w, d = w * rng.uniform(0.5, 0.85), d * rng.uniform(0.5, 0.85)
    elif kind == 1:                       # stairs
        d, step = rng.uniform(0.3, 1.0), 1.0 / k
        for i in range(k):
            parts.append(box([-0.5 + i * step, -d / 2, 0], [0.5, d / 2, (i + 1) * step * 0.8]))
    else:                                 # an L or T from a bar and an upright
        d = rng.uniform(0.15, 0.6)
        th = rng.uniform(0.1, 0.3)
        parts.append(box([-0.5, -d / 2, 0], [0.5, d / 2, th]))
        x = rng.choice([-0.5 + th / 2, 0.0])
        parts.append(box([x - th / 2, -d / 2, th], [x + th / 2, d / 2, rng.uniform(0.4, 1.0)]))
    return parts


def _round(rng) -> list[Part]:
    """An ellipsoid, a capsule or a dome."""
    kind = int(rng.integers(0, 3))
    a = np.linspace(-np.pi / 2, np.pi / 2, 11)
    c = rng.uniform(0.3, 1.6)
    if kind == 0:                                   # ellipsoid
        prof = [(0.5 * np.cos(t), c / 2 * (1 + np.sin(t))) for t in a]
    elif kind == 1:                                 # capsule
        r, L = 0.5 * rng.uniform(0.3, 0.7), c
        prof = ([(r * np.cos(t), r + r * np.sin(t)) for t in a[:6]] +
                [(r * np.cos(t), r + L + r * np.sin(t)) for t in a[5:]])
    else:                                           # dome on a flat base
        prof = [(0.0, 0.0)] + [(0.5 * np.cos(t), c / 2 * np.sin(t)) for t in a[5:]]
    prof = [(max(r, 0.0), z) for r, z in prof]
    prof[0], prof[-1] = (0.0, prof[0][1]), (0.0, prof[-1][1])
    parts = [revolve(prof)]
    return parts if kind == 2 or rng.random() < 0.6 else _lie(parts)


def _lie(parts: list[Part]) -> list[Part]:
    """Turn the parts onto their side (90 degrees about x), resting on z = 0 again."""
    out = [(v[:, [0, 2, 1]] * [1, -1, 1], t) for v, t in parts]
    zmin = min(v[:, 2].min() for v, _ in out)
    return [(v - [0, 0, zmin], t[:, ::-1]) for v, t in out]


_BUILD = {"box": _box_family, "brick": _brick, "bin": _bin, "lidded_box": _lidded_box,
          "frame": _frame, "cylinder": _cylinder, "cup": _cup, "cone": _cone, "prism": _prism,
          "torus": _torus, "blocks": _blocks, "round": _round}


def build(i: int, seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3, file units) and triangles (T, 3) of shape ``i``: its family's parts
    under a seeded yaw about z."""
    rng = np.random.default_rng([seed, int(i)])
    parts = _BUILD[FAMILIES[int(i) % len(FAMILIES)]](rng)
    yaw = rng.uniform(0, 2 * np.pi)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    verts, tris, off = [], [], 0
    for v, t in parts:
        verts.append(v @ R.T)
        tris.append(t + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(tris)


def obj_text(v: np.ndarray, t: np.ndarray, name: str) -> str:
    lines = [f"# {name}: nbv procedural shape ({family(name)}), nbv.geometry.shapes, seed {SEED}"]
    lines += [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in np.round(v, 5) + 0.0]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in t]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    import argparse

    from ..io import atomic_path

    ap = argparse.ArgumentParser(description="write the procedural shapes' OBJ files")
    ap.add_argument("--out", default=str(shapes_dir()))
    ap.add_argument("--only", nargs="*", default=None, help="these shapes only (names)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    names = all_shapes() if a.only is None else a.only
    for name in names:
        if not is_shape(name):
            raise NBVError(f"--only {name}: not a procedural shape ({shape_name(0)} .. "
                           f"{shape_name(N_SHAPES - 1)})")
        v, t = build(int(name[len(PREFIX):]))
        with atomic_path(out / f"{name}.obj") as tmp:
            Path(tmp).write_text(obj_text(v, t, name))
    print(f"{len(names)} shapes in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
