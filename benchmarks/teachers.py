"""The teachers side by side on the DEVELOPMENT objects (issue 32, item 2): which planner that knows
the ground truth is the strongest teacher, as a fixed-budget planner, against `unknown_voxels`.

    .venv/bin/python benchmarks/teachers.py                       # the 20 development objects
    .venv/bin/python benchmarks/teachers.py --objects 4 --episodes 3 \
        --planners oracle_free,lookahead_free_sum,unknown_voxels
    .venv/bin/python benchmarks/teachers.py --planners oracle_free,unknown_voxels \
        --models nbvnet=results/quick/train/example/nbvnet/best.pt      # networks beside them

The objects are the ``dev`` role of :mod:`nbv.geometry.sources` (pybullet_data meshes, never YCB,
never the benchmark's test objects; ``--role dev_shapes``: the development shapes of
:mod:`nbv.geometry.shapes`, ``dev_all``: both; ``--poses N``: each also in N-1 seeded poses on
another face): a teacher is chosen here, and the test objects are looked
at once, by ``snakemake benchmark``. Each object goes through the real stages: ``nbv.stages.prepare``
(``objects.source=pybullet objects.scale=auto``, as the benchmark's prepare jobs) and
``nbv.stages.evaluate`` (fixed budget, ``eval.n_episodes`` random initial views, the quick
preset's sensor and view sphere unless ``--preset``); the tables are :func:`nbv.benchmark.compute`'s:
mean coverage after 1..budget views with a 95 % interval over objects, the paired difference to
``unknown_voxels`` with a paired bootstrap interval, wins / ties / losses. Writes
benchmarks/results/teachers.md (``--out``: another folder); ``--work DIR`` keeps the prepared
meshes and evaluation folders (a rerun reuses them). ``--role test`` runs the benchmark's TEST
objects instead, for a teacher already chosen here (once per configuration), into
benchmarks/results/teachers_test.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import record  # noqa: E402

DEFAULT_PLANNERS = ("oracle", "oracle_free", "lookahead", "lookahead_free", "lookahead_sum",
                    "lookahead_free_sum", "lookahead_free_d3_sum", "unknown_voxels")


def compose(preset: str, overrides: list[str]):
    from hydra import compose as hcompose, initialize_config_dir

    from nbv.app import CONF_DIR

    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        return hcompose("config", overrides=[f"experiment={preset}", "tracking=false", *overrides])


def prepare(name: str, preset: str, folder: Path) -> None:
    """``nbv.stages.prepare`` of object ``name`` (a pose instance ``<object>.pose<k>`` turned onto
    another face) into ``folder``, unless it holds it already."""
    from nbv.geometry import sources
    from nbv.stages import prepare as stage

    if (folder / "surface.npz").is_file():
        return
    stage.prepare(compose(preset, [f"object={name}", f"objects.source={sources.SOURCE}",
                               "objects.scale=auto", f"objects.auto_extent={sources.AUTO_EXTENT}",
                               "objects.pose_faces=true",
                               f"io.out={folder}"]))


def evaluate(name: str, preset: str, mesh_dir: Path, out: Path, planners: list[str],
             settings: list[str]) -> None:
    """``nbv.stages.evaluate`` on one prepared object, fixed budget, in ``out`` (``settings``:
    more overrides: the budget, the episodes, the networks' checkpoints)."""
    from nbv.stages import evaluate as stage

    if (out / "summary.json").is_file():
        return
    stage.run(compose(preset, [f"object={name}", f"io.mesh={mesh_dir / 'mesh.ply'}",
                               f"io.surface={mesh_dir / 'surface.npz'}", f"io.out={out}",
                               f"eval.planners=[{','.join(planners)}]", "eval.protocols=[budget]",
                               "eval.save_grids=false", "eval.progress=false", *settings]))


def request_key(planners: list[str], settings: list[str], models: dict[str, str],
                preset: str) -> str:
    """12 hex digits naming one evaluation request inside ``--work``: the planners, the budget
    and episodes, the preset and each network's checkpoint by its bytes (SHA-256), so that a
    rerun reuses only evaluations of the same request (another checkpoint at the same path, or
    another planner list, evaluates again); an ensemble ``A.pt+B.pt`` by each member's bytes."""
    import hashlib

    from nbv.io import sha256_file

    req = {"planners": list(planners), "settings": list(settings), "preset": preset,
           "models": {n: "+".join(sha256_file(Path(m)) for m in s.split("+"))
                      for n, s in sorted(models.items())}}
    return hashlib.sha256(json.dumps(req, sort_keys=True).encode()).hexdigest()[:12]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=int, default=None, help="the first N objects of the role")
    ap.add_argument("--role", choices=("dev", "dev_shapes", "dev_all", "test"), default="dev",
                    help="the development objects (choose here): pybullet's random objects (dev), "
                    "the procedural shapes' (dev_shapes) or both (dev_all); or the test objects "
                    "(once)")
    ap.add_argument("--poses", type=int, default=1,
                    help="each object also in N-1 seeded poses turned onto another face "
                    "(<object>.pose<k>, objects.pose_faces=true, as a training's objects.poses)")
    ap.add_argument("--episodes", type=int, default=10, help="random initial views per object")
    ap.add_argument("--budget", type=int, default=5, help="next-best views per episode")
    ap.add_argument("--planners", default=",".join(DEFAULT_PLANNERS),
                    help="comma-separated planner names (unknown_voxels is the baseline)")
    ap.add_argument("--models", default="",
                    help="networks beside the teachers: NAME=best.pt[,NAME=best.pt...]; an "
                    "ensemble of checkpoints (mean log-softmax): NAME=a.pt+b.pt")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--work", type=Path, default=None, help="keep the objects and evaluations here")
    ap.add_argument("--name", default=None, help="the result file's name (default: teachers, "
                    "or teachers_test with --role test)")
    record.add_out(ap)
    a = ap.parse_args()

    from nbv import benchmark as nbench
    from nbv.geometry import sources

    planners = [p.strip() for p in a.planners.split(",") if p.strip()]
    models = dict(m.split("=", 1) for m in a.models.split(",") if m.strip())
    planners = list(models) + [p for p in planners if p not in models]
    if nbench.BASELINE not in planners:
        planners.append(nbench.BASELINE)
    settings = [f"eval.budget={a.budget}", f"eval.n_episodes={a.episodes}",
                *(f"++eval.models.{n}=" + "+".join(str(Path(m).resolve()) for m in s.split("+"))
                  for n, s in models.items())]
    from nbv.geometry import shapes

    names = {"dev": sources.roles()["dev"], "test": sources.roles()["test"],
             "dev_shapes": shapes.roles()["dev"],
             "dev_all": sources.roles()["dev"] + shapes.roles()["dev"]}[a.role][:a.objects]
    what = {"dev": "development", "test": "test", "dev_shapes": "development (shapes)",
            "dev_all": "development (random objects and shapes)"}[a.role]
    if a.poses < 1:
        ap.error(f"--poses {a.poses}: expected 1 or more")
    names = [f"{n}.pose{k}" if k else n for n in names for k in range(a.poses)]
    count = (f"{len(names)} {what} objects" if a.poses == 1 else
             f"{len(names) // a.poses} {what} objects in {a.poses} poses each ({len(names)} instances)")
    work = a.work or Path(tempfile.mkdtemp(prefix="nbv-teachers-"))
    evals = work / "eval" / request_key(planners, settings[:2], models, a.preset)
    log = record.Log()
    log.say(f"teachers on {count} ({a.preset} preset), "
            f"{a.episodes} episodes each, fixed budget {a.budget}: {', '.join(planners)}")
    t0 = time.perf_counter()
    dirs = []
    try:
        for i, n in enumerate(names):
            t1 = time.perf_counter()
            prepare(n, a.preset, work / "objects" / n)
            evaluate(n, a.preset, work / "objects" / n, evals / n, planners, settings)
            dirs.append(evals / n)
            log.say(f"  [{i + 1}/{len(names)}] {n}: {time.perf_counter() - t1:.1f} s")
        summaries = [json.loads((d / "summary.json").read_text()) for d in dirs]
        for d, sm in zip(dirs, summaries):
            missing = [p for p in planners if p not in sm.get("planners", {})]
            if missing:
                raise SystemExit(f"{d / 'summary.json'}: has no {', '.join(missing)}; delete the "
                                 "folder to evaluate it again")
        res = nbench.compute(summaries, order=planners)
    finally:
        if a.work is None:
            shutil.rmtree(work, ignore_errors=True)
    log.say(f"\nmean coverage (%) over {res['n_objects']} objects, 95 % interval; paired "
            f"difference to {nbench.BASELINE} (bootstrap 95 %); wins / ties / losses")
    views = [v for v in (1, 2, 3, 5) if v <= a.budget]
    log.say(f"{'planner':>22} " + " ".join(f"{'after ' + str(v):>24}" for v in views))
    for p in res["planners"]:
        cells = []
        for v in views:
            r = res["coverage"][p][v - 1]
            d = f" {r['diff']:+.2f} [{r['diff_low']:+.2f},{r['diff_high']:+.2f}]" if "diff" in r \
                else ""
            cells.append(f"{r['mean']:6.2f}{d}")
        r3 = res["coverage"][p][min(3, a.budget) - 1]
        wtl = (f"  W/T/L@{r3['views']} {r3['wins']}/{r3['ties']}/{r3['losses']}, within 1 "
               f"point {r3['within']}/{res['n_objects']}") if "wins" in r3 else ""
        log.say(f"{p:>22} " + " ".join(f"{c:>24}" for c in cells) + wtl)
    log.say(f"\n{time.perf_counter() - t0:.0f} s in all")
    figures = {"objects": names, "episodes": a.episodes, "budget": a.budget, "preset": a.preset,
               "poses": a.poses,
               "models": models,
               "coverage": res["coverage"], "per_object": res["per_object"], "role": a.role}
    log.write(a.name or ("teachers_test" if a.role == "test" else "teachers"), figures, a.out)
    k = min(3, a.budget)
    print(json.dumps({"objects": len(names), "planners": res["planners"], "views": k,
                      "coverage": {p: res["coverage"][p][k - 1]["mean"] for p in res["planners"]}}))


if __name__ == "__main__":
    main()
