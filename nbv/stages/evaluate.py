"""Stage ``evaluate_object``: reconstruct held-out objects with every planner (section 5.3).

    python -m nbv.stages.evaluate experiment=quick object=006_mustard_bottle \
        io.mesh=results/quick/objects/006_mustard_bottle/mesh.ply \
        io.surface=results/quick/objects/006_mustard_bottle/surface.npz \
        io.out=results/quick/eval/006_mustard_bottle \
        eval.models.nbvnet=results/quick/train/example/nbvnet/best.pt eval.models.voxnet=... eval.models.fc=...

    # any trained model on your own folder of meshes (OBJ/PLY/STL/OFF, metres) -> OUT/REPORT.md
    python -m nbv.stages.evaluate eval.meshes=/path/to/meshes eval.models.mynet=/path/to/best.pt io.out=OUT

The loop and the protocols: :mod:`nbv.recon.episode`.

Outputs in ``io.out``: ``steps.csv`` (one row per perception: planner, protocol, episode, step,
view, coverage, gain, decision time, repeated, grid index), ``episodes.csv`` (one row per
reconstruction), ``grids.npz`` (every step's grid, uint8 p*254, compressed), ``summary.json``,
``coverage.png``. MLflow: one run per object (metrics per planner, the files as artifacts).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from .. import tracking
from ..app import Timer, clean_errors, hydra_app, need, to_dict, use_kernels
from ..figures import plot_object_coverage
from ..geometry.mesh import list_mesh_dir, load_mesh, sample_surface
from ..io import load_npz
from ..planning import Planner
from ..recon.evaluation import EvalSpec, evaluate_object, planner_meta, set_threads
from ..specs import plain
from ..report import build_report
from ..tables import write_results

log = logging.getLogger("nbv.evaluate")


def run_object(cfg: DictConfig, name: str, mesh_path: Path, surface: np.ndarray | None,
               out: Path, planners: list[Planner] | None = None) -> dict:
    t = Timer()
    with tracking.job_run("evaluate", cfg.preset, to_dict(cfg), {"object": name},
                          enabled=cfg.tracking, journal=True) as run_:
        with t("load"):
            mesh = load_mesh(mesh_path, watertight=False)
            W = surface if surface is not None else sample_surface(
                mesh, float(cfg.oracle.surface_spacing), seed=int(cfg.seed))
        spec = EvalSpec.from_config(plain(cfg))
        episodes, world, planners = evaluate_object(mesh, W, spec, name, planners, timer=t)
        extra = {"reference": str(cfg.eval.reference), "reference_points": world.n_ref,
                 "surface_points": int(world.masks.n_ref),
                 "observable_fraction": world.observable_fraction,
                 "n_episodes": world.n_episodes, "budget": int(cfg.eval.budget),
                 "protocols": list(cfg.eval.protocols), "preset": cfg.preset,
                 "planner_info": planner_meta(planners),
                 "initial_positions": world.positions[world.n_classes:world.n_classes + world.n_episodes].round(5).tolist(),
                 "seconds": {k: round(v, 4) for k, v in t.seconds.items()}}
        with t("write"):
            summary = write_results(out, name, episodes, world, extra)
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
    use_kernels(cfg)
    set_threads(int(cfg.eval.threads))
    out = Path(need(cfg, "io.out"))
    if cfg.eval.get("meshes"):
        # a folder of meshes: every file is an object; shared planners (networks loaded once)
        meshes = list_mesh_dir(cfg.eval.meshes)
        summaries = []
        for name, path in meshes.items():
            log.info("evaluating %s", name)
            summaries.append(run_object(cfg, name, path, None, out / name))
        build_report(cfg, [out / n for n in meshes], out / "REPORT.md")
        return summaries
    name = need(cfg, "object")
    W = load_npz(need(cfg, "io.surface"), what="surface sample")["points"]
    return [run_object(cfg, name, Path(need(cfg, "io.mesh")), W, out)]


@hydra_app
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
