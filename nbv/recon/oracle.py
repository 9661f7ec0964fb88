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

Beyond the paper, ``explore: K`` adds K exploration rollouts per initial view (DAgger-style data
aggregation with a random expert mix): each state is labelled exactly as on Algorithm 1's path,
but the rollout moves on to the oracle's choice only with probability ``explore_follow`` and
otherwise to a random unvisited class, and stops at ``explore_s_cov`` (1.0: at max_iter or when no
candidate qualifies), so the dataset also holds the states that a planner which is sometimes
wrong reaches, and those of a fixed budget past S_cov. Their examples carry ``rollout = k``;
Algorithm 1's own have 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.mesh import o3d
from ..io import NBVError
from ..shards import quantise
from .coverage import ViewMasks, cell_centres, popcount
from .grid import GridSpec, apply_update, probabilities


OVERLAPS = ("points", "cells")
"""What overlap(z', P_acu) counts: every point (pixel) of z' (the paper's wording) or its cells."""


@dataclass
class OracleParams:
    gap: float = 0.005
    s_cov: float = 0.8
    max_iter: int = 10
    thresh_overlap: float = 0.5
    min_keypoints: int = 3
    leaf: float = 0.002
    overlap: str = "points"
    iss: dict = field(default_factory=lambda: dict(salient_radius=0.012, non_max_radius=0.012,
                                                   gamma_21=0.975, gamma_32=0.975, min_neighbors=5))
    explore: int = 0            # extra rollouts per initial view off the oracle's path (0: the paper)
    explore_follow: float = 0.5  # probability that a rollout step takes the oracle's choice
    explore_seed: int = 0
    explore_s_cov: float = 1.0   # stop coverage of the exploration rollouts (1.0: max_iter or no candidate)

    @classmethod
    def from_cfg(cls, c) -> "OracleParams":
        p = cls(float(c.gap), float(c.s_cov), int(c.max_iter), float(c.thresh_overlap),
                int(c.min_keypoints), float(c.leaf), str(c.get("overlap", "points")), dict(c.iss),
                int(c.get("explore", 0)), float(c.get("explore_follow", 0.5)),
                int(c.get("explore_seed", 0)), float(c.get("explore_s_cov", 1.0)))
        if p.overlap not in OVERLAPS:
            raise NBVError(f"oracle.overlap={p.overlap!r}: expected {' or '.join(OVERLAPS)}")
        return p


def explore_step(rng: np.random.Generator, j: int, visited: list[int], n_classes: int,
                 follow: float) -> int:
    """The next view of an exploration rollout: the oracle's choice ``j`` with probability
    ``follow``, else a class drawn uniformly from the unvisited ones (the oracle's choice when
    every class is visited). One uniform draw, then (off the path) one integer draw."""
    if rng.random() < follow:
        return j
    free = [c for c in range(n_classes) if c not in visited]
    return int(free[rng.integers(len(free))]) if free else j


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
class Candidates:
    """What the candidate test needs of the C class views (packed bit masks, :mod:`.coverage`):
    ``seen`` (C, |W|/8) reference points each view sees (already AND the reference), ``cells``
    (C, |U|/8) and ``n_cells`` (C,) its filtered points as lattice cells, ``kp`` (C, |U|/8) its
    ISS keypoint cells; for ``overlap: points``, ``planes`` (P, C, |U|/8) the bit planes of each
    view's per-cell point counts and ``n_points`` (C,) its points."""

    seen: np.ndarray
    cells: np.ndarray
    n_cells: np.ndarray
    kp: np.ndarray
    planes: np.ndarray | None = None
    n_points: np.ndarray | None = None

    def gains(self, acc_seen: np.ndarray, covered: int) -> np.ndarray:
        """(C,) reference points each view adds to P_acu, which covers ``covered`` of them:
        Coverage(z' ∪ P_acu) − Coverage(P_acu) in points (Algorithm 1, line 15)."""
        return popcount(self.seen | acc_seen, axis=1) - covered

    def overlap(self, acc_near: np.ndarray) -> np.ndarray:
        """(C,) overlap(z', P_acu, gap): the fraction of each view's points (``planes`` given) or
        cells within gap of P_acu (``acc_near``: the lattice cells within gap of P_acu); 0 for a
        view that sees nothing."""
        if self.planes is not None:
            ov_n = sum(popcount(b & acc_near, axis=1) << k for k, b in enumerate(self.planes))
            n = self.n_points
        else:
            ov_n, n = popcount(self.cells & acc_near, axis=1), self.n_cells
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, ov_n / np.maximum(n, 1), 0.0)

    def keypoints(self, acc_near: np.ndarray) -> np.ndarray:
        """(C,) |ISS(z') ∩ overlap region|: each view's keypoint cells within gap of P_acu."""
        return popcount(self.kp & acc_near, axis=1)

    def valid(self, acc_near: np.ndarray, p: "OracleParams") -> np.ndarray:
        """(C,) the paper's constraints: overlap > thresh_overlap and >= min_keypoints keypoints."""
        return (self.overlap(acc_near) > p.thresh_overlap) & \
            (self.keypoints(acc_near) >= p.min_keypoints)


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
    class_gain: np.ndarray      # (C,) every candidate's gain, a fraction of the reference
    class_overlap: np.ndarray   # (C,)
    class_keypoints: np.ndarray  # (C,)
    class_valid: np.ndarray     # (C,) bool: passes the constraints and gains something
    rollout: int = 0            # 0: Algorithm 1's own path; k >= 1: exploration rollout k


