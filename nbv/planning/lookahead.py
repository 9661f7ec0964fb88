"""A non-myopic teacher: the next view by the coverage of the best 2- (or 3-) view continuation.

For every first step v, the value is the largest number of reference points P_acu covers after
z(v) and the best ``depth - 1`` further views, distinct and unvisited (fewer where fewer remain or,
constrained, where none passes the test), computed from the same per-candidate visibility bit
masks the oracle's gains use (:class:`nbv.recon.oracle.Candidates` ``seen``, already AND the
reference). The choice is the first step of largest value; ties go to the lowest class index, as
the oracle's. The first steps searched are the unvisited classes (all of them once every class is
visited); ``beam`` keeps the top-k of them by their one-step gain (ties: lowest index; ``None``:
all); the continuations are searched exhaustively.

``lookahead`` (``constrain="all"``)
    Every step of the continuation passes Algorithm 1's candidate test where it is taken
    (overlap > thresh and >= min_keypoints keypoints with P_acu as it is after the steps before
    it, gain > 0; P_acu's near cells grow by each class view's ``Truth.near`` row): the teacher
    plans only sequences the constrained oracle could execute. Its first step passes the test.
``lookahead_first`` (``constrain="first"``)
    The test on the first step only, the continuation free. It plans towards views the test
    then refuses: on the mustard bottle (quick preset, 10 episodes, fixed budget) it reached
    86.1 % after 3 views, ``lookahead`` 93.4 %, the oracle 98.5 %.

Replanned at every step (receding horizon), a teacher that maximises the coverage two views ahead
keeps setting up a next step it then replaces, and on that object it is below the greedy oracles
after every number of views 1..6 (docs/evaluation.md): it is the brute-force optimum of its
objective, not yet a stronger teacher.
``lookahead_free`` (``constrain=None``)
    No test, as ``oracle_free``.

``_sum`` (``objective="sum"``)
    The value of a continuation is the sum of the coverage after each of its steps, not the
    coverage after its last: the area under the fixed-budget curve over the horizon, so a first
    step is not given up for a second that replanning then replaces. Its scores are the points
    gained summed over the ``depth`` steps.

Where no first step qualifies, a constrained teacher falls back to the free one (counted in
``fallbacks``, as the oracle's). With ``depth=1`` the choice is the greedy oracle's (where some
unvisited class gains something; the oracle may otherwise name a visited one).

``scores(state)`` are the values' gains over the current coverage (points); first steps not
searched score -1. Names in :func:`nbv.planning.make_planners`: ``lookahead``,
``lookahead_first``, ``lookahead_free``, each with ``_dD`` (depth D), ``_bK`` (beam K) and / or
``_sum`` after it, e.g. ``lookahead_d3_b5``, ``lookahead_free_d3``, ``lookahead_free_sum``.
"""

from __future__ import annotations

import re

import numpy as np

from ..io import NBVError
from .base import Planner, State

NAME = re.compile(r"^lookahead(?:_(?P<mode>free|first))?(?:_d(?P<depth>[0-9]+))?"
                  r"(?:_b(?P<beam>[0-9]+))?(?P<sum>_sum)?$")
CONSTRAIN = ("all", "first", None)


def parse_name(name: str) -> dict | None:
    """``lookahead[_free|_first][_dD][_bK][_sum]`` -> dict(constrain, depth, beam, objective),
    else None."""
    m = NAME.match(name)
    if m is None:
        return None
    return dict(constrain={None: "all", "first": "first", "free": None}[m["mode"]],
                depth=int(m["depth"] or 2), beam=int(m["beam"]) if m["beam"] else None,
                objective="sum" if m["sum"] else "final")


def _popcount(bits: np.ndarray) -> np.ndarray:
    return np.bitwise_count(bits).sum(axis=-1, dtype=np.int64)


class Search:
    """Exhaustive search over the continuations of distinct views (rows of ``seen`` (C, nb),
    packed reference masks; coverage never falls by adding a view, so the best uses
    min(depth, allowed) of them), with the optional candidate ``test``: ``test(acc_near) -> (C,)
    bool``, applied with gain > 0 at every step, ``acc_near`` growing by the class views' ``near``
    row of each step (a step nothing passes ends the continuation). ``cumulative``: the
    value of a continuation is the sum of the points covered after each of its steps (a step
    with no view left, or none passing the test, keeps the coverage), else the points covered
    after its last step."""

    def __init__(self, seen: np.ndarray, test=None, near: np.ndarray | None = None,
                 cumulative: bool = False):
        self.seen, self.test, self.near, self.cumulative = seen, test, near, cumulative

    def best(self, acc: np.ndarray, allowed: np.ndarray, depth: int,
             acc_near: np.ndarray | None = None) -> int:
        """The best value of ``depth`` more steps from the mask ``acc`` over the ``allowed``
        rows (restored on return)."""
        c0 = int(_popcount(acc))
        if depth <= 0:
            return 0 if self.cumulative else c0
        stay = depth * c0 if self.cumulative else c0
        idx = np.flatnonzero(allowed)
        if len(idx) == 0:
            return stay
        U = self.seen[idx] | acc
        cov = _popcount(U)
        if self.test is not None:
            ok = self.test(acc_near)[idx] & (cov > c0)
            idx, U, cov = idx[ok], U[ok], cov[ok]
            if len(idx) == 0:
                return stay
        if depth == 1:
            return int(cov.max())
        best = 0
        for k, w in enumerate(idx):
            allowed[w] = False
            rest = self.best(U[k], allowed, depth - 1,
                             None if self.test is None else acc_near | self.near[w])
            best = max(best, int(cov[k]) + rest if self.cumulative else rest)
            allowed[w] = True
        return best

    def values(self, acc: np.ndarray, first: np.ndarray, allowed: np.ndarray, depth: int,
               acc_near: np.ndarray | None = None) -> np.ndarray:
        """(C,) float: each ``first`` step's value over the coverage of ``acc``, in points (the
        best ``depth``-step continuation through the ``allowed`` rows; cumulative: the points
        gained summed over the steps); -1 where it is no first step."""
        cov = int(_popcount(acc))
        out = np.full(len(self.seen), -1.0)
        for v in np.flatnonzero(first):
            rest = allowed.copy()
            rest[v] = False
            a = acc | self.seen[v]
            value = self.best(a, rest, depth - 1,
                              None if self.test is None else acc_near | self.near[v])
            out[v] = int(_popcount(a)) + value - depth * cov if self.cumulative else value - cov
        return out


