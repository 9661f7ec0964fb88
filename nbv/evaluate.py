"""Reconstruct held-out objects with every planner (the paper's section 5.3, and beyond).

    python -m nbv.evaluate experiment=quick object=006_mustard_bottle \
        io.mesh=results/quick/objects/006_mustard_bottle/mesh.ply \
        io.surface=results/quick/objects/006_mustard_bottle/surface.npz \
        io.out=results/quick/eval/006_mustard_bottle \
        eval.models.nbvnet=results/quick/train/nbvnet/best.pt eval.models.voxnet=... eval.models.fc=...

    # any trained model on your own folder of meshes (OBJ/PLY/STL/OFF, metres) -> OUT/REPORT.md
    python -m nbv.evaluate eval.meshes=/path/to/meshes eval.models.mynet=/path/to/best.pt io.out=OUT

Loop (per object, per planner, per episode): a random initial pose (``eval.n_episodes`` drawn on
the upper hemisphere with a generator seeded by (``eval.seed``, object name): the same poses for
every planner) -> perceive -> integrate into P_acu (bit masks, :mod:`nbv.coverage`) and the grid M
(:mod:`nbv.grid`) -> the planner picks one of the 14 classes -> move -> perceive -> ...

Protocols

* ``paper``: stop when the planner returns an already visited pose (the move is not made) or when
  the new view did not increase the coverage (the move is made and counted), at most
  ``eval.max_steps`` next-best views. Iterations I = next-best views moved to.
* ``budget``: exactly ``eval.budget`` next-best views; a repeated view gains nothing (the sensor is
  already there, the noise-free perception is identical, so neither P_acu nor M change).

Coverage is measured against the object's surface sample W_obj, restricted to what any view of the
sphere (classes, the configured spiral of initial views and the episodes' initial views) observes
(``eval.reference=observable``, the oracle's default) or the whole sample (``whole``).

Outputs in ``io.out``: ``steps.csv`` (one row per perception: planner, protocol, episode, step,
view, coverage, gain, decision time, repeated, grid index), ``episodes.csv`` (one row per
reconstruction), ``grids.npz`` (every step's grid, uint8 p*254, compressed), ``summary.json``,
``coverage.png``. MLflow: one run per object (metrics per planner, the files as artifacts).
"""

from __future__ import annotations

import csv
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig

from . import tracking
from .app import Timer, clean_errors, need, object_seed, to_dict
from .coverage import popcount, snap, view_masks
from .grid import GridSpec, update_codes
from .io import NBVError, load_npz, save_npz, write_json, write_text
from .label import reference_bits
from .mesh import CleanMesh, list_mesh_dir, load_mesh, sample_surface
from .oracle import OracleParams, iss_keypoint_cells
from .planners import Planner, RayTable, State, Truth, make_planners
from .render import Camera, Renderer
from .shards import quantise
from .views import view_set
from .viewsphere import poses, random_hemisphere

log = logging.getLogger("nbv.evaluate")
STEP_FIELDS = ["object", "planner", "protocol", "episode", "step", "view", "coverage", "gain",
               "decision_ms", "repeated", "grid_index"]
EPISODE_FIELDS = ["object", "planner", "protocol", "episode", "initial_x", "initial_y",
                  "initial_z", "initial_coverage", "final_coverage", "iterations", "stop_reason",
                  "repeats", "median_decision_ms"]


# ----------------------------------------------------------------------------------- the world

def initial_poses(rend: Renderer, n: int, radius: float, min_clear: float,
                  rng: np.random.Generator) -> np.ndarray:
    """``n`` random positions on the upper hemisphere that keep ``min_clear`` from the surface."""
    out = []
    for _ in range(100):
        cand = random_hemisphere(max(n, 8), radius, rng)
        out += list(cand[rend.clearance(cand) >= min_clear])
        if len(out) >= n:
            return np.asarray(out[:n])
    raise NBVError(f"no collision-free initial pose at radius {radius} m (raise viewsphere.radius)")


