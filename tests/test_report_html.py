"""Snakemake's own report (``snakemake --report``) after a reduced quick DAG, meshes to REPORT.md
(2 training objects, 1 held-out object, 6 initial views at 160x120, a 1-epoch VoxNet, 1 episode):
the results page holds Table 1 (shown in the page: an HTML file), the comparison table, Figs. 5 to
7, the dataset's figures and the object's curves, each in its stage's category with its caption;
each figure records its own labels (tests/test_captions.py checks the captions against them)."""

from __future__ import annotations

import json
import re
import subprocess
import zipfile
from pathlib import Path

import pytest

from .dagutil import SMALL, SNAKEFILE, SNAKEMAKE, env_for, hydra_list

OVERRIDES = SMALL + ["objects.train=[011_banana,025_mug]", "objects.test=[038_padlock]",
                     "train.epochs=1", "train.batch_size=8", "train.val_fraction=0",
                     "train.log_model=false", "eval.n_episodes=1", "eval.budget=2",
                     "eval.planners=[voxnet,oracle,random,unknown_voxels]"]


@pytest.mark.slow   # a whole DAG (2-4 min on 2 cores)
def test_snakemake_report_holds_the_results(tmp_path):
    work = tmp_path / "rep"
    work.mkdir()
    base = [SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work), "--cores", "2"]
    cfg = ["--config", hydra_list(OVERRIDES), "name=mini", "models=[voxnet]", "threads_train=1"]
    env = env_for(work, NBV_TRACKING="off")
    p = subprocess.run(base + ["all"] + cfg, capture_output=True, text=True, env=env, timeout=900)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-4000:]
    assert (work / "results" / "mini" / "REPORT.md").is_file()
    z = work / "report.zip"
    p = subprocess.run(base + ["--report", str(z)] + cfg, capture_output=True, text=True, env=env,
                       timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-4000:]
    with zipfile.ZipFile(z) as zf:
        names = zf.namelist()
        html = next(zf.read(n).decode() for n in names if n.endswith("report.html"))
    files = {n.rsplit("/", 1)[-1] for n in names}
    for f in ("table1.csv", "table1.html", "choices.csv", "fig6_coverage.png", "fig7_grids.png",
              "curves.png", "comparison.csv", "class_histogram.png", "iterations_histogram.png",
              "grids.png", "examples_per_object.csv", "coverage.png"):
        assert f in files, (f, sorted(files))
    for cat in ("1. Dataset", "2. Training", "3. Evaluation"):
        assert cat in html
    # captions, rendered with the job's wildcards
    assert "Table 1 (" in html and "mini" in html
    assert re.search(r"Coverage curves of .{0,40}038_padlock", html)
    # Table 1 as HTML: the page shows it inline (a CSV file is only a download)
    results = json.loads(re.search(r"var results = (\{.*?\});\s*\n", html, re.S)[1])
    t1 = {Path(k).name: v for k, v in results.items() if Path(k).name.startswith("table1.")}
    assert t1["table1.html"]["mime_type"] == "text/html"
    assert t1["table1.html"]["labels"]["figure"] == "Table 1"
    assert "top row the fixed budget" in next(v["caption"] for k, v in results.items()
                                              if k.endswith("fig6_coverage.png"))
    # every PNG of the run carries its labels
    from nbv.figures import figure_labels

    fig6 = figure_labels(work / "results" / "mini" / "report" / "fig6_coverage.png")
    assert fig6["problems"] == [] and [p["row"] for p in fig6["panels"]] == [0, 1]
