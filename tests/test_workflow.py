"""End to end: the Snakemake data DAG on a user's folder of two small meshes (plus a bad one)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

REPO = Path(__file__).resolve().parent.parent
SNAKEMAKE = str(Path(sys.executable).parent / "snakemake")
SMALL = '["viewsphere.n_initial=6","sensor.width=160","sensor.height=120","sensor.fx=131.25","sensor.fy=131.25"]'


def smk(work: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "NBV_TRACKING": "on", "NBV_RESULTS": str(work / "results")}
    env.pop("MLFLOW_TRACKING_URI", None)
    p = subprocess.run([SNAKEMAKE, "-s", str(REPO / "Snakefile"), "--directory", str(work), "--cores", "2",
                        "--config", f"meshes={work / 'meshes'}", f"hydra={SMALL}", *args],
                       capture_output=True, text=True, env=env, timeout=600)
    if check and p.returncode != 0:
        raise AssertionError(p.stdout[-3000:] + p.stderr[-3000:])
    return p


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    w = tmp_path_factory.mktemp("wf")
    (w / "meshes").mkdir()
    box = o3d.geometry.TriangleMesh.create_box(0.12, 0.08, 0.1)
    o3d.io.write_triangle_mesh(str(w / "meshes" / "box.ply"), box)
    sph = o3d.geometry.TriangleMesh.create_sphere(0.05, resolution=30)
    o3d.io.write_triangle_mesh(str(w / "meshes" / "1e3.obj"), sph)   # a name Hydra would read as a float
    (w / "meshes" / "bad.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    return w


def test_bad_mesh_fails_alone_then_the_dag_completes(work):
    out = work / "results" / "custom-meshes"
    p = smk(work, "--keep-going", check=False)
    assert p.returncode != 0
    log = (out / "logs" / "prepare" / "bad.log").read_text()
    assert "bad.obj" in log and "NaN" in log
    assert not (out / "objects" / "bad").exists()              # nothing written for it
    for name in ("box", "1e3"):                               # the others still ran
        assert (out / "shards" / f"{name}.npz").is_file()
    (work / "meshes" / "bad.obj").unlink()
    smk(work)
    idx = json.loads((out / "dataset" / "index.json").read_text())
    assert sorted(s["object"] for s in idx["shards"]) == ["1e3", "box"]
    assert idx["n_examples"] > 0
    from nbv.shards import read_shard

    for s in idx["shards"]:
        sh = read_shard(out / "dataset" / s["path"], resolution=32)
        assert sh.n == s["n_examples"] and sh.meta["n_initial_views"] == 6
        assert set(np.unique(sh.fields["initial_view"])) <= set(range(6))
        assert (sh.fields["coverage_after"] > sh.fields["coverage_before"]).all()
    summary = (out / "dataset" / "summary.md").read_text()
    assert "| 1e3" in summary and "Class histogram" in summary
    for f in ("class_histogram.png", "grids.png", "examples_per_object.csv", "coverage_per_iteration.md"):
        assert (out / "dataset" / f).stat().st_size > 0
    for rule in ("prepare", "render", "label"):
        assert (out / "benchmarks" / rule / "box.tsv").is_file()

    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{work / 'results' / 'mlflow.db'}")
    runs = mlflow.search_runs(experiment_names=["nbv-custom-meshes"])
    ok = runs[runs["status"] == "FINISHED"]
    last = ok[ok["tags.nbv.rule"] == "dataset_summary"]["tags.nbv.invocation"].iloc[0]
    mine = runs[runs["tags.nbv.invocation"] == last]
    parent = mine[mine["tags.nbv.rule"] == "workflow"]
    assert len(parent) == 1 and parent["status"].iloc[0] == "FINISHED"
    children = mine[mine["tags.nbv.rule"] != "workflow"]
    assert (children["tags.mlflow.parentRunId"] == parent["run_id"].iloc[0]).all()
    # the second invocation re-ran only what the failure left undone: the summary
    assert sorted(children["tags.nbv.rule"]) == ["dataset_summary"]
    labels = ok[ok["tags.nbv.rule"] == "label"]
    assert sorted(labels["tags.nbv.wildcard.object"]) == ["1e3", "box"]
    assert (labels["metrics.examples"] > 0).all()
    assert labels["params.oracle.gap"].astype(float).eq(0.005).all()
    assert labels["tags.output.shard.sha256"].str.len().eq(64).all()
    failed = runs[runs["status"] == "FAILED"]
    assert sorted(failed["tags.nbv.rule"]) == ["prepare", "workflow"]   # the job and its invocation
    assert list(failed[failed["tags.nbv.rule"] == "prepare"]["tags.nbv.wildcard.object"]) == ["bad"]


def test_dry_run_of_reproduce_paper_lists_paper_scale_jobs(tmp_path):
    p = subprocess.run([SNAKEMAKE, "-s", str(REPO / "Snakefile"), "--directory", str(tmp_path), "-n",
                        "reproduce_paper"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    counts = dict(re.findall(r"^(\w+)\s+(\d+)\s*$", p.stdout, flags=re.M))
    assert counts["prepare_object"] == "17"       # 14 training + 3 held-out objects
    assert counts["render_views"] == "14" and counts["label_oracle"] == "14"
    assert counts["train_model"] == "3"
    assert "results/paper/shards/077_rubiks_cube.npz" in p.stdout