class World:
    """Ground truth of one object for the evaluation: the 14 class views, the episodes' initial
    views (rows ``C .. C + n_episodes - 1``) and, for the observable reference, the spiral views;
    their grid updates, lattice cells, coverage masks, ISS keypoints of the class views."""

    def __init__(self, mesh: CleanMesh, W: np.ndarray, cfg, name: str, timer: Timer | None = None):
        t = timer or Timer()
        self.name, self.cfg = name, cfg
        self.camera = Camera.from_cfg(cfg.sensor)
        self.spec = GridSpec.for_extent(mesh.vertices.min(0), mesh.vertices.max(0), cfg.grid)
        self.params = OracleParams.from_cfg(cfg.oracle)
        ev = cfg.eval
        with t("scene"):
            self.renderer = Renderer(mesh, self.camera)
        cls_pos, spiral = view_set(cfg)
        vs = cfg.viewsphere
        min_clear = float(vs.min_clearance)
        if (self.renderer.clearance(cls_pos) < min_clear).any():
            raise NBVError(f"object {name}: a class view collides with it; raise viewsphere.radius")
        self.n_classes = len(cls_pos)
        self.n_episodes = int(ev.n_episodes)
        if self.n_episodes < 1:
            raise NBVError(f"eval.n_episodes={self.n_episodes}: must be >= 1")
        init = initial_poses(self.renderer, self.n_episodes, float(vs.radius), min_clear,
                             object_seed(int(ev.seed), name))
        ref_kind = str(ev.reference)
        extra = spiral[self.renderer.clearance(spiral) >= min_clear] if ref_kind == "observable" \
            else np.zeros((0, 3))
        self.positions, self.rotations = poses(np.concatenate([cls_pos, init, extra]))
        centres = self.spec.centres
        V = len(self.positions)
        self.codes = np.zeros((V, self.spec.resolution ** 3), np.int8)
        cells = []
        for v in range(V):
            with t("render"):
                per = self.renderer.render(self.positions[v], self.rotations[v],
                                           rng=object_seed(int(cfg.seed), name, 1_000_000 + v))
            with t("grid_codes"):
                self.codes[v] = update_codes(self.spec, self.camera, per, centres)
            cells.append(snap(per.points, self.params.leaf))
        with t("masks"):
            self.masks = view_masks(cells, W, self.params.leaf, self.params.gap)
        self.ref = reference_bits(self.masks, ref_kind)
        self.n_ref = int(popcount(self.ref))
        if self.n_ref == 0:
            raise NBVError(f"object {name}: no reference point is observable from the view sphere")
        self.observable_fraction = float(popcount(np.bitwise_or.reduce(self.masks.seen, 0))) / self.masks.n_ref
        with t("keypoints"):
            self.kp = np.stack([self.masks.cell_bits(iss_keypoint_cells(cells[j], self.params))
                                for j in range(self.n_classes)])
        self.cls_seen = self.masks.seen[:self.n_classes] & self.ref

    def initial_row(self, episode: int) -> int:
        return self.n_classes + episode

    def ray_table(self) -> RayTable:
        C = self.n_classes
        return RayTable.build(self.spec, self.camera, self.positions[:C], self.rotations[:C],
                              int(self.cfg.eval.rays.side), float(self.cfg.eval.rays.step))


# ----------------------------------------------------------------------------------- the loop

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
        spec = world.spec
        self._lo, self._hi = spec.l_bounds
        self._table = np.array([0.0, spec.l_hit, spec.l_miss])

    def perceive(self, row: int, codes: np.ndarray | None = None) -> None:
        m = self.w.masks
        self.acc_seen |= m.seen[row] & self.w.ref
        self.acc_near |= m.near[row]
        c = self.w.codes[row] if codes is None else codes
        self.L += self._table[c.astype(np.int64)]
        np.clip(self.L, self._lo, self._hi, out=self.L)
        if row < self.w.n_classes:
            self.visited.append(row)

    @property
    def coverage(self) -> float:
        return int(popcount(self.acc_seen)) / self.w.n_ref

    @property
    def prob(self) -> np.ndarray:
        r = self.w.spec.resolution
        return (1.0 / (1.0 + np.exp(-self.L))).reshape(r, r, r)

    def state(self, episode: int, with_truth: bool) -> State:
        truth = None
        if with_truth:
            w = self.w
            truth = Truth(w.cls_seen, w.masks.cells[:w.n_classes], w.masks.n_cells[:w.n_classes],
                          w.kp, self.acc_seen, self.acc_near, w.params.thresh_overlap,
                          w.params.min_keypoints)
        return State(self.prob, tuple(self.visited), episode, truth)


