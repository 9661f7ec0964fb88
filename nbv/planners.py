"""Next-best-view planners behind one interface: networks, the oracle, random and classic utilities.

Every planner maps a :class:`State` to a class index in ``0..C-1`` (C = 14 candidate views on the
view sphere): ``planner.select(state)``. Planners that rank the candidates expose
``scores(state) -> (C,)`` and select its argmax (ties: the lowest index). Every planner is a pure
function of the state: the same state gives the same view (``random`` too: it is seeded by the
state). The state is

* ``prob`` (R, R, R) occupancy probabilities of the grid M (0.5 = unknown, see :mod:`nbv.grid`);
* ``visited``: the class indices visited so far (the initial view is not a class);
* ``episode``: the reconstruction's index (seeds ``random``);
* ``truth``: the ground truth (:class:`Truth`), which only the oracle reads.

Planners

``network`` (NBV-Net, VoxNet, FC)
    argmax of the logits of one forward pass on the grid, quantised as in training (uint8 p*254).
``oracle`` (constraints on) / ``oracle_free`` (off)
    Ground-truth coverage gain g(c) = |seen(P_acu ∪ z_c) ∩ W| − |seen(P_acu) ∩ W| (exact, bit
    masks of :mod:`nbv.coverage`), under the paper's constraints overlap(z_c, P_acu) > thresh and
    ≥ min_keypoints ISS keypoints of z_c in the overlap, and g > 0 (Algorithm 1, line by line as in
    :mod:`nbv.oracle`). Where no candidate qualifies it falls back to the largest unconstrained
    gain (counted in ``fallbacks``).
``random``
    Uniform among the unvisited classes (all classes once every class is visited), with a
    generator seeded by (seed, episode, visited views).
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

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .coverage import popcount
from .grid import GridSpec
from .io import NBVError
from .render import Camera
from .shards import dequantise, quantise

log = logging.getLogger("nbv.planners")


# ----------------------------------------------------------------------------------- the state

@dataclass
class Truth:
    """Ground truth of one reconstruction state (bit masks over W and over the lattice cells U).

    ``seen`` (C, |W|/8): reference points each candidate sees (already AND the reference);
    ``cells`` (C, |U|/8) and ``n_cells`` (C,): each candidate's filtered points; ``kp`` (C, |U|/8):
    its ISS keypoint cells; ``acc_seen`` / ``acc_near``: P_acu's seen points and the cells within
    gap of it; ``thresh_overlap``, ``min_keypoints``: the paper's constraints.
    """

    seen: np.ndarray
    cells: np.ndarray
    n_cells: np.ndarray
    kp: np.ndarray
    acc_seen: np.ndarray
    acc_near: np.ndarray
    thresh_overlap: float = 0.5
    min_keypoints: int = 3

    def coverage_count(self) -> int:
        return int(popcount(self.acc_seen))

    def gains(self) -> np.ndarray:
        """(C,) number of reference points each candidate would add to P_acu."""
        return popcount(self.seen | self.acc_seen, axis=1) - self.coverage_count()

    def valid(self) -> np.ndarray:
        """(C,) the paper's overlap and keypoint constraints."""
        ov_n = popcount(self.cells & self.acc_near, axis=1)
        ov = np.where(self.n_cells > 0, ov_n / np.maximum(self.n_cells, 1), 0.0)
        kp = popcount(self.kp & self.acc_near, axis=1)
        return (ov > self.thresh_overlap) & (kp >= self.min_keypoints)


@dataclass
class State:
    prob: np.ndarray
    visited: tuple[int, ...] = ()
    episode: int = 0
    truth: Truth | None = None


class Planner:
    """``select(state) -> class index``; rankers override ``scores``."""

    name = "planner"
    kind = "planner"
    needs_truth = False

    def scores(self, state: State) -> np.ndarray:
        raise NotImplementedError

    def select(self, state: State) -> int:
        return int(np.argmax(self.scores(state)))


# ----------------------------------------------------------------------------------- oracle

