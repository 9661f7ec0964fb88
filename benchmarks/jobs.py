"""Benchmark of what a small workflow job pays besides its work: start-up, imports, tracking.

    python benchmarks/jobs.py [--runs 3] [--object 025_mug]

Times, as medians of ``--runs`` fresh processes:
- the machine's floor for a job: a bare ``python -c "import numpy"``;
- ``import mlflow``; ``import open3d`` as installed, and as nbv loads it (without its Plotly
  viewer, ``nbv.geometry.mesh.o3d``);
- one ``prepare`` job of the quick preset (``python -m nbv.stages.prepare``) with tracking off,
  logging its run at once (as outside Snakemake), and journalling it (as under Snakemake); then
  one process that logs the journalled runs (``flush_journal``), and a flush of
  ``--flush-records`` (40) records, per run (MLflow imported, store open);
- in this process, drawing four 32^3 occupancy grids (the dataset summary's ``grids.png``) with
  ``Axes3D.voxels`` and with ``nbv.figures.draw_grid`` (one collection of visible faces).

``--cases`` picks the tracking cases of the prepare job (default ``off,live,journal``) and
``--panels`` the ways of drawing the grids (default ``voxels,faces``; ``Axes3D.voxels`` takes
minutes on the synthetic grid drawn when the quick preset's shards are absent).
Writes benchmarks/results/jobs.md (``--out``: another folder).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from record import Log, add_out, wall  # noqa: E402



def grids_for_panel():
    """Four occupancy grids of the quick preset's shards when present, else a synthetic one."""
    import numpy as np

    from nbv.shards import dequantise, read_shard

    shards = sorted((REPO / "results" / "quick" / "shards").glob("*.npz"))[:4]
    if len(shards) == 4:
        return [dequantise(read_shard(s, resolution=32).grids[0]) for s in shards], "quick shards"
    g = np.full((32, 32, 32), 0.5)
    g[4:28, 4:28, 2:30] = 0.0
    g[8:24, 8:24, 4:28] = 0.9
    g[10:22, 10:22, 6:26] = 0.5
    return [g] * 4, "a synthetic grid"