def run_episode(world: World, planner: Planner, episode: int, protocol: str, budget: int = 10,
                max_steps: int = 14, live: bool = False, keep_grids: bool = True) -> Episode:
    """One reconstruction from the episode's initial view (see the module doc for the protocols).
    ``live``: render every perception now (and recompute its grid update) instead of reading the
    world's cache; the result is the same, only the timing differs."""
    if protocol not in ("paper", "budget"):
        raise NBVError(f"protocol {protocol!r}: expected paper or budget")
    rec = Reconstruction(world)

    def look(row: int) -> None:
        codes = None
        if live:
            per = world.renderer.render(world.positions[row], world.rotations[row],
                                        rng=object_seed(int(world.cfg.seed), world.name, 1_000_000 + row))
            codes = update_codes(world.spec, world.camera, per)
        rec.perceive(row, codes)

    look(world.initial_row(episode))
    views, cov, times, rep = [-1], [rec.coverage], [], [False]
    grids = [quantise(rec.prob)] if keep_grids else []
    limit = budget if protocol == "budget" else max_steps
    stop = "budget" if protocol == "budget" else "max_steps"
    for _ in range(limit):
        st = rec.state(episode, planner.needs_truth)
        t0 = time.perf_counter()
        a = int(planner.select(st))
        times.append((time.perf_counter() - t0) * 1e3)
        if not 0 <= a < world.n_classes:
            raise NBVError(f"planner {planner.name} returned class {a} (expected 0..{world.n_classes - 1})")
        repeated = a in rec.visited
        if repeated and protocol == "paper":
            stop = "repeat"
            break
        before = rec.coverage
        if not repeated:
            look(a)
        views.append(a)
        cov.append(rec.coverage)
        rep.append(repeated)
        if keep_grids:
            grids.append(quantise(rec.prob))
        if protocol == "paper" and rec.coverage <= before:
            stop = "no_gain"
            break
    return Episode(planner.name, protocol, episode, views, cov, times, rep, grids, stop)


# ----------------------------------------------------------------------------------- summaries

def summarise(episodes: list[Episode], checkpoints=(3, 5, 10)) -> dict:
    """Per planner: the paper protocol's mean / std final coverage (%) and mean iterations; the
    budget protocol's mean coverage (%) after each number of views; median decision time."""
    out: dict[str, dict] = {}
    for name in dict.fromkeys(e.planner for e in episodes):
        eps = [e for e in episodes if e.planner == name]
        paper = [e for e in eps if e.protocol == "paper"]
        bud = [e for e in eps if e.protocol == "budget"]
        times = [t for e in eps for t in e.decision_ms]
        s: dict = {"median_decision_ms": float(np.median(times)) if times else None,
                   "decisions": len(times)}
        if paper:
            f = np.array([e.final_coverage for e in paper]) * 100
            s["paper"] = {"coverage_mean": float(f.mean()), "coverage_std": float(f.std(ddof=1)) if len(f) > 1 else 0.0,
                          "iterations_mean": float(np.mean([e.iterations for e in paper])),
                          "initial_coverage_mean": float(np.mean([e.coverage[0] for e in paper]) * 100),
                          "stop_reasons": {r: sum(e.stop_reason == r for e in paper)
                                           for r in ("repeat", "no_gain", "max_steps")}}
        if bud:
            curves = np.array([e.coverage for e in bud]) * 100
            s["budget"] = {"k": curves.shape[1] - 1, "coverage_mean": curves.mean(0).tolist(),
                           "coverage_std": curves.std(0, ddof=1).tolist() if len(bud) > 1 else [0.0] * curves.shape[1],
                           "repeats_mean": float(np.mean([sum(e.repeated) for e in bud])),
                           **{f"coverage_at_{k}": float(curves[:, k].mean()) for k in checkpoints
                              if k < curves.shape[1]}}
        out[name] = s
    return out


