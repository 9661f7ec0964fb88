"""One simulated reconstruction of an object by a planner (the paper's section 5.3, and beyond).

Loop (per object, per planner, per episode): a random initial pose (``eval.n_episodes`` drawn on
the upper hemisphere with a generator seeded by (``eval.seed``, object name): the same poses for
every planner) -> perceive -> integrate into P_acu (bit masks, :mod:`nbv.coverage`) and the grid M
(:mod:`nbv.grid`) -> the planner picks one of the 14 classes -> move -> perceive -> ...

Protocols

* ``paper``: stop when the planner returns an already visited pose (the move is not made) or when
  the new view did not increase the coverage (the move is made and counted), at most
  ``eval.max_steps`` next-best views. Iterations I = next-best views moved to.
* ``budget``: exactly ``eval.budget`` next-best views, each planner taking its best unvisited
  class while one remains; a repeated view (only once all are visited) gains nothing.

Coverage is measured against the object's surface sample W_obj, restricted to what any view of the
sphere (classes, the configured spiral of initial views and the episodes' initial views) observes
(``eval.reference=observable``, the oracle's default) or the whole sample (``whole``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from ..runtime import Timer, object_seed
from ..geometry.mesh import CleanMesh
from ..geometry.render import Camera, Perception, Renderer
from ..geometry.viewsphere import ViewSphereSpec, initial_poses, poses, view_set
from ..io import NBVError
from ..planning.base import Planner, State, Truth
from ..planning.utilities import RayTable
from ..shards import quantise
from .coverage import popcount, snap_counts
from .grid import GridSettings, GridSpec, apply_update, probabilities, update_codes
from .oracle import OracleParams
from .truth import ViewCells, build_truth


@dataclass(frozen=True)
class WorldSpec:
    """What the evaluation's world of an object needs: the sensor, the grid, the view sphere, the
    oracle's settings (its ``reference``: the evaluation's, ``eval.reference``), ``seed`` (the
    config's: the perception noise), ``n_episodes`` initial views drawn with ``eval_seed``, and the
    classic utilities' rays (``ray_side`` x ``ray_side`` per candidate, ``ray_step`` voxels
    apart)."""

    camera: Camera
    grid: GridSettings
    views: ViewSphereSpec
    oracle: OracleParams
    seed: int = 0
    n_episodes: int = 10
    eval_seed: int = 0
    ray_side: int = 32
    ray_step: float = 0.33

    @classmethod
    def from_config(cls, config: Mapping) -> "WorldSpec":
        """From the plain data of the config (its ``sensor``, ``grid``, ``viewsphere``,
        ``oracle``, ``eval`` and ``seed``)."""
        ev = config["eval"]
        camera = Camera.from_config(config["sensor"])
        oracle = replace(OracleParams.from_config(config["oracle"]), reference=str(ev["reference"]))
        return cls(camera, GridSettings.from_config(config["grid"]),
                   ViewSphereSpec.from_config(config["viewsphere"]), oracle, config["seed"],
                   ev["n_episodes"], ev["seed"], ev["rays"]["side"], ev["rays"]["step"])


class World:
    """Ground truth of one object for the evaluation: the 14 class views, the episodes' initial
    views (rows ``C .. C + n_episodes - 1``) and, for the observable reference, the spiral views;
    their grid updates and the ground truth of :func:`.truth.build_truth`."""

    def __init__(self, mesh: CleanMesh, W: np.ndarray, spec: WorldSpec, name: str,
                 timer: Timer | None = None):
        t = timer or Timer()
        self.name, self.settings = name, spec
        self.camera = spec.camera
        self.spec = GridSpec.for_extent(mesh.vertices.min(0), mesh.vertices.max(0), spec.grid)
        self.params = spec.oracle
        with t("scene"):
            self.renderer = Renderer(mesh, self.camera)
        cls_pos, spiral = view_set(spec.views)
        min_clear = float(spec.views.min_clearance)
        if (self.renderer.clearance(cls_pos) < min_clear).any():
            raise NBVError(f"object {name}: a class view collides with it; raise viewsphere.radius")
        self.n_classes = len(cls_pos)
        self.n_episodes = int(spec.n_episodes)
        if self.n_episodes < 1:
            raise NBVError(f"eval.n_episodes={self.n_episodes}: must be >= 1")
        init = initial_poses(self.renderer.clearance, self.n_episodes, float(spec.views.radius),
                             min_clear, object_seed(int(spec.eval_seed), name))
        extra = spiral[self.renderer.clearance(spiral) >= min_clear] \
            if self.params.reference == "observable" else np.zeros((0, 3))
        self.positions, self.rotations = poses(np.concatenate([cls_pos, init, extra]))
        self.codes, cells = self._perceive_all(t)
        self.truth = build_truth(cells, W, self.n_classes, self.params, timer=t)
        self.masks, self.ref = self.truth.masks, self.truth.ref
        self.n_ref = self.truth.n_ref
        if self.n_ref == 0:
            raise NBVError(f"object {name}: no reference point is observable from the view sphere")
        self.observable_fraction = self.truth.observable_fraction

    def _perceive_all(self, t: Timer) -> tuple[np.ndarray, ViewCells]:
        """Every view's grid update (int8 (V, R^3)) and lattice cells."""
        centres = self.spec.centres
        codes = np.zeros((len(self.positions), self.spec.resolution ** 3), np.int8)
        cells = ViewCells([], [])
        for v in range(len(self.positions)):
            per = self.perceive(v, t)
            with t("grid_codes"):
                codes[v] = update_codes(self.spec, self.camera, per, centres)
            c, n = snap_counts(per.points, self.params.leaf)
            cells.cells.append(c)
            cells.counts.append(n)
        return codes, cells

    def perceive(self, row: int, timer: Timer | None = None) -> Perception:
        """Render view ``row`` (noise seeded by (seed, object, row): the same every time)."""
        with (timer or Timer())("render"):
            return self.renderer.render(self.positions[row], self.rotations[row],
                                        rng=object_seed(int(self.settings.seed), self.name,
                                                        1_000_000 + row))

    def initial_row(self, episode: int) -> int:
        return self.n_classes + episode

    def ray_table(self) -> RayTable:
        C = self.n_classes
        return RayTable.build(self.spec, self.camera, self.positions[:C], self.rotations[:C],
                              int(self.settings.ray_side), float(self.settings.ray_step))


