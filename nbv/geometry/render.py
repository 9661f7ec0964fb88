"""Depth rendering by Open3D ray casting (CPU, headless).

Camera model: pinhole, OpenCV convention (camera frame x right, y down, z forward), intrinsics in
pixels. A pixel (u, v) has the ray direction d_cam = ((u - cx) / fx, (v - cy) / fy, 1), so the
ray parameter of a hit is its z-depth in metres. Range image -> camera-frame points
(t * d_cam) -> world-frame points (R @ p_cam + position).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..io import NBVError
from .mesh import CleanMesh, o3d


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics (pixels) and depth limits (metres)."""

    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0
    cx: float | None = None
    cy: float | None = None
    near: float = 0.05
    far: float = 3.5
    noise_base: float = 0.0
    noise_quad: float = 0.0

    @property
    def ppx(self) -> float:
        return (self.width - 1) / 2 if self.cx is None else float(self.cx)

    @property
    def ppy(self) -> float:
        return (self.height - 1) / 2 if self.cy is None else float(self.cy)

    @classmethod
    def from_config(cls, s: Mapping) -> "Camera":
        """The camera of the plain data of ``sensor`` (``noise: {base, quad}`` nested), checked."""
        c = cls(int(s["width"]), int(s["height"]), float(s["fx"]), float(s["fy"]),
                None if s["cx"] is None else float(s["cx"]),
                None if s["cy"] is None else float(s["cy"]), float(s["near"]), float(s["far"]),
                float(s["noise"]["base"]), float(s["noise"]["quad"]))
        if c.width < 8 or c.height < 8 or c.fx <= 0 or c.fy <= 0:
            raise NBVError(f"sensor: bad intrinsics {c}")
        if not 0 < c.near < c.far:
            raise NBVError(f"sensor: need 0 < near < far, got near={c.near} far={c.far}")
        return c

    def project(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) -> integer pixel (u, v), nearest pixel centre."""
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(self.fx * p_cam[:, 0] / z + self.ppx)
            v = np.rint(self.fy * p_cam[:, 1] / z + self.ppy)
        return u, v


@dataclass
class Perception:
    """One rendered view. ``depth`` (H, W) float32 z-depth in metres, ``inf`` where no valid hit;
    ``points`` (N, 3) float32 world-frame hits; ``position``/``rotation`` the pose (camera->world)."""

    depth: np.ndarray
    points: np.ndarray
    position: np.ndarray
    rotation: np.ndarray


class Renderer:
    """Ray-casting depth renderer for one mesh (world frame)."""

    def __init__(self, mesh: CleanMesh, camera: Camera):
        O = o3d()
        self.camera = camera
        self.scene = O.t.geometry.RaycastingScene()
        self.scene.add_triangles(O.core.Tensor(mesh.vertices.astype(np.float32)),
                                 O.core.Tensor(mesh.triangles.astype(np.uint32)))
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        self.corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                 for z in (lo[2], hi[2])])
        W, H = camera.width, camera.height
        uu, vv = np.meshgrid(np.arange(W), np.arange(H))
        self._dirs = np.stack([(uu - camera.ppx) / camera.fx, (vv - camera.ppy) / camera.fy,
                               np.ones_like(uu, dtype=float)], axis=-1).astype(np.float32)

    def clearance(self, positions: np.ndarray) -> np.ndarray:
        """Distance (metres) from each position to the mesh surface."""
        O = o3d()
        q = O.core.Tensor(np.asarray(positions, dtype=np.float32))
        return self.scene.compute_distance(q).numpy()

    def _roi(self, position: np.ndarray, rotation: np.ndarray) -> tuple[int, int, int, int]:
        """Pixel rectangle that contains the projected bounding box (all possible hits)."""
        c = self.camera
        pc = (self.corners - position) @ rotation
        if (pc[:, 2] <= 1e-6).any():  # box straddles the camera plane: cast everything
            return 0, c.width, 0, c.height
        u, v = c.fx * pc[:, 0] / pc[:, 2] + c.ppx, c.fy * pc[:, 1] / pc[:, 2] + c.ppy
        u0, u1 = int(np.clip(np.floor(u.min()) - 1, 0, c.width)), int(np.clip(np.ceil(u.max()) + 2, 0, c.width))
        v0, v1 = int(np.clip(np.floor(v.min()) - 1, 0, c.height)), int(np.clip(np.ceil(v.max()) + 2, 0, c.height))
        return u0, u1, v0, v1

    def render(self, position: np.ndarray, rotation: np.ndarray,
               rng: np.random.Generator | None = None) -> Perception:
        """Cast the rays of one view. Only pixels inside the projected bounding box are cast
        (the others cannot hit the object). Axial noise, when configured, needs ``rng``."""
        O = o3d()
        c = self.camera
        position = np.asarray(position, dtype=np.float64)
        rotation = np.asarray(rotation, dtype=np.float64)
        depth = np.full((c.height, c.width), np.inf, dtype=np.float32)
        u0, u1, v0, v1 = self._roi(position, rotation)
        if u1 > u0 and v1 > v0:
            d_cam = self._dirs[v0:v1, u0:u1].reshape(-1, 3)
            # einsum, not matmul: numpy's matmul of (N, 3) x (3, 3) is ~10x slower here
            d_w = np.einsum("ij,kj->ik", d_cam, rotation.astype(np.float32))
            rays = np.concatenate([np.broadcast_to(position.astype(np.float32), d_w.shape), d_w], 1)
            t = self.scene.cast_rays(O.core.Tensor(np.ascontiguousarray(rays)))["t_hit"].numpy()
            if c.noise_base > 0 or c.noise_quad > 0:
                if rng is None:
                    raise NBVError("sensor.noise is on: rendering needs a seeded generator")
                ok = np.isfinite(t)
                sigma = c.noise_base + c.noise_quad * (t[ok] - 0.4) ** 2
                t[ok] = t[ok] + rng.normal(0.0, 1.0, ok.sum()).astype(np.float32) * sigma
            t[(t < c.near) | (t > c.far)] = np.inf
            depth[v0:v1, u0:u1] = t.reshape(v1 - v0, u1 - u0)
        ok = np.isfinite(depth)
        p_cam = self._dirs[ok] * depth[ok][:, None]
        points = (np.einsum("ij,kj->ik", p_cam.astype(np.float64), rotation) + position).astype(np.float32)
        return Perception(depth, points, position, rotation)
