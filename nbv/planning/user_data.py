"""Plan one next-best view from a user's data: an occupancy grid, or the point clouds taken so far.

Frames and units: metres, the *object frame* (the grid cube centred on the object, z up); the
view sphere of ``viewsphere.*`` is centred on the cube's centre. A view is returned as its class
(0..C-1), its position, and its orientation as the camera->world rotation (columns: the camera's
x right, y down, z forward along the optical axis, which points at the cube's centre) and the
same as a quaternion (x, y, z, w).

Grids: our ``.npz`` files (a shard's or an evaluation's ``grids``, uint8 p x 254, one picked by
``index``; or one array), or a ``.npy`` of probabilities in [0, 1] (a real floating array: float16,
32 or 64, no NaN) or of uint8 codes; other dtypes (complex, bool, other integers, strings) are
refused. A cloud's sensor must be within ``sensor.far`` of its nearest point.
Clouds: PLY / PCD files (Open3D), one per view, with the sensor position of each. Each cloud is
turned back into a depth image of the configured sensor looking from its position at the cube's
centre and integrated as in the simulator: voxels with a point are hit, voxels in front of a
pixel's depth are free, and a pixel with no point is a ray that hit nothing (free up to
``sensor.far``), as the simulated sensor reports it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry.render import Camera, Perception
from ..geometry.viewsphere import ViewSphereSpec, class_positions, look_at
from ..io import NBVError
from ..recon.grid import GridSettings, GridSpec, apply_update, probabilities, update_codes
from ..shards import GRID_SCALE, dequantise



@dataclass
class Cube:
    """The grid's cube (metres, object frame): lower corner and side."""

    lo: np.ndarray
    side: float

    @property
    def centre(self) -> np.ndarray:
        return self.lo + self.side / 2

    @classmethod
    def around(cls, lo, hi, margin: float) -> "Cube":
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        side = float(np.max(hi - lo)) * (1 + 2 * margin)
        if not side > 0:
            raise NBVError(f"cube: empty extent {lo.tolist()} .. {hi.tolist()}")
        return cls((lo + hi) / 2 - side / 2, side)


def read_grid(path: str | Path, index: int = 0, resolution: int = 32) -> tuple[np.ndarray, list[int]]:
    """(probabilities (R, R, R) float32, visited classes) from a grid file (see the module doc);
    the visited classes come from a shard's ``visited`` record, else []."""
    p = Path(path)
    if not p.is_file():
        raise NBVError(f"grid {p}: no such file")
    visited: list[int] = []
    try:
        if p.suffix == ".npy":
            a = np.load(p, allow_pickle=False)
        elif p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as z:
                keys = list(z.files)
                key = "grids" if "grids" in keys else (keys[0] if len(keys) == 1 else None)
                if key is None:
                    raise NBVError(f"grid {p}: no 'grids' array (arrays: {', '.join(keys)})")
                a = z[key]
                if a.ndim == 4:
                    if not -len(a) <= index < len(a):
                        raise NBVError(f"grid {p}: --index {index} out of range (0..{len(a) - 1})")
                    if "visited" in keys:
                        visited = [int(v) for v in z["visited"][index] if v >= 0]
                    a = a[index]
        else:
            raise NBVError(f"grid {p}: expected a .npy or .npz file")
    except (ValueError, OSError) as e:
        raise NBVError(f"grid {p}: cannot be read ({e})") from e
    if a.dtype != np.uint8 and not np.issubdtype(a.dtype, np.floating):
        raise NBVError(f"grid {p}: dtype {a.dtype}; expected a real floating array of occupancy "
                       f"probabilities in [0, 1] (float16/32/64) or uint8 codes (p x {GRID_SCALE})")
    if a.shape != (resolution,) * 3:
        raise NBVError(f"grid {p}: shape {a.shape}, expected ({resolution}, {resolution}, "
                       f"{resolution}) (the network's grid.resolution)")
    if a.dtype == np.uint8:
        if a.max() > GRID_SCALE:
            raise NBVError(f"grid {p}: uint8 codes above {GRID_SCALE} (codes are p x {GRID_SCALE})")
        return dequantise(a), visited
    check_probabilities(a, f"grid {p}")
    return a.astype(np.float32), visited


def check_probabilities(a: np.ndarray, what: str) -> None:
    """Occupancy probabilities: every value a number in [0, 1]; NaN and infinities are named as
    such (checked before any conversion, which would warn)."""
    for bad, word in ((np.isnan(a), "NaN"), (np.isinf(a), "infinite")):
        if bad.any():
            raise NBVError(f"{what}: {int(bad.sum())} of {a.size} values are {word}; values must "
                           "be occupancy probabilities in [0, 1] (0.5: unknown)")
    lo, hi = float(a.min()), float(a.max())
    if lo < 0 or hi > 1:
        raise NBVError(f"{what}: values must be occupancy probabilities in [0, 1] "
                       f"(found {lo:.3g} .. {hi:.3g})")