@dataclass
class OracleResult:
    examples: list[Example]
    stats: dict
    coverage_by_iteration: dict[int, list[float]]


def choose(ov: np.ndarray, kp: np.ndarray, gain: np.ndarray, p: OracleParams):
    """Algorithm 1's choice at one state: (valid (C,), the valid class of largest gain or None)."""
    ok = (ov > p.thresh_overlap) & (kp >= p.min_keypoints) & (gain > 0)
    return ok, (int(np.argmax(np.where(ok, gain, -1))) if ok.any() else None)


def run_oracle(masks: ViewMasks, ref_bits: np.ndarray, codes: np.ndarray, spec: GridSpec,
               cand: Candidates, initial: list[int], p: OracleParams,
               progress=None, alt: Candidates | None = None) -> OracleResult:
    """Algorithm 1 over every initial view.

    ``masks`` rows: the classes first (0..C-1), then the initial views; ``initial`` are row
    indices of the initial views; ``codes`` int8 (V, R^3) grid updates per view; ``cand`` the
    class views' candidate data; ``ref_bits`` the packed reference mask. ``alt``: candidate data
    under another overlap definition; ``stats["alt_disagree"]`` counts the saved states at which
    it would choose another label (or none).
    """
    n_classes = len(cand.n_cells)
    n_ref = int(popcount(ref_bits))
    examples: list[Example] = []
    stats = dict(reconstructions=0, ended_no_candidate=0, reached_s_cov=0, reached_max_iter=0,
                 candidates_evaluated=0, rejected_overlap=0, rejected_keypoints=0, rejected_no_gain=0)
    if alt is not None:
        stats["alt_disagree"] = 0
    cov_it: dict[int, list[float]] = {}

    def rollout(v0: int, k: int) -> None:
        """One reconstruction from initial view v0: Algorithm 1's path (k = 0), or exploration
        rollout k, which saves the oracle's label at every state but moves on by
        :func:`explore_step` (seeded by explore_seed, v0 and k alone)."""
        main = k == 0
        rng = None if main else np.random.default_rng([p.explore_seed, int(v0), k])
        acc_seen = np.zeros_like(ref_bits)
        acc_near = np.zeros(masks.cells.shape[1], dtype=np.uint8)
        L = np.zeros(codes.shape[1], dtype=np.float64)
        v, it, visited, cov = v0, 0, [], 0
        ended = False
        s_cov = p.s_cov if main else p.explore_s_cov
        while cov < s_cov * n_ref and it < p.max_iter:
            acc_seen |= masks.seen[v]
            acc_near |= masks.near[v]
            apply_update(spec, L, codes[v])
            visited.append(v)
            cov = int(popcount(acc_seen & ref_bits))
            ov = cand.overlap(acc_near)
            kp = cand.keypoints(acc_near)
            gain = cand.gains(acc_seen, cov)
            ok, j = choose(ov, kp, gain, p)
            if main:
                cov_it.setdefault(it, []).append(cov / n_ref)
                ok_ov = ov > p.thresh_overlap
                ok_kp = kp >= p.min_keypoints
                stats["candidates_evaluated"] += n_classes
                stats["rejected_overlap"] += int((~ok_ov).sum())
                stats["rejected_keypoints"] += int((ok_ov & ~ok_kp).sum())
                stats["rejected_no_gain"] += int((ok_ov & ok_kp & (gain <= 0)).sum())
            if j is None:
                if main:
                    stats["ended_no_candidate"] += 1
                ended = True
                break
            if alt is not None and main:
                _, ja = choose(alt.overlap(acc_near), alt.keypoints(acc_near), gain, p)
                stats["alt_disagree"] += int(ja != j)
            examples.append(Example(quantise(probabilities(spec, L)), j, int(v0), it, cov / n_ref,
                                    (cov + int(gain[j])) / n_ref, int(gain[j]) / n_ref, float(ov[j]),
                                    int(kp[j]), list(visited), (gain / n_ref).astype(np.float32),
                                    ov.astype(np.float32), kp.astype(np.int32), ok, k))
            if not main:
                stats["explore_examples"] += 1
            it += 1
            v = j if main else explore_step(rng, j, visited, n_classes, p.explore_follow)
        if main and not ended:
            stats["reached_s_cov" if cov >= p.s_cov * n_ref else "reached_max_iter"] += 1

    if p.explore:
        stats["explore_examples"] = 0
    for v0 in initial:
        stats["reconstructions"] += 1
        for k in range(1 + p.explore):
            rollout(v0, k)
        if progress is not None:
            progress.update(1)
    return OracleResult(examples, stats, cov_it)