def time_panels(runs: int, ways: list[str]) -> tuple[dict[str, float], str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from nbv import figures

    grids, what = grids_for_panel()

    def old(ax, prob, title=""):
        occ = prob > 0.51
        ax.voxels(occ, facecolors=figures.OCCUPIED, edgecolor=(0.05, 0.15, 0.4, 0.6), linewidth=0.2)
        u = np.argwhere(np.abs(prob - 0.5) <= 0.01) + 0.5
        ax.scatter(u[:, 0], u[:, 1], u[:, 2], s=5, c=[figures.UNKNOWN[:3]], alpha=0.35, marker="s",
                   linewidths=0)

    out = {}
    with tempfile.TemporaryDirectory() as d:
        for name, draw in (("voxels", old), ("faces", figures.draw_grid)):
            if name not in ways:
                continue
            ts = []
            for _ in range(runs):
                t0 = time.perf_counter()
                fig = plt.figure(figsize=(12, 3.7))
                for i, g in enumerate(grids):
                    draw(fig.add_subplot(1, 4, i + 1, projection="3d"), g, "")
                figures.save(fig, Path(d) / f"{name}.png")
                ts.append(time.perf_counter() - t0)
            out[name] = statistics.median(ts)
    return out, what


FLUSH = """
import sys, time
from nbv import mlflow_store, tracking
cfg = {"seed": 0, "oracle": {"gap": 0.005, "s_cov": 0.95}, "sensor": {"width": 320}}
for i in range(int(sys.argv[1])):
    with tracking.job_run("label", "bench", cfg, {"object": f"o{i}"}, journal=True) as r:
        r.metrics({f"m{k}": float(k) for k in range(12)})
mlflow_store.open_store()
tracking.ensure_experiment("nbv-bench")
t0 = time.perf_counter()
n = tracking.flush_journal()
print((time.perf_counter() - t0) / n)
"""


def flush_per_run(n: int, results: Path) -> float:
    """Milliseconds per run of one flush of ``n`` journal records (MLflow imported, the store of
    ``results`` open; the store is created first if it is not there, untimed)."""
    env = {**os.environ, "NBV_RESULTS": str(results), "NBV_INVOCATION": "bench",
           "NBV_TRACKING_JOURNAL": "1"}
    p = subprocess.run([sys.executable, "-c", FLUSH, str(n)], cwd=REPO, env=env,
                       capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(p.stderr[-2000:])
    return 1000 * float(p.stdout.split()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--object", default="025_mug")
    ap.add_argument("--flush-records", type=int, default=40,
                    help="journal records of the timed flush (per-run milliseconds)")
    ap.add_argument("--cases", default="off,live,journal",
                    help="tracking cases of the timed prepare job (off, live, journal)")
    ap.add_argument("--panels", default="voxels,faces",
                    help="ways of drawing the grid panel (voxels: Axes3D.voxels; faces: draw_grid)")
    add_out(ap)
    a = ap.parse_args()
    cases_run = [c for c in a.cases.split(",") if c]
    panels = [p for p in a.panels.split(",") if p]
    if bad := set(cases_run) - {"off", "live", "journal"} or set(panels) - {"voxels", "faces"}:
        raise SystemExit(f"unknown --cases/--panels: {sorted(bad)}")
    log = Log()
    py = sys.executable
    figs: dict = {}
    floor = statistics.median(wall([py, "-c", "import numpy"], a.runs))
    figs["floor_s"] = floor
    log.say(f"floor: python -c 'import numpy'      {floor:6.2f} s")
    for key, code in (("import_mlflow", "import mlflow"), ("import_open3d", "import open3d"),
                      ("import_open3d_nbv", "from nbv.geometry.mesh import o3d; o3d()")):
        t = statistics.median(wall([py, "-c", code], a.runs))
        figs[key + "_s"] = t
        log.say(f"{key:34s} {t:6.2f} s  ({t / floor:4.1f}x the floor)")
    with tempfile.TemporaryDirectory() as d:
        res = Path(d) / "results"
        job = [py, "-m", "nbv.stages.prepare", "experiment=quick", "preset=bench", f"object={a.object}",
               f"io.out={d}/objects/{a.object}"]
        base = {"NBV_RESULTS": str(res), "NBV_INVOCATION": "bench"}
        for k in ("MLFLOW_TRACKING_URI", "NBV_PARENT_RUN_ID", "NBV_TRACKING_JOURNAL", "NBV_TRACKING"):
            os.environ.pop(k, None)             # each case sets its own tracking
        if "live" in cases_run:
            wall(job, 1, {**base})                  # creates the store (its schema migration)
        cases = (("off", {"NBV_TRACKING": "off"}), ("live", {}), ("journal", {"NBV_TRACKING_JOURNAL": "1"}))
        for name, env in cases:
            if name not in cases_run:
                continue
            t = statistics.median(wall(job, a.runs, {**base, **env}))
            figs[f"prepare_{name}_s"] = t
            log.say(f"prepare job, tracking {name:8s}        {t:6.2f} s  ({t / floor:4.1f}x the floor)")
        n = len(list((res / ".mlflow-journal").glob("*.json")))
        t = wall([py, "-c", "from nbv import tracking; print(tracking.flush_journal())"], 1, base)[0]
        figs["flush_s"], figs["flush_runs"] = t, n
        log.say(f"flush_journal of {n} runs, one process  {t:6.2f} s  (import mlflow included)")
        per_run = flush_per_run(a.flush_records, res)       # the store of the flush above
        figs["flush_per_run_ms"] = per_run
        log.say(f"flush_journal, per run ({a.flush_records} records, store open) {per_run:5.0f} ms")
    t, what = time_panels(a.runs, panels)
    figs.update({f"panel_{k}_s": v for k, v in t.items()} | {"panel_grids": what})
    if "voxels" in t and "faces" in t:
        log.say(f"4 grids ({what}): Axes3D.voxels {t['voxels']:.2f} s, draw_grid {t['faces']:.2f} s "
                f"({t['voxels'] / t['faces']:.1f}x faster)")
    else:
        log.say(f"4 grids ({what}): " + ", ".join(
            f"{'Axes3D.voxels' if k == 'voxels' else 'draw_grid'} {v:.2f} s" for k, v in t.items()))
    log.say(f"written to {log.write('jobs', figs, a.out)}")


if __name__ == "__main__":
    main()