class OraclePlanner(Planner):
    """Ground-truth coverage gain; ``constraints=True`` applies the paper's (see module doc)."""

    kind = "oracle"
    needs_truth = True

    def __init__(self, constraints: bool = True, name: str | None = None):
        self.constraints = constraints
        self.name = name or ("oracle" if constraints else "oracle_free")
        self.fallbacks = 0

    def scores(self, state: State) -> np.ndarray:
        if state.truth is None:
            raise NBVError(f"planner {self.name}: needs the ground truth in the state")
        g = state.truth.gains().astype(np.float64)
        if self.constraints:
            g = np.where(state.truth.valid() & (g > 0), g, -1.0)
        return g

    def select(self, state: State) -> int:
        s = self.scores(state)
        if s.max() < 0:       # no candidate meets the constraints: best unconstrained gain
            self.fallbacks += 1
            return int(np.argmax(state.truth.gains()))
        return int(np.argmax(s))


# ----------------------------------------------------------------------------------- random

class RandomPlanner(Planner):
    kind = "random"

    def __init__(self, n_classes: int = 14, seed: int = 0, name: str = "random"):
        self.n, self.seed, self.name = n_classes, int(seed), name

    def select(self, state: State) -> int:
        rng = np.random.default_rng([self.seed, int(state.episode), len(state.visited),
                                     *map(int, state.visited)])
        free = [c for c in range(self.n) if c not in set(state.visited)] or list(range(self.n))
        return int(free[rng.integers(len(free))])


# ----------------------------------------------------------------------------------- ray casting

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
        if utility not in ("unknown_voxels", "entropy_ig"):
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
        occ = occ_ext[idx]
        before = np.cumsum(occ, axis=-1, dtype=np.int16) - occ   # occupied voxels strictly before
        if self.utility == "entropy_ig":
            q = np.where(unk, self.q_unknown, p).astype(np.float32)
            t = (1.0 - q)[idx]                                   # (C, N, L) transmittance
            vis = np.cumprod(t, axis=-1)
            vis = np.concatenate([np.ones_like(vis[..., :1]), vis[..., :-1]], axis=-1)
            h = entropy(p).astype(np.float32)[idx]
            vis[before > 0] = 0.0
            return (vis * h).sum(axis=(1, 2), dtype=np.float64)
        seen = (before == 0) & unk[idx]
        mask = np.zeros((idx.shape[0], self.rays.r3 + 1), dtype=bool)
        mask[self._rows[seen.ravel()], idx.ravel()[seen.ravel()]] = True
        return mask.sum(1).astype(np.float64)


# ----------------------------------------------------------------------------------- networks

def _s2d_weight(w: np.ndarray) -> np.ndarray:
    """Conv kernel (O, C, 3, 3, 3) -> (64C, 8O) matrix of the fused conv(k3, p1) + 2^3 max-pool.

    Rows: (Kd, Kh, Kw, pd, ph, pw, c) = 2^3 window offsets of the padded input's 2^3 phases;
    columns: (sd, sh, sw, o) = the sub-position inside the pooling window and the output channel.
    Conv output at 2i + s sums x_pad[2i + s + a] w[a] over a = 0..2; 2i + s + a = 2(i + K) + p.
    """
    O, C = w.shape[:2]
    big = np.zeros((2, 2, 2, 2, 2, 2, C, 2, 2, 2, O), np.float32)
    r = range(2)
    for Kd in r:
        for pd in r:
            for sd in r:
                a = 2 * Kd + pd - sd
                if not 0 <= a <= 2:
                    continue
                for Kh in r:
                    for ph in r:
                        for sh in r:
                            b = 2 * Kh + ph - sh
                            if not 0 <= b <= 2:
                                continue
                            for Kw in r:
                                for pw in r:
                                    for sw in r:
                                        c = 2 * Kw + pw - sw
                                        if 0 <= c <= 2:
                                            big[Kd, Kh, Kw, pd, ph, pw, :, sd, sh, sw, :] = w[:, :, a, b, c].T
    return big.reshape(64 * C, 8 * O)


