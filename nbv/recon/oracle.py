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
from typing import Callable, Mapping

import numpy as np

from ..geometry.mesh import o3d
from ..io import NBVError
from ..shards import quantise
from ..specs import Frozen
from .coverage import ViewMasks, cell_centres, popcount
from .grid import GridSpec, apply_update, probabilities


OVERLAPS = ("points", "cells")
"""What overlap(z', P_acu) counts: every point (pixel) of z' (the paper's wording) or its cells."""

ISS = Frozen(dict(salient_radius=0.012, non_max_radius=0.012, gamma_21=0.975, gamma_32=0.975,
                  min_neighbors=5))
"""Open3D's ISS keypoint options (``oracle.iss``), radii in metres."""


@dataclass(frozen=True)
class OracleParams:
    """The oracle's settings (``oracle.*``). ``reference``: what coverage is measured against
    (``observable`` | ``whole``, :func:`nbv.recon.truth.reference_bits`). ``teacher``: a free
    lookahead teacher (:func:`nbv.planning.lookahead.teacher_values`) whose value of every
    candidate is saved with each example as ``class_value`` (None: none, the paper)."""

    gap: float = 0.005
    s_cov: float = 0.8
    max_iter: int = 10
    thresh_overlap: float = 0.5
    min_keypoints: int = 3
    leaf: float = 0.002
    overlap: str = "points"
    iss: Mapping = ISS
    explore: int = 0            # extra rollouts per initial view off the oracle's path (0: the paper)
    explore_follow: float = 0.5  # probability that a rollout step takes the oracle's choice
    explore_seed: int = 0
    explore_s_cov: float = 1.0   # stop coverage of the exploration rollouts (1.0: max_iter or no candidate)
    reference: str = "observable"
    teacher: str | None = None

    @classmethod
    def from_config(cls, c: Mapping) -> "OracleParams":
        """The settings of the plain data of ``oracle`` (``overlap`` checked)."""
        p = cls(float(c["gap"]), float(c["s_cov"]), int(c["max_iter"]), float(c["thresh_overlap"]),
                int(c["min_keypoints"]), float(c["leaf"]), str(c.get("overlap", "points")),
                Frozen(c["iss"]), int(c.get("explore", 0)),
                float(c.get("explore_follow", 0.5)), int(c.get("explore_seed", 0)),
                float(c.get("explore_s_cov", 1.0)), str(c.get("reference", "observable")),
                None if c.get("teacher") is None else str(c["teacher"]))
        if p.overlap not in OVERLAPS:
            raise NBVError(f"oracle.overlap={p.overlap!r}: expected {' or '.join(OVERLAPS)}")
        if p.teacher is not None:
            from ..planning.lookahead import check_teacher

            check_teacher(p.teacher)
        return p


def constraints(ov: np.ndarray, kp: np.ndarray, p: OracleParams) -> tuple[np.ndarray, np.ndarray]:
    """The paper's candidate test, the one place it is written: ((C,) overlap > thresh_overlap,
    (C,) keypoints >= min_keypoints); a candidate passes where both hold."""
    return ov > p.thresh_overlap, kp >= p.min_keypoints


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
        """(C,) the paper's constraints (:func:`constraints`) at P_acu."""
        ok_ov, ok_kp = constraints(self.overlap(acc_near), self.keypoints(acc_near), p)
        return ok_ov & ok_kp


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
    class_value: np.ndarray | None = None   # (C,) the teacher's values (oracle.teacher), fractions


@dataclass
class OracleResult:
    examples: list[Example]
    stats: dict
    coverage_by_iteration: dict[int, list[float]]


def choose(ov: np.ndarray, kp: np.ndarray, gain: np.ndarray, p: OracleParams):
    """Algorithm 1's choice at one state: (valid (C,), the valid class of largest gain or None)."""
    ok_ov, ok_kp = constraints(ov, kp, p)
    ok = ok_ov & ok_kp & (gain > 0)
    return ok, (int(np.argmax(np.where(ok, gain, -1))) if ok.any() else None)


@dataclass(frozen=True, eq=False)
class OracleInputs:
    """What Algorithm 1 reads of one object: ``masks`` (rows: the classes first, 0..C-1, then the
    initial views), ``ref`` the packed reference mask, ``codes`` int8 (V, R^3) the grid update of
    each view, ``spec`` the grid, ``cand`` the class views' candidate data
    (:meth:`nbv.recon.truth.GroundTruth.inputs` gathers them)."""

    masks: ViewMasks
    ref: np.ndarray
    codes: np.ndarray
    spec: GridSpec
    cand: Candidates

    @property
    def n_classes(self) -> int:
        return len(self.cand.n_cells)

    @property
    def n_ref(self) -> int:
        return int(popcount(self.ref))


