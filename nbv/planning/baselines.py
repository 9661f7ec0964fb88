"""Planners that need no learning: the oracle (ground-truth gain, Algorithm 1's test) and random.

``oracle`` (constraints on) / ``oracle_free`` (off)
    Ground-truth coverage gain g(c) = |seen(P_acu ∪ z_c) ∩ W| − |seen(P_acu) ∩ W| under the
    paper's constraints (overlap(z_c, P_acu) > thresh and ≥ min_keypoints ISS keypoints of z_c in
    the overlap) and g > 0: the candidate test of :class:`nbv.recon.oracle.Candidates`, the one
    Algorithm 1 uses. Where no candidate qualifies it falls back to the largest unconstrained gain
    (counted in ``fallbacks``).
``random``
    Uniform among the unvisited classes (all classes once every class is visited), with a
    generator seeded by (seed, episode, visited views).
"""

from __future__ import annotations

import numpy as np

from ..io import NBVError
from .base import Planner, State, best_unvisited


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
            g = state.truth.gains()
            return best_unvisited(g, state.visited) if state.unvisited_only else int(np.argmax(g))
        return int(np.argmax(s))



class RandomPlanner(Planner):
    kind = "random"

    def __init__(self, n_classes: int = 14, seed: int = 0, name: str = "random"):
        self.n, self.seed, self.name = n_classes, int(seed), name

    def select(self, state: State) -> int:
        rng = np.random.default_rng([self.seed, int(state.episode), len(state.visited),
                                     *map(int, state.visited)])
        free = [c for c in range(self.n) if c not in set(state.visited)] or list(range(self.n))
        return int(free[rng.integers(len(free))])