class _Block:
    """relu(maxpool2(conv3d(x, k3, s1, p1))) on a channels-last (D, D, D, C) array: one GEMM.

    Pooling windows whose whole 4^3 x C receptive field holds one value v (common: large regions
    of a grid are uniformly unknown or free) skip the GEMM: their 8 conv outputs are v * Σw, so the
    window's output is relu(max_s(v * S_s) + b) with S_s the kernel sums of sub-position s.
    """

    def __init__(self, w: np.ndarray, b: np.ndarray, D: int):
        O, C = w.shape[:2]
        self.wb, self.b, self.O, self.C, self.D = _s2d_weight(w), b.astype(np.float32), O, C, D
        S = self.wb.sum(0).reshape(8, O)
        self.smax, self.smin = S.max(0), S.min(0)
        h, d2 = D // 2, D // 2 + 1
        self.xp = np.zeros((D + 2, D + 2, D + 2, C), np.float32)
        self.ph = np.empty((d2, d2, d2, 2, 2, 2, C), np.float32)
        self.P = np.empty((h, h, h, 2, 2, 2, 2, 2, 2, C), np.float32)
        self.out = np.empty((h ** 3, O), np.float32)

    def _pool(self, y: np.ndarray) -> np.ndarray:
        O = self.O
        m = np.maximum(y[:, :4 * O], y[:, 4 * O:])
        m = np.maximum(m[:, :2 * O], m[:, 2 * O:])
        return np.maximum(m[:, :O], m[:, O:])

    def __call__(self, x: np.ndarray) -> np.ndarray:
        D, C, O, h, d2 = self.D, self.C, self.O, self.D // 2, self.D // 2 + 1
        self.xp[1:-1, 1:-1, 1:-1] = x
        np.copyto(self.ph, self.xp.reshape(d2, 2, d2, 2, d2, 2, C).transpose(0, 2, 4, 1, 3, 5, 6))
        for Kd in range(2):
            for Kh in range(2):
                for Kw in range(2):
                    self.P[:, :, :, Kd, Kh, Kw] = self.ph[Kd:Kd + h, Kh:Kh + h, Kw:Kw + h]
        P = self.P.reshape(h ** 3, 64 * C)
        lo, hi = P.min(1), P.max(1)
        uni = lo == hi
        out = self.out
        if uni.all():
            m = np.empty((h ** 3, O), np.float32)
        elif not uni.any():
            m = self._pool(P @ self.wb)
        else:
            m = np.empty((h ** 3, O), np.float32)
            nz = np.flatnonzero(~uni)
            m[nz] = self._pool(P[nz] @ self.wb)
        if uni.any():
            v = lo[uni][:, None]
            m[uni] = np.maximum(v * self.smax, v * self.smin)
        np.add(m, self.b, out=out)
        np.maximum(out, 0, out=out)
        return out.reshape(h, h, h, O)


class FastNBVNet:
    """Exact NumPy inference of a stride-1 :class:`nbv.models.NBVNet` (eval mode) on one grid.

    Each conv + pool + ReLU block is one GEMM on a space-to-depth lowering (no 32^3 x C activation);
    fc1's columns are permuted once to read the channels-last features. ~3-4x faster than eager
    PyTorch on one grid; :func:`load_network` checks it against the module before using it.
    """

    def __init__(self, model):
        convs = (model.conv1, model.conv2, model.conv3)
        sizes = (32, 16, 8)
        self.blocks = [_Block(c.weight.detach().cpu().numpy(), c.bias.detach().cpu().numpy(), s)
                       for c, s in zip(convs, sizes)]
        O = model.conv3.out_channels
        w1 = model.fc1.weight.detach().cpu().numpy()
        w1 = w1.reshape(-1, O, 64).transpose(0, 2, 1).reshape(w1.shape[0], -1)
        fcs = [(w1, model.fc1.bias)] + [(f.weight.detach().cpu().numpy(), f.bias)
                                        for f in (model.fc2, model.fc3, model.fc4, model.fc5)]
        self.fcs = [(np.ascontiguousarray(w.T, dtype=np.float32),
                     b.detach().cpu().numpy().astype(np.float32)) for w, b in fcs]

    def __call__(self, grid: np.ndarray) -> np.ndarray:
        x = np.asarray(grid, np.float32).reshape(32, 32, 32, 1)
        x = self.blocks[0](x)
        return self.tail(x)

    def tail(self, x: np.ndarray) -> np.ndarray:
        """Blocks 2-3 and the FC layers from block 1's channels-last (16, 16, 16, 10) output."""
        for blk in self.blocks[1:]:
            x = blk(x)
        z = x.reshape(1, -1)
        for i, (w, b) in enumerate(self.fcs):
            z = z @ w
            z += b
            if i < len(self.fcs) - 1:
                np.maximum(z, 0, out=z)
        return z[0]