@dataclass
class Episode:
    planner: str
    protocol: str
    episode: int
    views: list[int]            # -1 for the initial view, then class indices (repeats included)
    coverage: list[float]       # after each perception (index 0: the initial view)
    decision_ms: list[float]    # per decision (the stopping decision of `paper` included)
    repeated: list[bool]
    grids: list[np.ndarray]     # uint8 grid after each perception
    stop_reason: str
    choices: list[int] = field(default_factory=list)         # every decision's own first choice
    oracle_choices: list[int] = field(default_factory=list)  # the oracle's at the same states

    @property
    def iterations(self) -> int:
        return len(self.views) - 1

    @property
    def final_coverage(self) -> float:
        return self.coverage[-1]


class Reconstruction:
    """The mutable reconstruction state (P_acu masks, log-odds grid, visited classes)."""

    def __init__(self, world: World):
        self.w = world
        self.L = np.zeros(world.codes.shape[1], np.float64)
        self.acc_seen = np.zeros_like(world.ref)
        self.acc_near = np.zeros(world.masks.near.shape[1], np.uint8)
        self.visited: list[int] = []

    def perceive(self, row: int, codes: np.ndarray | None = None) -> None:
        m = self.w.masks
        self.acc_seen |= m.seen[row] & self.w.ref
        self.acc_near |= m.near[row]
        apply_update(self.w.spec, self.L, self.w.codes[row] if codes is None else codes)
        if row < self.w.n_classes:
            self.visited.append(row)

    @property
    def coverage(self) -> float:
        return int(popcount(self.acc_seen)) / self.w.n_ref

    @property
    def prob(self) -> np.ndarray:
        return probabilities(self.w.spec, self.L)

    def state(self, episode: int, with_truth: bool, unvisited_only: bool = False) -> State:
        truth = None
        if with_truth:
            truth = Truth(self.w.truth.candidates, self.acc_seen, self.acc_near, self.w.params,
                          self.w.masks.near[:self.w.n_classes])
        return State(self.prob, tuple(self.visited), episode, truth, unvisited_only)


PROTOCOLS = ("paper", "budget")


@dataclass(frozen=True)
class Protocol:
    """How an episode runs (see the module doc): ``name`` ``paper`` (at most ``max_steps``
    next-best views) or ``budget`` (exactly ``budget``). ``live``: render every perception now
    (and recompute its grid update) instead of reading the world's cache; the result is the same,
    only the timing differs. ``keep_grids``: keep the grid after every perception."""

    name: str
    budget: int = 10
    max_steps: int = 14
    live: bool = False
    keep_grids: bool = True


def run_episode(world: World, planner: Planner, episode: int, protocol: Protocol,
                reference: Planner | None = None) -> Episode:
    """One reconstruction from the episode's initial view under ``protocol``. ``reference`` (the
    oracle): its choice at every state the planner decides in is recorded beside the planner's."""
    name = protocol.name
    if name not in PROTOCOLS:
        raise NBVError(f"protocol {name!r}: expected paper or budget")
    rec = Reconstruction(world)

    def look(row: int) -> None:
        codes = None
        if protocol.live:
            codes = update_codes(world.spec, world.camera, world.perceive(row))
        rec.perceive(row, codes)

    look(world.initial_row(episode))
    views, cov, times, rep = [-1], [rec.coverage], [], [False]
    grids = [quantise(rec.prob)] if protocol.keep_grids else []
    limit = protocol.budget if name == "budget" else protocol.max_steps
    stop = "budget" if name == "budget" else "max_steps"
    choices, oracle = [], []
    for _ in range(limit):
        st = rec.state(episode, planner.needs_truth or reference is not None,
                       unvisited_only=name == "budget")
        t0 = time.perf_counter()
        a = int(planner.select(st))
        times.append((time.perf_counter() - t0) * 1e3)
        choices.append(int(getattr(planner, "first_choice", a)))   # before the unvisited rule
        if reference is not None:
            oracle.append(int(reference.select(st)))
        if not 0 <= a < world.n_classes:
            raise NBVError(f"planner {planner.name} returned class {a} (expected 0..{world.n_classes - 1})")
        repeated = a in rec.visited
        if repeated and name == "paper":
            stop = "repeat"
            break
        before = rec.coverage
        if not repeated:
            look(a)
        views.append(a)
        cov.append(rec.coverage)
        rep.append(repeated)
        if protocol.keep_grids:
            grids.append(quantise(rec.prob))
        if name == "paper" and rec.coverage <= before:
            stop = "no_gain"
            break
    return Episode(planner.name, name, episode, views, cov, times, rep, grids, stop, choices,
                   oracle)
