"""The render cache of one object (schema ``nbv-renders/1``): every class view and initial view of
its view sphere rendered once, with each view's grid update.

Arrays: ``positions`` (V, 3) metres and ``rotations`` (V, 3, 3) camera->world of the views, the
``n_classes`` class views first and then the initial views (``initial_ids``: each initial row's
index in the full initial spiral; views that would collide are dropped and counted); ``points``
float32 (P, 3) world-frame hits of all views concatenated, ``offsets`` (V + 1,) into it; ``codes``
int8 (V, R^3) the grid update of each view (+1 hit, -1 miss, 0 none, see :mod:`.grid`);
``grid_origin``, ``voxel_size``, ``resolution``; ``intrinsics`` [width, height, fx, fy, cx, cy,
near, far].
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
from tqdm import tqdm

from ..runtime import Timer, object_seed
from ..geometry.mesh import CleanMesh
from ..geometry.render import Camera, Renderer
from ..geometry.viewsphere import ViewSphereSpec, poses, view_set
from ..io import NBVError, load_npz
from .grid import GridSettings, GridSpec, update_codes


@dataclass
class Renders:
    """A loaded render cache (see module doc)."""

    positions: np.ndarray
    rotations: np.ndarray
    n_classes: int
    initial_ids: np.ndarray
    points: np.ndarray
    offsets: np.ndarray
    codes: np.ndarray
    spec: GridSpec
    camera: Camera

    def view_points(self, v: int) -> np.ndarray:
        return self.points[self.offsets[v]:self.offsets[v + 1]]

    @property
    def n_views(self) -> int:
        return len(self.positions)


@dataclass(frozen=True)
class RenderSpec:
    """What rendering an object's view sphere needs: the sensor, the grid, the view sphere and
    ``seed`` (the config's ``seed``: with the object's name and the view it seeds the noise)."""

    camera: Camera
    grid: GridSettings
    views: ViewSphereSpec
    seed: int = 0

    @classmethod
    def from_config(cls, config: Mapping) -> "RenderSpec":
        """From the plain data of the config (its ``sensor``, ``grid``, ``viewsphere`` and
        ``seed``)."""
        return cls(Camera.from_config(config["sensor"]), GridSettings.from_config(config["grid"]),
                   ViewSphereSpec.from_config(config["viewsphere"]), config["seed"])


def load_renders(path: str | Path) -> Renders:
    z = load_npz(path, what="render cache")
    if "schema" not in z or str(z["schema"]) != "nbv-renders/1":
        raise NBVError(f"render cache {path}: not an nbv-renders/1 file")
    w, h, fx, fy, cx, cy, near, far = z["intrinsics"].tolist()
    cam = Camera(int(w), int(h), fx, fy, cx, cy, near, far)
    gp = z["grid_params"].tolist()
    spec = GridSpec(tuple(z["grid_origin"].tolist()), float(z["voxel_size"]), int(z["resolution"]),
                    *gp)
    return Renders(z["positions"], z["rotations"], int(z["n_classes"]), z["initial_ids"],
                   z["points"], z["offsets"], z["codes"], spec, cam)


def render_object(mesh: CleanMesh, spec: RenderSpec, name: str, progress: bool = True,
                  timer: Timer | None = None):
    """Render every view of the sphere of ``spec``; returns (the arrays of the cache file, the
    initial views dropped as collisions)."""
    t = timer or Timer()
    cam = spec.camera
    grid = GridSpec.for_extent(mesh.vertices.min(0), mesh.vertices.max(0), spec.grid)
    cls_pos, init_pos = view_set(spec.views)
    with t("scene"):
        rend = Renderer(mesh, cam)
    clear_c = rend.clearance(cls_pos)
    min_clear = float(spec.views.min_clearance)
    if (clear_c < min_clear).any():
        bad = np.flatnonzero(clear_c < min_clear).tolist()
        raise NBVError(f"object {name}: class views {bad} collide with the object (clearance "
                       f"{clear_c.min():.3f} m < {min_clear} m); raise viewsphere.radius")
    keep = rend.clearance(init_pos) >= min_clear
    positions, rotations = poses(np.concatenate([cls_pos, init_pos[keep]]))
    centres = grid.centres
    pts, codes = [], np.zeros((len(positions), grid.resolution ** 3), dtype=np.int8)
    for v in tqdm(range(len(positions)), desc=f"render {name}", unit="view", disable=not progress,
                  mininterval=2.0):
        with t("raycast"):
            per = rend.render(positions[v], rotations[v], rng=object_seed(spec.seed, name, v))
        with t("grid_codes"):
            codes[v] = update_codes(grid, cam, per, centres)
        pts.append(per.points)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in pts])]).astype(np.int64)
    arrays = dict(
        schema=np.array("nbv-renders/1"), positions=positions, rotations=rotations,
        n_classes=np.array(len(cls_pos)), initial_ids=np.flatnonzero(keep).astype(np.int32),
        points=np.concatenate(pts).astype(np.float32), offsets=offsets, codes=codes,
        grid_origin=np.array(grid.origin), voxel_size=np.array(grid.voxel_size),
        resolution=np.array(grid.resolution),
        grid_params=np.array([grid.p_hit, grid.p_miss, grid.p_min, grid.p_max]),
        intrinsics=np.array([cam.width, cam.height, cam.fx, cam.fy, cam.ppx, cam.ppy, cam.near, cam.far]))
    return arrays, int((~keep).sum())