def check_teacher(name: str) -> dict:
    """``name``'s lookahead settings, where it is a free lookahead teacher without a beam (what
    ``oracle.teacher`` may name), else a clear error."""
    spec = parse_name(name)
    if spec is None or spec["constrain"] is not None or spec["beam"] is not None:
        raise NBVError(f"oracle.teacher={name!r}: expected a free lookahead teacher without a "
                       "beam (lookahead_free, lookahead_free_sum, lookahead_free_d3_sum, ...)")
    return spec


def teacher_values(name: str, seen: np.ndarray, acc: np.ndarray, visited) -> np.ndarray:
    """(C,) the free lookahead teacher ``name``'s value of every unvisited class as the next view
    (points, :meth:`Search.values`; -1 for a visited class, all classes once every one is
    visited), from the class views' packed seen masks ``seen`` (C, nb) and P_acu's ``acc``.
    The oracle stores them as the shards' ``class_value`` (``oracle.teacher``)."""
    spec = check_teacher(name)
    C = len(seen)
    first = np.ones(C, bool)
    if visited and len(set(visited)) < C:
        first[list(set(visited))] = False
    allowed = np.ones(C, bool)
    allowed[list(set(visited))] = False
    search = Search(seen, cumulative=spec["objective"] == "sum")
    return search.values(acc, first, allowed, spec["depth"])


class LookaheadPlanner(Planner):
    """Best first step of the best ``depth``-view continuation (see the module doc)."""

    kind = "oracle"
    needs_truth = True

    def __init__(self, constrain: str | None = "all", depth: int = 2, beam: int | None = None,
                 name: str | None = None, objective: str = "final"):
        if constrain not in CONSTRAIN:
            raise NBVError(f"lookahead: constrain={constrain!r}: expected all, first or None")
        if not 1 <= int(depth) <= 4:
            raise NBVError(f"lookahead: depth={depth}: expected 1..4 (2 or 3 is what it is for)")
        if objective not in ("final", "sum"):
            raise NBVError(f"lookahead: objective={objective!r}: expected final or sum")
        if beam is not None and int(beam) < 1:
            raise NBVError(f"lookahead: beam={beam}: expected >= 1 (or none: every candidate)")
        self.constrain, self.depth = constrain, int(depth)
        self.constraints = constrain is not None
        self.beam = None if beam is None else int(beam)
        self.objective = objective
        self.name = name or {"all": "lookahead", "first": "lookahead_first",
                             None: "lookahead_free"}[constrain] + ("_sum" if objective == "sum"
                                                                  else "")
        self.fallbacks = 0

    def _first_steps(self, state: State, constrained: bool) -> np.ndarray:
        t = state.truth
        C = len(t.candidates.n_cells)
        gain = t.gains()
        first = np.ones(C, bool)
        if state.visited and len(set(state.visited)) < C:
            first[list(state.visited)] = False
        if constrained:
            first &= t.valid() & (gain > 0)
        if self.beam is not None and first.sum() > self.beam:
            order = np.argsort(-gain[first], kind="stable")        # ties: the lowest index
            keep = np.flatnonzero(first)[order[:self.beam]]
            first = np.zeros(C, bool)
            first[keep] = True
        return first

    def _values(self, state: State, constrained: bool) -> np.ndarray:
        if state.truth is None:
            raise NBVError(f"planner {self.name}: needs the ground truth in the state")
        t = state.truth
        seen = t.candidates.seen
        C = len(seen)
        first = self._first_steps(state, constrained)
        allowed = np.ones(C, bool)
        allowed[list(set(state.visited))] = False
        test = None
        if constrained and self.constrain == "all" and self.depth > 1:
            if t.near is None:
                raise NBVError(f"planner {self.name}: needs the class views' near cells "
                               "(Truth.near) to test the continuation")
            test = lambda acc_near: t.candidates.valid(acc_near, t.params)   # noqa: E731
        search = Search(seen, test, t.near, cumulative=self.objective == "sum")
        return search.values(t.acc_seen, first, allowed, self.depth, t.acc_near)

    def scores(self, state: State) -> np.ndarray:
        return self._values(state, self.constraints)

    def select(self, state: State) -> int:
        s = self.scores(state)
        if s.max() < 0:        # no first step passes the test: the free teacher's choice
            self.fallbacks += 1
            s = self._values(state, False)
        return int(np.argmax(s))