def write_results(out: Path, name: str, episodes: list[Episode], world: World | None,
                  extra: dict) -> dict:
    """steps.csv, episodes.csv, grids.npz, summary.json (see the module doc)."""
    out.mkdir(parents=True, exist_ok=True)
    rows, erows, grids = [], [], []
    for e in episodes:
        for s, (v, c) in enumerate(zip(e.views, e.coverage)):
            gi = -1
            if e.grids:
                gi = len(grids)
                grids.append(e.grids[s])
            rows.append({"object": name, "planner": e.planner, "protocol": e.protocol,
                         "episode": e.episode, "step": s, "view": v, "coverage": round(c, 6),
                         "gain": round(c - (e.coverage[s - 1] if s else 0.0), 6),
                         "decision_ms": round(e.decision_ms[s - 1], 4) if s else "",
                         "repeated": int(e.repeated[s]), "grid_index": gi})
        pos = world.positions[world.initial_row(e.episode)] if world is not None else [np.nan] * 3
        erows.append({"object": name, "planner": e.planner, "protocol": e.protocol,
                      "episode": e.episode, "initial_x": round(float(pos[0]), 5),
                      "initial_y": round(float(pos[1]), 5), "initial_z": round(float(pos[2]), 5),
                      "initial_coverage": round(e.coverage[0], 6),
                      "final_coverage": round(e.final_coverage, 6), "iterations": e.iterations,
                      "stop_reason": e.stop_reason, "repeats": sum(e.repeated),
                      "median_decision_ms": round(float(np.median(e.decision_ms)), 4)
                      if e.decision_ms else ""})
    _write_csv(out / "steps.csv", STEP_FIELDS, rows)
    _write_csv(out / "episodes.csv", EPISODE_FIELDS, erows)
    if grids:
        save_npz(out / "grids.npz", compress=True, grids=np.stack(grids))
    summary = {"schema": "nbv-eval/1", "object": name, "planners": summarise(episodes), **extra}
    write_json(out / "summary.json", summary)
    return summary


def _write_csv(path: Path, fields: list[str], rows: list[dict]) -> None:
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_text(path, buf.getvalue())


# ----------------------------------------------------------------------------------- the app

def set_threads(n: int) -> None:
    import torch

    torch.set_num_threads(max(1, int(n)))
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(max(1, int(n)))
    except ImportError:
        pass


def evaluate_object(mesh: CleanMesh, W: np.ndarray, cfg, name: str,
                    planners: list[Planner] | None = None, timer: Timer | None = None):
    """Build the world and run every planner under every protocol; returns (episodes, world,
    planners)."""
    t = timer or Timer()
    ev = cfg.eval
    with t("world"):
        world = World(mesh, W, cfg, name, timer=t)
    if planners is None:
        with t("planners"):
            planners = make_planners(list(ev.planners), model_sources(cfg), world.ray_table,
                                     world.n_classes, int(ev.seed), float(ev.unknown_tol),
                                     bool(ev.fast_nbvnet), bool(ev.classic_exclude_visited),
                                     float(ev.ig_unknown_occupancy))
    protocols = list(ev.protocols)
    episodes = []
    for pl in planners:
        with t(f"plan_{pl.name}"):
            for proto in protocols:
                for e in range(world.n_episodes):
                    episodes.append(run_episode(world, pl, e, proto, int(ev.budget),
                                                int(ev.max_steps), keep_grids=bool(ev.save_grids)))
    return episodes, world, planners


def model_sources(cfg) -> dict:
    """Network name -> checkpoint / MLflow URI from ``eval.models`` and ``io.checkpoint``."""
    models = {k: v for k, v in dict(cfg.eval.models or {}).items() if v}
    ck = cfg.io.get("checkpoint")
    if ck:
        from .planners import load_network

        models.setdefault(load_network(ck).name, ck)
    return models


