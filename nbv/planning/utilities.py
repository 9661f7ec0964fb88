"""Classic volumetric utilities on the probabilistic grid, by ray casting.

``unknown_voxels`` (Vasquez-Gomez et al. style volumetric utility)
    U_a(c) = | ∪_{r ∈ rays(c)} { v_i(r) : |p(v_i) − 0.5| ≤ tol and p(v_j) ≤ 0.5 + tol ∀ j < i } |:
    the number of distinct unknown voxels a candidate's rays reach before their first occupied
    voxel (the occupied voxel itself is seen, nothing behind it).
``entropy_ig`` (Isler et al. 2016 "occlusion aware", Delmerico et al. 2018)
    U_b(c) = Σ_{r ∈ rays(c)} Σ_{i < s(r)}  H(p_i) · Π_{j < i} (1 − q_j),
    H(p) = −p log2 p − (1 − p) log2 (1 − p): the entropy of every voxel a ray traverses, weighted by
    its visibility, the probability that the ray reaches it (the product of (1 − q) over the voxels
    before it, with q_j = p_j for observed voxels and q_j = ``unknown_occupancy`` (default 0.2) for
    unknown ones), and rays stop at their first occupied voxel s(r) (p > 0.5 + tol; it is counted,
    nothing behind it). A view that sees only certain voxels (p ∈ {0, 1}) gains exactly 0. Voxels at
    the grid's clamping bounds (0.12 / 0.97) keep a small entropy, as in OctoMap-based planners.
    ``unknown_occupancy=0.5`` is the literal formula with unknown space at its prior 0.5: on our
    tight 32^3 grids, where a voxel seen free once has p = 0.4 (0.97 bits, more transparent than an
    unknown one), visibility through unknown space then decays as 0.5^k and the utility prefers
    views next to the ones already taken (measured: the box test below fails with it).

As search-based planners that know where they have been, the classic utilities score only the
unvisited candidates (``exclude_visited``, on by default; all once every class is visited); the
networks, as in the paper, choose among all 14 and a repeat ends a paper-protocol episode.

Ray casting (shared by the classic utilities, vectorised): for each candidate, ``side``²
rays through a regular pixel lattice over the image-space box of the grid cube (clipped to the
image); each ray is sampled every ``step`` voxels between its entry into and exit from the cube,
the samples are mapped to voxel indices, consecutive repeats dropped and the rays packed into one
(C, rays, L) index table, padded with a sentinel voxel of p = 0 (H = 0, fully transparent). The
table depends only on the grid spec, the camera and the candidates and is built once; a decision is
then gathers, a cumulative product and sums in NumPy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.render import Camera
from ..io import NBVError
from ..recon.grid import GridSpec
from .base import Planner, State

CLASSIC = ("unknown_voxels", "entropy_ig")
"""The classic utilities' planner names."""


@dataclass
class RayTable:
    """Per-candidate voxel traversal of a lattice of rays (see module doc).

    ``idx`` int32 (C, N, L): flat voxel indices in the order each ray meets them, padded with the
    sentinel ``R^3``; ``n_rays`` (C,) rays that cross the grid.
    """

    idx: np.ndarray
    n_rays: np.ndarray
    r3: int

    @classmethod
    def build(cls, spec: GridSpec, camera: Camera, positions: np.ndarray, rotations: np.ndarray,
              side: int = 32, step: float = 0.33) -> "RayTable":
        if side < 1 or not 0 < step <= 1:
            raise NBVError(f"eval.rays: side={side} must be >= 1 and 0 < step={step} <= 1")
        r = spec.resolution
        lo = np.asarray(spec.origin, np.float64)
        hi = lo + r * spec.voxel_size
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        ds = step * spec.voxel_size
        n_samp = int(np.ceil(np.sqrt(3) * r / step)) + 2
        tables = []
        for pos, rot in zip(np.asarray(positions, float), np.asarray(rotations, float)):
            pc = (corners - pos) @ rot
            if (pc[:, 2] <= 1e-6).any():
                u0, u1, v0, v1 = 0, camera.width - 1, 0, camera.height - 1
            else:
                u = camera.fx * pc[:, 0] / pc[:, 2] + camera.ppx
                v = camera.fy * pc[:, 1] / pc[:, 2] + camera.ppy
                u0, u1 = np.clip([u.min(), u.max()], 0, camera.width - 1)
                v0, v1 = np.clip([v.min(), v.max()], 0, camera.height - 1)
            uu, vv = np.meshgrid(np.linspace(u0, u1, side), np.linspace(v0, v1, side))
            d = np.stack([(uu.ravel() - camera.ppx) / camera.fx, (vv.ravel() - camera.ppy) / camera.fy,
                          np.ones(side * side)], 1) @ rot.T
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (lo - pos) / d
                t2 = (hi - pos) / d
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            tmin = np.maximum(tmin, camera.near)
            tmax = np.minimum(tmax, camera.far)
            hit = tmax > tmin
            d, tmin, tmax = d[hit], tmin[hit], tmax[hit]
            t = tmin[:, None] + (np.arange(n_samp) + 0.5) * ds
            pts = pos + t[..., None] * d[:, None, :]
            flat = spec.voxel_index(pts.reshape(-1, 3)).reshape(t.shape)
            flat[(t > tmax[:, None]) | (flat < 0)] = -1
            dup = np.zeros_like(flat, dtype=bool)
            dup[:, 1:] = flat[:, 1:] == flat[:, :-1]
            flat[dup] = -1
            keep = flat >= 0
            order = np.argsort(~keep, axis=1, kind="stable")
            packed = np.take_along_axis(flat, order, 1)
            packed[packed < 0] = r ** 3
            tables.append(packed[:, :max(1, int(keep.sum(1).max(initial=1)))])
        N = max(len(t) for t in tables)
        L = max(t.shape[1] for t in tables)
        idx = np.full((len(tables), N, L), r ** 3, dtype=np.int32)
        for c, tb in enumerate(tables):
            idx[c, :tb.shape[0], :tb.shape[1]] = tb
        return cls(idx, np.array([len(t) for t in tables]), r ** 3)


