"""Algorithm 1 of the paper (dataset generation with resolution-optimal next-best-views), fast.

For each initial view: integrate z(v*) into P_acu (density-filtered, see :mod:`nbv.coverage`)
and the grid M, search the 14 classes for the largest coverage gain among the candidates whose
overlap with P_acu exceeds ``thresh_overlap`` and whose overlap holds at least ``min_keypoints``
ISS keypoints, save (M, v*), and repeat while Coverage(P_acu) < S_cov and iter < max_iter.

Deviations from the pseudo-code, both deliberate: where no candidate qualifies (or none gains
anything), line 24 would save the stale v* as a wrong label; the reconstruction ends instead and
nothing is saved for that state (counted as ``ended_no_candidate``). NARF features are replaced by
Open3D ISS keypoints of the candidate perception z' (filtered), counted inside the overlap region
(the part of z' within ``gap`` of P_acu). Ties in gain go to the lowest class index.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .coverage import ViewMasks, cell_centres, popcount
from .grid import GridSpec
from .mesh import o3d
from .shards import quantise


@dataclass
class OracleParams:
    gap: float = 0.005
    s_cov: float = 0.8
    max_iter: int = 10
    thresh_overlap: float = 0.5
    min_keypoints: int = 3
    leaf: float = 0.002
    iss: dict = field(default_factory=lambda: dict(salient_radius=0.012, non_max_radius=0.012,
                                                   gamma_21=0.975, gamma_32=0.975, min_neighbors=5))

    @classmethod
    def from_cfg(cls, c) -> "OracleParams":
        return cls(float(c.gap), float(c.s_cov), int(c.max_iter), float(c.thresh_overlap),
                   int(c.min_keypoints), float(c.leaf), dict(c.iss))


def iss_keypoint_cells(cells: np.ndarray, p: OracleParams) -> np.ndarray:
    """Lattice cells (subset of ``cells``) that are ISS keypoints of the filtered cloud."""
    if len(cells) < 4:
        return np.zeros((0, 3), np.int64)
    O = o3d()
    pcd = O.geometry.PointCloud(O.utility.Vector3dVector(cell_centres(cells, p.leaf)))
    with O.utility.VerbosityContextManager(O.utility.VerbosityLevel.Error):
        kp = O.geometry.keypoint.compute_iss_keypoints(pcd, **p.iss)
    pts = np.asarray(kp.points)
    if len(pts) == 0:
        return np.zeros((0, 3), np.int64)
    return np.unique(np.floor(pts / p.leaf).astype(np.int64), axis=0)


@dataclass
class Example:
    grid: np.ndarray          # uint8 (R, R, R)
    label: int
    initial_view: int
    iteration: int
    coverage_before: float
    coverage_after: float
    gain: float
    overlap: float
    n_keypoints: int
    visited: list[int]


@dataclass
class OracleResult:
    examples: list[Example]
    stats: dict
    coverage_by_iteration: dict[int, list[float]]


def run_oracle(masks: ViewMasks, ref_bits: np.ndarray, codes: np.ndarray, spec: GridSpec,
               kp_bits: np.ndarray, n_classes: int, initial: list[int], p: OracleParams,
               progress=None) -> OracleResult:
    """Algorithm 1 over every initial view.

    ``masks`` rows: the classes first (0..n_classes-1), then the initial views; ``initial`` are
    row indices of the initial views; ``codes`` int8 (V, R^3) grid updates per view; ``kp_bits``
    (n_classes, |U|/8) keypoint cells of each class view; ``ref_bits`` packed reference mask.
    """
    n_ref = int(popcount(ref_bits))
    cls_seen = masks.seen[:n_classes] & ref_bits
    cls_cells = masks.cells[:n_classes]
    cls_n = masks.n_cells[:n_classes]
    lo, hi = spec.l_bounds
    table = np.array([0.0, spec.l_hit, spec.l_miss])
    examples: list[Example] = []
    stats = dict(reconstructions=0, ended_no_candidate=0, reached_s_cov=0, reached_max_iter=0,
                 candidates_evaluated=0, rejected_overlap=0, rejected_keypoints=0, rejected_no_gain=0)
    cov_it: dict[int, list[float]] = {}
    for v0 in initial:
        stats["reconstructions"] += 1
        acc_seen = np.zeros_like(ref_bits)
        acc_near = np.zeros(masks.cells.shape[1], dtype=np.uint8)
        L = np.zeros(codes.shape[1], dtype=np.float64)
        v, it, visited, cov = v0, 0, [], 0
        ended = False
        while cov < p.s_cov * n_ref and it < p.max_iter:
            acc_seen |= masks.seen[v]
            acc_near |= masks.near[v]
            L += table[codes[v].astype(np.int64)]
            np.clip(L, lo, hi, out=L)
            visited.append(v)
            cov = int(popcount(acc_seen & ref_bits))
            cov_it.setdefault(it, []).append(cov / n_ref)
            ov_n = popcount(cls_cells & acc_near, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                ov = np.where(cls_n > 0, ov_n / np.maximum(cls_n, 1), 0.0)
            kp = popcount(kp_bits & acc_near, axis=1)
            gain = popcount(cls_seen | acc_seen, axis=1) - cov
            ok_ov = ov > p.thresh_overlap
            ok_kp = kp >= p.min_keypoints
            ok = ok_ov & ok_kp & (gain > 0)
            stats["candidates_evaluated"] += n_classes
            stats["rejected_overlap"] += int((~ok_ov).sum())
            stats["rejected_keypoints"] += int((ok_ov & ~ok_kp).sum())
            stats["rejected_no_gain"] += int((ok_ov & ok_kp & (gain <= 0)).sum())
            if not ok.any():
                stats["ended_no_candidate"] += 1
                ended = True
                break
            j = int(np.argmax(np.where(ok, gain, -1)))
            prob = 1.0 / (1.0 + np.exp(-L))
            r = spec.resolution
            examples.append(Example(quantise(prob).reshape(r, r, r), j, int(v0), it, cov / n_ref,
                                    (cov + int(gain[j])) / n_ref, int(gain[j]) / n_ref, float(ov[j]),
                                    int(kp[j]), list(visited)))
            it += 1
            v = j
        if not ended:
            stats["reached_s_cov" if cov >= p.s_cov * n_ref else "reached_max_iter"] += 1
        if progress is not None:
            progress.update(1)
    return OracleResult(examples, stats, cov_it)