@dataclass
class Step:
    """Algorithm 1 at one state, whose P_acu covers ``covered`` of the ``n_ref`` reference points:
    every candidate's ``overlap``, ``keypoints`` and ``gain`` (points), the ``valid`` ones (they
    pass the constraints and gain something) and the ``choice`` (None: no candidate is valid)."""

    overlap: np.ndarray
    keypoints: np.ndarray
    gain: np.ndarray
    valid: np.ndarray
    choice: int | None
    covered: int
    n_ref: int
    value: np.ndarray | None = None     # (C,) the teacher's values (points), oracle.teacher

    def rejections(self, p: OracleParams) -> dict[str, int]:
        """The candidates this state evaluated and why the invalid ones failed."""
        ok_ov, ok_kp = constraints(self.overlap, self.keypoints, p)
        return {"candidates_evaluated": len(self.gain),
                "rejected_overlap": int((~ok_ov).sum()),
                "rejected_keypoints": int((ok_ov & ~ok_kp).sum()),
                "rejected_no_gain": int((ok_ov & ok_kp & (self.gain <= 0)).sum())}

    def example(self, grid: np.ndarray, initial_view: int, iteration: int, visited: list[int],
                rollout: int) -> Example:
        """The state saved with its label (the choice, which must exist) and every candidate's
        values; ``visited``: the view rows integrated, the initial one first."""
        j, n, cov = self.choice, self.n_ref, self.covered
        g = int(self.gain[j])
        return Example(grid, j, initial_view, iteration, cov / n, (cov + g) / n, g / n,
                       float(self.overlap[j]), int(self.keypoints[j]), visited,
                       (self.gain / n).astype(np.float32), self.overlap.astype(np.float32),
                       self.keypoints.astype(np.int32), self.valid, rollout,
                       None if self.value is None else
                       np.where(self.value >= 0, self.value / n, -1.0).astype(np.float32))


class OracleState:
    """One reconstruction's state over ``inputs``: P_acu (``acc_seen``, its packed seen points,
    and ``acc_near``, the cells within gap of it), the log-odds grid ``L`` and the view rows
    integrated, in order (``views``: the initial one first)."""

    def __init__(self, inputs: OracleInputs):
        self.inputs = inputs
        self.acc_seen = np.zeros_like(inputs.ref)
        self.acc_near = np.zeros(inputs.masks.cells.shape[1], dtype=np.uint8)
        self.L = np.zeros(inputs.codes.shape[1], dtype=np.float64)
        self.views: list[int] = []
        self.covered = 0

    def look(self, v: int) -> None:
        """Integrate view row ``v`` into P_acu and the grid."""
        x = self.inputs
        self.acc_seen |= x.masks.seen[v]
        self.acc_near |= x.masks.near[v]
        apply_update(x.spec, self.L, x.codes[v])
        self.views.append(v)
        self.covered = int(popcount(self.acc_seen & x.ref))

    @property
    def classes(self) -> list[int]:
        """The class views integrated (the initial view is no class)."""
        return [v for v in self.views if v < self.inputs.n_classes]

    def grid(self) -> np.ndarray:
        """The grid M, quantised (uint8 (R, R, R))."""
        return quantise(probabilities(self.inputs.spec, self.L))

    def step(self, p: OracleParams, n_ref: int) -> Step:
        """Algorithm 1 at this state (``n_ref``: the reference points, :attr:`OracleInputs.n_ref`)."""
        c = self.inputs.cand
        ov, kp = c.overlap(self.acc_near), c.keypoints(self.acc_near)
        gain = c.gains(self.acc_seen, self.covered)
        ok, j = choose(ov, kp, gain, p)
        value = None
        if p.teacher is not None:
            from ..planning.lookahead import teacher_values

            value = teacher_values(p.teacher, c.seen, self.acc_seen & self.inputs.ref,
                                   self.classes)
        return Step(ov, kp, gain, ok, j, self.covered, n_ref, value)


@dataclass
class Rollout:
    """What one reconstruction of :func:`run_oracle` gave: its examples, Algorithm 1 at each of
    its states (``steps``), how it ended (``no_candidate``, ``s_cov`` or ``max_iter``) and, with
    ``alt`` candidates, at how many saved states they choose another label."""

    examples: list[Example] = field(default_factory=list)
    steps: list[Step] = field(default_factory=list)
    end: str = "max_iter"
    alt_disagree: int = 0