def entropy(p: np.ndarray) -> np.ndarray:
    """Binary entropy in bits, 0 at p = 0 and p = 1."""
    p = np.asarray(p, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
    return np.where((p > 0) & (p < 1), h, 0.0)


class UtilityPlanner(Planner):
    """Classic utilities on the probabilistic grid by ray casting (formulas in the module doc)."""

    kind = "classic"

    def __init__(self, rays: RayTable, utility: str, unknown_tol: float = 0.01,
                 name: str | None = None, exclude_visited: bool = True,
                 unknown_occupancy: float = 0.2):
        if not 0 <= unknown_occupancy < 1:
            raise NBVError(f"eval.ig_unknown_occupancy={unknown_occupancy}: must be in [0, 1)")
        self.q_unknown = float(unknown_occupancy)
        if utility not in CLASSIC:
            raise NBVError(f"utility {utility!r}: expected unknown_voxels or entropy_ig")
        self.rays, self.utility, self.tol = rays, utility, float(unknown_tol)
        self.name = name or utility
        self.exclude_visited = exclude_visited
        C = rays.idx.shape[0]
        self._rows = np.repeat(np.arange(C), rays.idx.shape[1] * rays.idx.shape[2])

    def _ext(self, prob: np.ndarray) -> np.ndarray:
        p = np.asarray(prob, np.float64).ravel()
        if p.size != self.rays.r3:
            raise NBVError(f"grid of {p.size} voxels, ray table built for {self.rays.r3}")
        return np.append(p, 0.0)          # sentinel: empty, transparent, zero entropy

    def scores(self, state: State) -> np.ndarray:
        u = self.utility_values(state)
        if self.exclude_visited and state.visited and len(state.visited) < len(u):
            u = u.copy()
            u[list(state.visited)] = -np.inf
        return u

    def utility_values(self, state: State) -> np.ndarray:
        """(C,) the utility of every candidate, visited or not."""
        p = self._ext(state.prob)
        idx = self.rays.idx
        unk = (np.abs(p - 0.5) <= self.tol)
        unk[-1] = False
        occ_ext = p > 0.5 + self.tol
        if self.utility == "entropy_ig":
            # an occupied voxel passes nothing on: with its transmittance 0 the running product
            # is exactly 0 behind it (and exactly the products of the others before it), which
            # is the ray stopping at its first occupied voxel without counting them
            q = np.where(unk, self.q_unknown, p).astype(np.float32)
            t = np.where(occ_ext, np.float32(0.0), np.float32(1.0) - q)[idx]   # (C, N, L)
            vis = np.cumprod(t, axis=-1)
            vis = np.concatenate([np.ones_like(vis[..., :1]), vis[..., :-1]], axis=-1)
            h = entropy(p).astype(np.float32)[idx]
            return (vis * h).sum(axis=(1, 2), dtype=np.float64)
        occ = occ_ext[idx]
        before = np.cumsum(occ, axis=-1, dtype=np.int16) - occ   # occupied voxels strictly before
        seen = (before == 0) & unk[idx]
        mask = np.zeros((idx.shape[0], self.rays.r3 + 1), dtype=bool)
        mask[self._rows[seen.ravel()], idx.ravel()[seen.ravel()]] = True
        return mask.sum(1).astype(np.float64)