class HybridNBVNet:
    """Block 1 by :func:`nbv.models.conv1_pool_relu` (the training code's fused conv + pool + ReLU,
    a C kernel where it can be built), the rest by :class:`FastNBVNet`'s NumPy GEMMs."""

    def __init__(self, model, fast: FastNBVNet):
        import torch

        from .models import conv1_pool_relu

        self.torch, self.c1, self.f = torch, conv1_pool_relu, fast
        self.w, self.b = model.conv1.weight.detach(), model.conv1.bias.detach()

    def __call__(self, grid: np.ndarray) -> np.ndarray:
        t = self.torch.from_numpy(np.ascontiguousarray(grid, np.float32))[None, None]
        with self.torch.no_grad():
            y = self.c1(t, self.w, self.b)               # (1, C, 16, 16, 16), channels-last
        return self.f.tail(y[0].permute(1, 2, 3, 0).numpy())


class NetworkPlanner(Planner):
    """argmax of a trained network's logits on the quantised grid (as in training)."""

    kind = "network"

    def __init__(self, model, name: str, fast: bool = True, source: str = ""):
        import torch

        self.model, self.name, self.source = model.eval(), name, source
        self._torch = torch
        self.fast = None
        self.path = "torch"
        self.timing: dict = {}
        if fast and type(model).__name__ == "NBVNet" and getattr(model, "stride", 1) == 1:
            f = FastNBVNet(model)
            rng = np.random.default_rng(0)
            probe = dequantise(rng.integers(0, 255, (32, 32, 32), dtype=np.uint8))
            fast_flag, model.fast = model.fast, False     # the stock operators as reference
            try:
                with torch.no_grad():
                    ref = model(torch.from_numpy(probe)[None, None]).numpy()[0]
            finally:
                model.fast = fast_flag
            tol = dict(rtol=1e-4, atol=1e-4 * max(1.0, float(np.abs(ref).max())))
            cands = {}
            if np.allclose(f(probe), ref, **tol):
                cands["numpy"] = f
            try:
                from . import infer_kernels

                if infer_kernels.available():
                    k = infer_kernels.PackedNBVNet(model)
                    if np.allclose(k(probe), ref, **tol):
                        cands["kernel"] = k
            except Exception as e:  # noqa: BLE001 (an optional speed-up only)
                log.info("%s: C inference kernel unavailable (%s)", name, e)
            try:
                h = HybridNBVNet(model, f)
                if np.allclose(h(probe), ref, **tol):
                    cands["hybrid"] = h
            except Exception as e:  # noqa: BLE001 (an optional speed-up only)
                log.info("%s: hybrid path unavailable (%s)", name, e)
            if not cands:
                log.warning("%s: the NumPy fast path disagrees with torch; using torch", name)
            else:
                self.timing = self._race(cands)
                best = min(self.timing, key=self.timing.get)
                self.path = best.removesuffix("_ms")
                self.fast = cands.get(self.path)     # None: the module itself is fastest here

    def _race(self, cands: dict, rounds: int = 15) -> dict:
        """Best-of time (ms) of each implementation on a grid like the evaluation's (uniformly
        unknown, a free slab, an occupied block), interleaved round by round."""
        torch = self._torch
        g = np.full((32, 32, 32), 127, np.uint8)
        g[20:] = 102
        g[12:20, 8:24, 8:24] = 178
        x = dequantise(g)
        t = torch.from_numpy(x)[None, None]
        fns = {**{f"{k}_ms": (lambda f=f: f(x)) for k, f in cands.items()},
               "torch_ms": lambda: self.model(t)}
        best = {k: np.inf for k in fns}
        with torch.no_grad():
            for _ in range(rounds):
                for k, fn in fns.items():
                    a = time.perf_counter()
                    fn()
                    best[k] = min(best[k], (time.perf_counter() - a) * 1e3)
        return best

    def scores(self, state: State) -> np.ndarray:
        if self.path == "kernel":        # quantises while copying in (bit-identical)
            return self.fast.from_prob(state.prob).astype(np.float64)
        x = dequantise(quantise(state.prob))
        if self.fast is not None:
            return self.fast(x).astype(np.float64)
        with self._torch.no_grad():
            t = self._torch.from_numpy(np.ascontiguousarray(x, np.float32))[None, None]
            return self.model(t)[0].double().numpy()


