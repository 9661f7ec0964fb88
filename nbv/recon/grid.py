"""The probabilistic occupancy grid (the partial model M).

The grid is a cube of ``resolution``^3 voxels centred on the object (world frame), of side
``(1 + 2 * margin) * largest extent``. Voxel (i, j, k) has its centre at
``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel_size``; arrays are indexed [x, y, z].

Update model, one perception at a time, in log-odds (probability 0.5 = log-odds 0 = unknown):

* occupied (hit): the voxel holds at least one end point of the perception;
* free (miss): otherwise, if the ray through the voxel centre passes the whole voxel before it
  ends, i.e. the centre projects into the image, lies beyond ``near``, and
  ``z_centre + voxel_size / 2 < depth(pixel)`` (``depth`` is infinite for rays that hit nothing,
  which are free up to ``far``);
* no update: everything else (behind the surface, outside the field of view).

A hit adds logit(p_hit), a miss adds logit(p_miss), and the log-odds are clamped to
[logit(p_min), logit(p_max)] after every perception, so integration is order-dependent and must
be done in the order the views were visited (:func:`apply_update`, :func:`integrate`). This module
is the only place the update is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Mapping

import numpy as np

from ..geometry.render import Camera, Perception
from ..io import NBVError
from ..specs import known

HIT, MISS, NONE = 1, -1, 0


def logit(p: float) -> float:
    return float(np.log(p / (1 - p)))


@dataclass(frozen=True)
class GridSettings:
    """The grid of the config (``grid.*``): ``resolution`` voxels a side over a cube ``margin`` of
    the object's largest extent wider on every side, and the sensor model's probabilities.
    Values as the config gives them; :meth:`GridSpec.for_extent` checks and converts them."""

    resolution: int = 32
    margin: float = 0.05
    p_hit: float = 0.7
    p_miss: float = 0.4
    p_min: float = 0.12
    p_max: float = 0.97

    @classmethod
    def from_config(cls, grid: Mapping) -> "GridSettings":
        """From the plain data of ``grid`` (keys it has no field for are ignored)."""
        return cls(**known(cls, grid))


@dataclass(frozen=True)
class GridSpec:
    """Geometry and sensor model of the grid (metres, world frame)."""

    origin: tuple[float, float, float]
    voxel_size: float
    resolution: int = 32
    p_hit: float = 0.7
    p_miss: float = 0.4
    p_min: float = 0.12
    p_max: float = 0.97

    @classmethod
    def for_extent(cls, lo: np.ndarray, hi: np.ndarray, grid: GridSettings) -> "GridSpec":
        """A cube centred on the box [lo, hi] with the margin of ``grid``."""
        r = int(grid.resolution)
        if r < 2:
            raise NBVError(f"grid.resolution={r}: must be >= 2")
        if not (0 < grid.p_min < 0.5 < grid.p_max < 1 and 0 < grid.p_miss < 0.5 < grid.p_hit < 1):
            raise NBVError("grid: need 0 < p_min < 0.5 < p_max < 1 and p_miss < 0.5 < p_hit")
        side = float(np.max(np.asarray(hi) - np.asarray(lo))) * (1 + 2 * float(grid.margin))
        centre = (np.asarray(lo) + np.asarray(hi)) / 2
        return cls(tuple(map(float, centre - side / 2)), side / r, r, float(grid.p_hit),
                   float(grid.p_miss), float(grid.p_min), float(grid.p_max))

    @property
    def centres(self) -> np.ndarray:
        """(R^3, 3) voxel centres, C order over [x, y, z]."""
        r = self.resolution
        ijk = np.stack(np.meshgrid(np.arange(r), np.arange(r), np.arange(r), indexing="ij"), -1)
        return np.asarray(self.origin) + (ijk.reshape(-1, 3) + 0.5) * self.voxel_size

    @property
    def l_hit(self) -> float:
        return logit(self.p_hit)

    @property
    def l_miss(self) -> float:
        return logit(self.p_miss)

    @cached_property
    def l_bounds(self) -> tuple[float, float]:
        return logit(self.p_min), logit(self.p_max)

    @cached_property
    def update_table(self) -> np.ndarray:
        """Log-odds increment indexed by update code: [0] none, [1] hit, [-1] miss."""
        return np.array([0.0, self.l_hit, self.l_miss])

    def voxel_index(self, points: np.ndarray) -> np.ndarray:
        """Flat voxel index of each point, -1 outside the grid."""
        ijk = np.floor((np.asarray(points, np.float64) - self.origin) / self.voxel_size).astype(np.int64)
        r = self.resolution
        inside = ((ijk >= 0) & (ijk < r)).all(1)
        flat = np.full(len(ijk), -1, dtype=np.int64)
        flat[inside] = np.ravel_multi_index(ijk[inside].T, (r, r, r))
        return flat


def update_codes(spec: GridSpec, camera: Camera, perception: Perception,
                 centres: np.ndarray | None = None) -> np.ndarray:
    """Per-voxel update of one perception: int8 (R^3,) of HIT / MISS / NONE (see module doc)."""
    centres = spec.centres if centres is None else centres
    pc = np.einsum("ij,jk->ik", centres - perception.position, perception.rotation)  # world -> camera
    u, v = camera.project(pc)
    z = pc[:, 2]
    inview = (z > camera.near) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    codes = np.zeros(len(centres), dtype=np.int8)
    idx = np.flatnonzero(inview)
    d = perception.depth[v[idx].astype(np.int64), u[idx].astype(np.int64)]
    d = np.where(np.isfinite(d), d, camera.far)
    free = z[idx] + spec.voxel_size / 2 < d
    codes[idx[free]] = MISS
    hit = spec.voxel_index(perception.points)
    codes[np.unique(hit[hit >= 0])] = HIT
    return codes


def apply_update(spec: GridSpec, logodds: np.ndarray, codes: np.ndarray) -> None:
    """Integrate one perception's update codes (int8 (R^3,), :func:`update_codes`) into the
    float64 log-odds ``logodds`` in place: + logit(p_hit) / logit(p_miss), then clamp."""
    logodds += spec.update_table[np.asarray(codes).astype(np.int64)]
    np.clip(logodds, *spec.l_bounds, out=logodds)


def integrate(spec: GridSpec, codes_seq, logodds: np.ndarray | None = None) -> np.ndarray:
    """Sequential in-order log-odds integration of per-view update codes; returns log-odds."""
    r3 = spec.resolution ** 3
    L = np.zeros(r3, dtype=np.float64) if logodds is None else logodds.astype(np.float64, copy=True)
    for c in codes_seq:
        apply_update(spec, L, c)
    return L


def probabilities(spec: GridSpec, logodds: np.ndarray) -> np.ndarray:
    """Log-odds (R^3,) -> occupancy probabilities (R, R, R) float64."""
    r = spec.resolution
    return (1.0 / (1.0 + np.exp(-logodds))).reshape(r, r, r)