def _planner_meta(planners: list[Planner]) -> dict:
    meta = {}
    for p in planners:
        m = {"kind": p.kind}
        if getattr(p, "source", None):
            m["source"] = str(p.source)
            m["forward"] = getattr(p, "path", "torch")
            m["forward_race_best_ms"] = getattr(p, "timing", None)
        if hasattr(p, "fallbacks"):
            m["fallbacks"] = p.fallbacks
        meta[p.name] = m
    return meta


def run_object(cfg: DictConfig, name: str, mesh_path: Path, surface: np.ndarray | None,
               out: Path, planners: list[Planner] | None = None) -> dict:
    t = Timer()
    with tracking.job_run("evaluate", cfg.preset, to_dict(cfg), {"object": name},
                          enabled=cfg.tracking) as run_:
        with t("load"):
            mesh = load_mesh(mesh_path)
            W = surface if surface is not None else sample_surface(
                mesh, float(cfg.oracle.surface_spacing), seed=int(cfg.seed))
        episodes, world, planners = evaluate_object(mesh, W, cfg, name, planners, timer=t)
        extra = {"reference": str(cfg.eval.reference), "reference_points": world.n_ref,
                 "surface_points": int(world.masks.n_ref),
                 "observable_fraction": world.observable_fraction,
                 "n_episodes": world.n_episodes, "budget": int(cfg.eval.budget),
                 "protocols": list(cfg.eval.protocols), "preset": cfg.preset,
                 "planner_info": _planner_meta(planners),
                 "initial_positions": world.positions[world.n_classes:world.n_classes + world.n_episodes].round(5).tolist(),
                 "seconds": {k: round(v, 4) for k, v in t.seconds.items()}}
        with t("write"):
            summary = write_results(out, name, episodes, world, extra)
            from .report import plot_object_coverage

            plot_object_coverage(out / "steps.csv", out / "coverage.png", name)
        if run_:
            m = {}
            for pn, s in summary["planners"].items():
                if s.get("median_decision_ms") is not None:
                    m[f"{pn}.decision_ms"] = s["median_decision_ms"]
                for k, v in (s.get("paper") or {}).items():
                    if isinstance(v, float):
                        m[f"{pn}.paper.{k}"] = v
                for k, v in (s.get("budget") or {}).items():
                    if k.startswith("coverage_at_") or k == "repeats_mean":
                        m[f"{pn}.budget.{k}"] = v
            run_.metrics({**m, "reference_points": world.n_ref,
                          "observable_fraction": world.observable_fraction,
                          **{f"seconds_{k}": v for k, v in t.seconds.items()}})
            for f in ("steps.csv", "episodes.csv", "summary.json", "coverage.png"):
                run_.artifact(out / f)
            if (out / "grids.npz").exists():
                run_.file_ref("grids", out / "grids.npz")
    return summary


@clean_errors
def run(cfg: DictConfig) -> list[dict]:
    set_threads(int(cfg.eval.threads))
    out = Path(need(cfg, "io.out"))
    if cfg.eval.get("meshes"):
        # a folder of meshes: every file is an object; shared planners (networks loaded once)
        meshes = list_mesh_dir(cfg.eval.meshes)
        summaries = []
        for name, path in meshes.items():
            log.info("evaluating %s", name)
            summaries.append(run_object(cfg, name, path, None, out / name))
        from .report import build_report

        build_report(cfg, [out / n for n in meshes], out / "REPORT.md")
        return summaries
    name = need(cfg, "object")
    W = load_npz(need(cfg, "io.surface"), what="surface sample")["points"]
    return [run_object(cfg, name, Path(need(cfg, "io.mesh")), W, out)]


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    for s in run(cfg):
        print(f"evaluated {s['object']} (reference {s['reference']}, {s['reference_points']} points):")
        for pn, p in s["planners"].items():
            pa, bu = p.get("paper", {}), p.get("budget", {})
            print(f"  {pn:>15}: paper {pa.get('coverage_mean', float('nan')):6.2f} ± "
                  f"{pa.get('coverage_std', float('nan')):5.2f} % in {pa.get('iterations_mean', float('nan')):4.1f} it"
                  f" | budget@10 {bu.get('coverage_at_10', float('nan')):6.2f} %"
                  f" | {p['median_decision_ms']:.3f} ms/decision")


if __name__ == "__main__":
    main()
