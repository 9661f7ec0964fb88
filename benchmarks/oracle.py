"""Benchmark of the data stages (render, masks, grids, oracle) for a number of paper objects.

    python benchmarks/oracle.py --objects 14            # core work, in-process, one thread
    python benchmarks/oracle.py --objects 14 --workflow # the Snakemake data DAG, MLflow included

The objects are the first ``--objects`` training objects of ``--preset`` (or ``--names``). ``--workflow`` also
runs the Snakemake data DAG of the same objects (``--config name=oracle_bench objects=[...]``)
in a temporary folder, never in the repository's ``results/``. Prints per-stage seconds and
examples/s, writes ``<--out>/oracle.md`` (:mod:`record`) and ends with one JSON line of its
figures.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def config(preset: str):
    from hydra import compose, initialize_config_dir

    from nbv.app import CONF_DIR

    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        return compose("config", overrides=[f"experiment={preset}"])


def objects_of(a) -> list[str]:
    """The objects benchmarked: ``--names``, else the preset's first ``--objects`` training objects."""
    if a.names:
        return [n for n in a.names.split(",") if n]
    return list(config(a.preset).objects.train)[:a.objects]


def core(names: list[str], preset: str) -> dict:
    from nbv.app import Timer
    from nbv.recon.label import label_object
    from nbv.geometry.mesh import load_mesh, resolve_object, sample_surface
    from nbv.recon.oracle import OracleParams
    from nbv.recon.renders import Renders, RenderSpec, render_object
    from nbv.specs import plain

    cfg = config(preset)
    spec, p = RenderSpec.from_config(plain(cfg)), OracleParams.from_config(plain(cfg.oracle))
    t = Timer()
    examples, t0 = 0, time.perf_counter()
    for name in names:
        with t("prepare"):
            mesh = load_mesh(resolve_object(name, "ycb", None))
            W = sample_surface(mesh, float(cfg.oracle.surface_spacing))
        a, _ = render_object(mesh, spec, name, progress=False, timer=t)
        from nbv.recon.grid import GridSpec

        r = Renders(a["positions"], a["rotations"], int(a["n_classes"]), a["initial_ids"], a["points"],
                    a["offsets"], a["codes"], GridSpec.for_extent(mesh.vertices.min(0), mesh.vertices.max(0), spec.grid),
                    spec.camera)
        res, _ = label_object(r, W, p, timer=t, progress=False)
        examples += len(res.examples)
        print(f"  {name}: {len(res.examples)} examples", flush=True)
    wall = time.perf_counter() - t0
    return {"objects": len(names), "examples": examples, "wall_s": round(wall, 2),
            "examples_per_s": round(examples / wall, 1),
            "stage_s": {k: round(v, 2) for k, v in t.seconds.items()}}


def snakefile() -> Path:
    """The workflow's Snakefile (at the top level, or workflow/Snakefile in the older layout)."""
    for f in (REPO / "Snakefile", REPO / "workflow" / "Snakefile"):
        if f.is_file():
            return f
    raise SystemExit(f"{REPO}: no Snakefile")


def workflow(preset: str, names: list[str], cores: int) -> dict:
    """Wall time of the Snakemake data DAG (up to the dataset index) of the objects ``names``,
    in a temporary folder."""
    work = Path(tempfile.mkdtemp(prefix="nbv-bench-"))
    try:
        target = "results/oracle_bench/dataset/index.json"
        t0 = time.perf_counter()
        subprocess.run([str(REPO / ".venv/bin/snakemake"), "-s", str(snakefile()), "--directory",
                        str(work), "--cores", str(cores), "--config", f"preset={preset}",
                        "name=oracle_bench", f"objects=[{','.join(names)}]", "--", target],
                       check=True, env={**os.environ, "NBV_RESULTS": str(work / "results")})
        wall = time.perf_counter() - t0
        idx = json.loads((work / target).read_text())
        return {"workflow_wall_s": round(wall, 1), "workflow_examples": idx["n_examples"],
                "workflow_shards": len(idx["shards"]), "cores": cores}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=int, default=14)
    ap.add_argument("--names", default=None, help="comma-separated objects instead (e.g. 025_mug)")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--workflow", action="store_true", help="also time the Snakemake data DAG")
    ap.add_argument("--cores", type=int, default=2)
    import record

    record.add_out(ap)
    a = ap.parse_args()

    log = record.Log()
    say = log.say

    names = objects_of(a)
    out = {"preset": a.preset}
    say(f"core data work, {len(names)} objects of the {a.preset} preset, one process:")
    out.update(core(names, a.preset))
    say(f"  {out['examples']} examples in {out['wall_s']} s = {out['examples_per_s']} examples/s")
    for k, v in out["stage_s"].items():
        say(f"  {k:>12}: {v:7.2f} s")
    if a.workflow:
        say(f"Snakemake data DAG ({a.preset}, {len(names)} objects, --cores {a.cores}, MLflow on):")
        out.update(workflow(a.preset, names, a.cores))
        say(f"  {out['workflow_examples']} examples, {out['workflow_shards']} shards in "
            f"{out['workflow_wall_s']} s wall")
    say(f"written to {log.write('oracle', out, a.out)}")
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