def load_network(source: str | Path, name: str | None = None, fast: bool = True) -> NetworkPlanner:
    """A network planner from a training checkpoint (``best.pt``, loaded with weights_only=True)
    or an MLflow model URI (``runs:/...``, ``models:/...``, or a local MLflow model folder)."""
    import torch

    from .models import build

    s = str(source)
    p = Path(s)
    if p.is_file():
        try:
            ck = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as e:
            raise NBVError(f"checkpoint {p}: cannot be loaded ({type(e).__name__}: {e})") from e
        if not isinstance(ck, dict) or "model" not in ck:
            raise NBVError(f"checkpoint {p}: no 'model' state dict (not an nbv training checkpoint)")
        mname = ck.get("model_name") or name
        kw = {}
        if ck.get("config"):
            import json

            mc = dict(json.loads(ck["config"]).get("model") or {})
            mname = mname or mc.get("name")
            kw = {k: v for k, v in mc.items() if k not in ("_target_", "name")}
        if not mname:
            raise NBVError(f"checkpoint {p}: does not say which model it holds")
        model = build(mname, **kw)
        try:
            model.load_state_dict(ck["model"])
        except RuntimeError as e:
            raise NBVError(f"checkpoint {p}: weights do not fit model {mname} ({e})") from e
        return NetworkPlanner(model, name or mname, fast=fast, source=str(p))
    if p.is_dir() or "://" in s or s.startswith(("runs:/", "models:/")):
        import mlflow.pytorch

        from . import tracking

        tracking._mlflow()
        try:
            model = mlflow.pytorch.load_model(s, map_location="cpu")
        except Exception as e:
            raise NBVError(f"MLflow model {s}: cannot be loaded ({type(e).__name__}: {e})") from e
        return NetworkPlanner(model, name or type(model).__name__.lower(), fast=fast, source=s)
    raise NBVError(f"model {s}: no such checkpoint file or MLflow model")


# ----------------------------------------------------------------------------------- factory

CLASSIC = ("unknown_voxels", "entropy_ig")


def make_planners(names, models: dict, rays_factory, n_classes: int, seed: int,
                  unknown_tol: float = 0.01, fast_nbvnet: bool = True,
                  exclude_visited: bool = True, ig_unknown_occupancy: float = 0.2) -> list[Planner]:
    """Planners by name, in order; ``models`` maps a network name to its checkpoint / MLflow URI
    (names of the list that are neither a known planner nor in ``models`` are skipped with a
    warning); ``rays_factory()`` builds the shared :class:`RayTable` on first use."""
    out: list[Planner] = []
    rays = None
    for n in names:
        if n == "oracle":
            out.append(OraclePlanner(True))
        elif n == "oracle_free":
            out.append(OraclePlanner(False))
        elif n == "random":
            out.append(RandomPlanner(n_classes, seed))
        elif n in CLASSIC:
            rays = rays or rays_factory()
            out.append(UtilityPlanner(rays, n, unknown_tol, exclude_visited=exclude_visited,
                                      unknown_occupancy=ig_unknown_occupancy))
        elif models.get(n):
            out.append(load_network(models[n], n, fast=fast_nbvnet))
        else:
            log.warning("planner %s: no model given (eval.models.%s=PATH); skipped", n, n)
    for n, src in models.items():      # networks given but not listed
        if src and n not in names:
            out.append(load_network(src, n, fast=fast_nbvnet))
    if not out:
        raise NBVError("no planner to evaluate: check eval.planners and eval.models")
    return out