def read_cloud(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a PLY / PCD file (metres, object frame): PLY with ``plyfile``
    (its vertex x, y, z; a tenth of Open3D's import time), PCD with Open3D."""
    p = Path(path)
    if not p.is_file():
        raise NBVError(f"cloud {p}: no such file")
    if p.suffix.lower() not in (".ply", ".pcd"):
        raise NBVError(f"cloud {p}: expected a .ply or .pcd point cloud")
    if p.suffix.lower() == ".ply":
        from plyfile import PlyData

        try:
            v = PlyData.read(str(p))["vertex"]
            pts = np.stack([np.asarray(v[k], np.float64) for k in ("x", "y", "z")], axis=1)
        except Exception as e:         # not a PLY, no vertex element, no x/y/z
            raise NBVError(f"cloud {p}: no points (or not a point cloud): "
                           f"{type(e).__name__}: {e}") from None
    else:
        from ..geometry.mesh import o3d

        pts = np.asarray(o3d().io.read_point_cloud(str(p)).points, np.float64)
    if len(pts) == 0:
        raise NBVError(f"cloud {p}: no points (or not a point cloud)")
    if not np.isfinite(pts).all():
        raise NBVError(f"cloud {p}: non-finite coordinates")
    return pts


def depth_image(points: np.ndarray, position: np.ndarray, rotation: np.ndarray,
                camera: Camera) -> np.ndarray:
    """The z-depth image (H, W) float32 (inf where no point) of ``points`` seen by ``camera`` at
    ``position`` with camera->world ``rotation``: the nearest point per pixel."""
    pc = (points - position) @ rotation
    u, v = camera.project(pc)
    z = pc[:, 2]
    ok = (z > camera.near) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    depth = np.full((camera.height, camera.width), np.inf, np.float32)
    flat = v[ok].astype(np.int64) * camera.width + u[ok].astype(np.int64)
    np.minimum.at(depth.reshape(-1), flat, z[ok].astype(np.float32))
    return depth


def grid_from_clouds(clouds: list[np.ndarray], sensors: list, grid: GridSettings, camera: Camera,
                     cube: Cube | None = None, names: list[str] | None = None
                     ) -> tuple[np.ndarray, Cube]:
    """Integrate the clouds, in order, into a fresh grid of ``grid`` seen by ``camera``:
    (probabilities (R, R, R), cube). The cube defaults to the clouds' extent with ``grid.margin``;
    a cloud with points outside it is refused (a wrong frame or sensor position shows this way)."""
    if not clouds or len(clouds) != len(sensors):
        raise NBVError("clouds: give one sensor position per cloud (--cloud FILE --sensor X,Y,Z)")
    names = names or [f"cloud {i}" for i in range(len(clouds))]
    if cube is None:
        allp = np.concatenate(clouds)
        cube = Cube.around(allp.min(0), allp.max(0), float(grid.margin))
    r = int(grid.resolution)
    g = grid
    spec = GridSpec(tuple(map(float, cube.lo)), cube.side / r, r, float(g.p_hit), float(g.p_miss),
                    float(g.p_min), float(g.p_max))
    positions = []
    for pts, s, name in zip(clouds, sensors, names):       # every cloud checked before any work
        outside = ((pts < cube.lo) | (pts > cube.lo + cube.side)).any(1)
        if outside.any():
            raise NBVError(f"{name}: {int(outside.sum())} of {len(pts)} points lie outside the grid "
                           f"cube {np.round(cube.lo, 4).tolist()} + {cube.side:.4g} m (object frame); "
                           "check the frame, or give --cube")
        pos = np.asarray(s, float)
        if pos.shape != (3,) or not np.isfinite(pos).all():
            raise NBVError(f"{name}: sensor position {s!r}: expected three numbers (metres)")
        if np.all((pos >= cube.lo) & (pos <= cube.lo + cube.side)):
            raise NBVError(f"{name}: sensor position {pos.tolist()} lies inside the grid cube")
        check_reach(pts, pos, camera.far, name)
        positions.append(pos)
    L = np.zeros(r ** 3, np.float64)
    centres = spec.centres
    for pts, pos in zip(clouds, positions):
        rot = look_at(pos, cube.centre)
        per = Perception(depth_image(pts, pos, rot, camera), pts.astype(np.float32), pos, rot)
        apply_update(spec, L, update_codes(spec, camera, per, centres))
    return probabilities(spec, L).astype(np.float32), cube


def check_reach(points: np.ndarray, position: np.ndarray, far: float, what: str) -> None:
    """The sensor sees no farther than ``sensor.far`` (the simulator drops hits beyond it): a
    position farther than that from every point of its cloud cannot have taken the cloud (a wrong
    unit or frame), and planning from it would be planning from nothing."""
    d = points - np.asarray(position, float)
    dist = float(np.hypot(np.hypot(d[:, 0], d[:, 1]), d[:, 2]).min())     # hypot: no overflow
    if dist > far:
        raise NBVError(f"{what}: the sensor is {dist:.4g} m from the nearest point of its cloud, "
                       f"beyond the sensor's reach (sensor.far={far:g} m); give the position in "
                       "metres, object frame (or --set sensor.far=... for a longer reach)")


def quaternion(R: np.ndarray) -> list[float]:
    """Rotation matrix -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method: the
    largest of the four squared components first, for accuracy; ``scipy.spatial.transform``
    gives the same, tests/test_plan.py checks it, but costs a third of a second to import)."""
    R = np.asarray(R, np.float64)
    t = np.trace(R)
    d = np.array([R[0, 0], R[1, 1], R[2, 2], t])
    k = int(np.argmax(d))
    if k == 3:
        w = np.sqrt(1.0 + t) / 2
        q = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 0.0]) / (4 * w)
        q[3] = w
    else:
        i, j, m = k, (k + 1) % 3, (k + 2) % 3
        v = np.sqrt(1.0 + R[i, i] - R[j, j] - R[m, m]) / 2
        q = np.zeros(4)
        q[i] = v
        q[j] = (R[j, i] + R[i, j]) / (4 * v)
        q[m] = (R[m, i] + R[i, m]) / (4 * v)
        q[3] = (R[m, j] - R[j, m]) / (4 * v)
    q /= np.linalg.norm(q)
    return (q if q[3] >= 0 else -q).tolist()