def oracle_rollout(inputs: OracleInputs, p: OracleParams, v0: int, k: int,
                   alt: Candidates | None = None) -> Rollout:
    """One reconstruction from initial view row ``v0``: Algorithm 1's path (``k = 0``), or
    exploration rollout ``k``, which saves the oracle's label at every state but moves on by
    :func:`explore_step` (seeded by explore_seed, v0 and k alone) and stops at explore_s_cov."""
    main = k == 0
    rng = None if main else np.random.default_rng([p.explore_seed, int(v0), k])
    s_cov = p.s_cov if main else p.explore_s_cov
    n_ref, n_classes = inputs.n_ref, inputs.n_classes
    state, out = OracleState(inputs), Rollout()
    v, it = v0, 0
    while state.covered < s_cov * n_ref and it < p.max_iter:
        state.look(v)
        step = state.step(p, n_ref)
        out.steps.append(step)
        j = step.choice
        if j is None:
            out.end = "no_candidate"
            return out
        if alt is not None:
            _, ja = choose(alt.overlap(state.acc_near), alt.keypoints(state.acc_near), step.gain, p)
            out.alt_disagree += int(ja != j)
        out.examples.append(step.example(state.grid(), int(v0), it, list(state.views), k))
        it += 1
        v = j if main else explore_step(rng, j, state.views, n_classes, p.explore_follow)
    out.end = "s_cov" if state.covered >= p.s_cov * n_ref else "max_iter"
    return out


def run_oracle(inputs: OracleInputs, initial: list[int], p: OracleParams, progress=None,
               alt: Candidates | None = None) -> OracleResult:
    """Algorithm 1 over every initial view (``initial``: their rows in ``inputs``), with
    ``p.explore`` exploration rollouts each. ``alt``: candidate data under another overlap
    definition; ``stats["alt_disagree"]`` counts the saved states of Algorithm 1's paths at which
    it would choose another label (or none)."""
    n_ref = inputs.n_ref
    examples: list[Example] = []
    stats = dict(reconstructions=0, ended_no_candidate=0, reached_s_cov=0, reached_max_iter=0,
                 candidates_evaluated=0, rejected_overlap=0, rejected_keypoints=0, rejected_no_gain=0)
    if alt is not None:
        stats["alt_disagree"] = 0
    if p.explore:
        stats["explore_examples"] = 0
    cov_it: dict[int, list[float]] = {}
    for v0 in initial:
        stats["reconstructions"] += 1
        path = oracle_rollout(inputs, p, v0, 0, alt)
        examples += path.examples
        for it, step in enumerate(path.steps):
            cov_it.setdefault(it, []).append(step.covered / n_ref)
            for key, n in step.rejections(p).items():
                stats[key] += n
        stats["ended_no_candidate" if path.end == "no_candidate" else f"reached_{path.end}"] += 1
        if alt is not None:
            stats["alt_disagree"] += path.alt_disagree
        for k in range(1, 1 + p.explore):
            more = oracle_rollout(inputs, p, v0, k).examples
            examples += more
            stats["explore_examples"] += len(more)
        if progress is not None:
            progress.update(1)
    return OracleResult(examples, stats, cov_it)


def policy_rollouts(inputs: OracleInputs, initial: list[int], p: OracleParams,
                    policy: Callable[[np.ndarray, list[list[int]]], list[int]], budget: int,
                    tag: int = -1) -> OracleResult:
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
    if budget < 2:
        raise NBVError(f"policy rollouts: budget={budget} saves no state (needs >= 2)")
    n_ref = inputs.n_ref
    examples: list[Example] = []
    stats = dict(rollouts=len(initial), ended_no_candidate=0, repeats=0)
    cov_it: dict[int, list[float]] = {}
    states = [OracleState(inputs) for _ in initial]
    for s, v0 in zip(states, initial):
        s.look(v0)
    active = list(range(len(states)))
    for step in range(budget):
        if not active:
            break
        grids = np.stack([states[i].grid() for i in active])
        if step > 0:
            rows = []
            for r, i in enumerate(active):
                at = states[i].step(p, n_ref)
                cov_it.setdefault(step, []).append(at.covered / n_ref)
                if at.choice is None:
                    stats["ended_no_candidate"] += 1
                    continue
                examples.append(at.example(grids[r], int(initial[i]), step,
                                           [int(v) for v in states[i].views], tag))
                rows.append(r)
            grids, active = grids[rows], [active[r] for r in rows]
            if not active or step == budget - 1:
                break
        stats["repeats"] += _policy_moves(inputs, policy, grids, [states[i] for i in active])
    stats["examples"] = len(examples)
    return OracleResult(examples, stats, cov_it)


def _policy_moves(inputs: OracleInputs, policy, grids: np.ndarray, states: list[OracleState]) -> int:
    """Each state moves to the view ``policy`` chooses for it (one batch; a visited class is not
    integrated again); returns the number of such repeats."""
    repeats = 0
    for s, a in zip(states, policy(grids, [s.classes for s in states])):
        a = int(a)
        if not 0 <= a < inputs.n_classes:
            raise NBVError(f"policy rollouts: the planner chose class {a} "
                           f"(expected 0..{inputs.n_classes - 1})")
        if a in s.classes:
            repeats += 1
        else:
            s.look(a)
    return repeats