def policy_rollouts(masks: ViewMasks, ref_bits: np.ndarray, codes: np.ndarray, spec: GridSpec,
                    cand: Candidates, initial: list[int], p: OracleParams, policy, budget: int,
                    tag: int = -1, progress=None) -> OracleResult:
    """The states that a planner's own choices reach, labelled by the oracle (DAgger's step).

    From every initial view (rows of ``initial``, as in :func:`run_oracle`) the planner takes
    ``budget`` next-best views under the fixed-budget rule; the state after each of its first
    ``budget - 1`` views is saved with Algorithm 1's label at that state (the valid class of
    largest gain, with every candidate's gain, overlap and keypoints), so the planner is taught
    what to do where its own choices lead. The state before its first choice (the initial view
    alone) is Algorithm 1's first state, already in the shard, and is not saved again. A rollout
    ends early where no candidate is valid (no label; as Algorithm 1 does).

    ``policy(grids, visited)``: uint8 quantised grids (B, R, R, R) of B states and each one's
    visited classes -> B class indices, each unvisited while one remains (all rollouts advance
    together, so a network scores them in one batch). Examples carry ``rollout = tag``.
    """
    n_classes = len(cand.n_cells)
    if budget < 2:
        raise NBVError(f"policy rollouts: budget={budget} saves no state (needs >= 2)")
    n_ref = int(popcount(ref_bits))
    examples: list[Example] = []
    stats = dict(rollouts=len(initial), ended_no_candidate=0, repeats=0)
    cov_it: dict[int, list[float]] = {}
    n = len(initial)
    acc_seen = np.zeros((n,) + ref_bits.shape, ref_bits.dtype)
    acc_near = np.zeros((n, masks.cells.shape[1]), np.uint8)
    L = np.zeros((n, codes.shape[1]), np.float64)
    visited: list[list[int]] = [[] for _ in range(n)]
    cov = np.zeros(n, np.int64)

    def look(i: int, v: int) -> None:
        acc_seen[i] |= masks.seen[v]
        acc_near[i] |= masks.near[v]
        apply_update(spec, L[i], codes[v])
        if v < n_classes:
            visited[i].append(v)
        cov[i] = int(popcount(acc_seen[i] & ref_bits))

    for i, v0 in enumerate(initial):
        look(i, v0)
    active = list(range(n))
    for step in range(budget):
        if not active:
            break
        grids = np.stack([quantise(probabilities(spec, L[i])) for i in active])
        if step > 0:
            keep, rows = [], []
            for r, (i, g) in enumerate(zip(active, grids)):
                ov, kp = cand.overlap(acc_near[i]), cand.keypoints(acc_near[i])
                gain = cand.gains(acc_seen[i], int(cov[i]))
                ok, j = choose(ov, kp, gain, p)
                cov_it.setdefault(step, []).append(cov[i] / n_ref)
                if j is None:
                    stats["ended_no_candidate"] += 1
                    continue
                examples.append(Example(g, j, int(initial[i]), step, cov[i] / n_ref,
                                        (cov[i] + int(gain[j])) / n_ref, int(gain[j]) / n_ref,
                                        float(ov[j]), int(kp[j]), [int(initial[i])] + visited[i],
                                        (gain / n_ref).astype(np.float32), ov.astype(np.float32),
                                        kp.astype(np.int32), ok, tag))
                keep.append(i)
                rows.append(r)
            grids, active = grids[rows], keep
            if not active or step == budget - 1:
                break
        choice = policy(grids, [list(visited[i]) for i in active])
        for i, a in zip(active, choice):
            a = int(a)
            if not 0 <= a < n_classes:
                raise NBVError(f"policy rollouts: the planner chose class {a} "
                               f"(expected 0..{n_classes - 1})")
            if a in visited[i]:
                stats["repeats"] += 1
            else:
                look(i, a)
        if progress is not None:
            progress.update(1)
    stats["examples"] = len(examples)
    return OracleResult(examples, stats, cov_it)
