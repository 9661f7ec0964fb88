"""The planner interface: a :class:`Planner` maps a :class:`State` to one of the C candidate views.

Every planner maps a :class:`State` to a class index in ``0..C-1`` (C = 14 candidate views on the
view sphere): ``planner.select(state)``. Planners that rank the candidates expose
``scores(state) -> (C,)`` and select its argmax (ties: the lowest index). Every planner is a pure
function of the state: the same state gives the same view. The state is

* ``prob`` (R, R, R) occupancy probabilities of the grid M (0.5 = unknown, see :mod:`nbv.recon.grid`);
* ``visited``: the class indices visited so far (the initial view is not a class);
* ``episode``: the reconstruction's index (seeds ``random``);
* ``truth``: the ground truth (:class:`Truth`), which only the oracle reads;
* ``unvisited_only``: the planner must choose an unvisited class while there is one (the
  fixed-budget protocol; every planner honours it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:      # (the oracle's modules load scipy: `nbv plan` needs only the interface)
    from ..recon.oracle import Candidates, OracleParams


@dataclass
class Truth:
    """Ground truth of one reconstruction state: the class views' candidate data and P_acu's
    masks (``acc_seen``: its seen reference points, ``acc_near``: the cells within gap of it)."""

    candidates: Candidates
    acc_seen: np.ndarray
    acc_near: np.ndarray
    params: OracleParams
    near: np.ndarray | None = None   # (C, |U|/8) the cells within gap of each class view (lookahead)

    def gains(self) -> np.ndarray:
        """(C,) number of reference points each candidate would add to P_acu."""
        from ..recon.coverage import popcount

        return self.candidates.gains(self.acc_seen, int(popcount(self.acc_seen)))

    def valid(self) -> np.ndarray:
        """(C,) the paper's overlap and keypoint constraints (:meth:`Candidates.valid`)."""
        return self.candidates.valid(self.acc_near, self.params)


@dataclass
class State:
    prob: np.ndarray
    visited: tuple[int, ...] = ()
    episode: int = 0
    truth: Truth | None = None
    unvisited_only: bool = False


def best_unvisited(scores: np.ndarray, visited) -> int:
    """argmax of ``scores`` over the unvisited classes (all once every class is visited)."""
    s = np.asarray(scores, np.float64)
    if visited and len(set(visited)) < len(s):
        s = s.copy()
        s[list(visited)] = -np.inf
    return int(np.argmax(s))


class Planner:
    """``select(state) -> class index``; rankers override ``scores``."""

    name = "planner"
    kind = "planner"
    needs_truth = False

    def scores(self, state: State) -> np.ndarray:
        raise NotImplementedError

    def select(self, state: State) -> int:
        return int(np.argmax(self.scores(state)))