def view_of(c: int, vs: ViewSphereSpec, centre=(0.0, 0.0, 0.0)) -> dict:
    """Class ``c``'s pose (object frame, metres) on the view sphere ``vs`` around ``centre``."""
    pos = class_positions(vs.classes, int(vs.n_classes), float(vs.radius))[c] + np.asarray(centre)
    R = look_at(pos, np.asarray(centre, float))
    return {"class": int(c), "position_m": np.round(pos, 6).tolist(),
            "rotation_camera_to_world": np.round(R, 6).tolist(),
            "quaternion_xyzw": np.round(quaternion(R), 6).tolist()}


# a cloud's sensor within this fraction of the view sphere's radius of a class's position took
# that view: the class counts as visited (2 cm at the paper's 0.4 m, about a fifteenth of the
# distance between neighbouring classes at 14 classes)
AT_CLASS = 0.05


def classes_at(sensors, vs: ViewSphereSpec, centre=(0.0, 0.0, 0.0),
               tol: float | None = None) -> list[int | None]:
    """For each sensor position (metres, object frame), the view-sphere class whose position
    around ``centre`` lies within ``tol`` metres of it (default ``AT_CLASS`` × the radius), else
    None (a sensor off the sphere's classes)."""
    tol = AT_CLASS * float(vs.radius) if tol is None else float(tol)
    pos = class_positions(vs.classes, int(vs.n_classes), float(vs.radius)) + np.asarray(centre)
    out: list[int | None] = []
    for s in sensors:
        d = np.linalg.norm(pos - np.asarray(s, np.float64), axis=1)
        c = int(np.argmin(d))
        out.append(c if d[c] <= tol else None)
    return out


def next_best_view(prob: np.ndarray, planner, vs: ViewSphereSpec, visited=(), centre=(0.0, 0.0, 0.0),
                   unvisited_only: bool = True) -> dict:
    """The planner's next-best view for grid ``prob``: its view (:func:`view_of`), and for a
    network its outputs for every class (:func:`network_outputs`). ``unvisited_only``: the best
    class not in ``visited`` (the fixed-budget rule); else its own argmax, which may repeat a
    visited view."""
    from .base import State

    n = int(vs.n_classes)
    bad = [v for v in visited if not 0 <= int(v) < n]
    if bad:
        raise NBVError(f"visited: classes {bad} are not in 0..{n - 1}")
    st = State(np.asarray(prob, np.float32), tuple(int(v) for v in visited), 0, None,
               unvisited_only)
    c = int(planner.select(st))
    out = {"planner": planner.name, **view_of(c, vs, centre), "visited": list(st.visited)}
    if getattr(planner, "kind", "") == "network":
        out.update(network_outputs(planner, planner.scores(st)))
    return out


def network_outputs(planner, scores: np.ndarray) -> dict:
    """A network planner's outputs by their names: ``logits`` (one network's raw outputs), or an
    ensemble's ``mean_log_softmax`` (``vote_scores`` for a vote); ``probabilities``, the softmax
    of the logits (of the mean log-softmax: the members' normalised geometric mean) where the
    scores are of that kind; ``source``, the weights file that ran (the shipped ``.npz`` on the
    NumPy path, else the checkpoints given); ``backend``, the forward that ran (``numpy``,
    ``torch``, ``kernel``)."""
    s = np.asarray(scores, np.float64)
    rule = getattr(planner, "rule", None) if getattr(planner, "members", None) else None
    key = {None: "logits", "mean": "mean_log_softmax"}.get(rule, f"{rule}_scores")
    out = {key: np.round(s, 6).tolist()}
    if key in ("logits", "mean_log_softmax"):
        e = np.exp(s - s.max())
        out["probabilities"] = np.round(e / e.sum(), 6).tolist()
    out["source"] = str(getattr(planner, "source", ""))
    out["backend"] = str(getattr(planner, "path", ""))
    return out
