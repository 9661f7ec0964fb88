"""A real one-node SLURM cluster (Debian's slurm-wlm, brought up by scripts/slurm/up.sh): the reduced
data DAG plus one tiny training job through ``--executor slurm`` with the project's profile, and a
Hydra multirun through hydra-submitit-launcher (``hydra/launcher=slurm``).

Needs root and apt-get (the packages are installed when missing); elsewhere the tests are skipped
with the reason, shown as a warning in pytest's summary. Every daemon is stopped by PID at the end,
also when a test fails (scripts/slurm/down.sh)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from .dagutil import REPO, SMALL, TINY_TRAIN, env_for, make_meshes, smk_cmd

UP, DOWN = REPO / "scripts" / "slurm" / "up.sh", REPO / "scripts" / "slurm" / "down.sh"
PROFILE = REPO / "profiles" / "slurm"
# test-cluster settings on top of the profile: no accounting there (so squeue, not sacct), fast
# polling, kept logs, short latency-wait (a local disk), no retries (a failure must show)
FAST = ["--slurm-status-command", "squeue", "--slurm-init-seconds-before-status-checks", "2",
        "--seconds-between-status-checks", "2", "--slurm-keep-successful-logs",
        "--latency-wait", "5", "--retries", "0", "--jobs", "8"]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    d = tmp_path_factory.mktemp("slurm")
    os.chmod(d, 0o755)
    p = subprocess.run(["bash", str(UP), str(d)], capture_output=True, text=True, timeout=900)
    try:
        if p.returncode == 77:
            reason = p.stderr.strip().splitlines()[-1]
            warnings.warn(f"SLURM tests skipped: {reason}", pytest.PytestWarning)
            pytest.skip(reason)
        assert p.returncode == 0, f"scripts/slurm/up.sh failed ({p.returncode}):\n{p.stderr[-4000:]}"
        env = {"SLURM_CONF": str(d / "slurm.conf")}
        yield d, env
    finally:
        q = subprocess.run(["bash", str(DOWN), str(d)], capture_output=True, text=True, timeout=120)
        print(q.stderr)
        assert q.returncode == 0, f"daemons left running: {q.stderr}"


# Default: the per-object rules of the reduced data DAG grouped into one SLURM job per object
# (`--groups`, as one would for many small jobs on a real cluster), then the summary as its own
# SLURM job: 3 SLURM jobs, 7 rule jobs, two scheduling rounds (~1-2 min on 2 busy cores).
# Slow variant: one SLURM job per rule plus a tiny training job (5 rounds, ~3-4 min).
GROUPED = ["--groups", "prepare_object=obj", "render_views=obj", "label_oracle=obj"]
RULE_JOBS = {"prepare_object": 2, "render_views": 2, "label_oracle": 2, "dataset_summary": 1}
LOCAL_JOBS = {"screen_meshes": 1, "dataset_index": 1}   # localrules: run by Snakemake, no SLURM job


@pytest.mark.parametrize("variant", [pytest.param("grouped", marks=pytest.mark.slow),
                                     pytest.param("per_rule_with_training",
                                                  marks=pytest.mark.slow)])
def test_dag_through_slurm_executor(cluster, tmp_path, variant):
    cdir, cenv = cluster
    work = tmp_path / "wf"
    make_meshes(work / "meshes", 2)
    out = work / "results" / "custom-meshes"
    targets = ["all"]
    extra = GROUPED if variant == "grouped" else []
    if variant != "grouped":
        targets.append("results/custom-meshes/train/example/voxnet/metrics.json")
    cmd = ["timeout", "-k", "10", "400",
           *smk_cmd(work, *targets, "--workflow-profile", str(PROFILE), *FAST, *extra, cores=None,
                    overrides=SMALL + TINY_TRAIN, config=("threads_train=1",))]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env_for(work, **cenv), timeout=460)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-5000:]
    log = p.stdout + p.stderr

    # outputs
    idx = json.loads((out / "dataset" / "index.json").read_text())
    assert sorted(s["object"] for s in idx["shards"]) == ["ball1", "box0"] and idx["n_examples"] > 0
    assert (out / "dataset" / "summary.md").stat().st_size > 0
    rule_jobs = dict(RULE_JOBS)
    if variant != "grouped":
        metrics = json.loads((out / "train" / "example" / "voxnet" / "metrics.json").read_text())
        assert len(metrics["history"]["train_loss"]) == 2
        assert (out / "train" / "example" / "voxnet" / "best.pt").is_file()
        rule_jobs["train_model"] = 1

    # SLURM's logs: one per SLURM job, .snakemake/slurm_logs/<rule_R|group_G>/<wildcards>/<id>.log
    submitted = dict(re.findall(r"Job (\S+) has been submitted with SLURM jobid (\d+)", log))
    logs = sorted((work / ".snakemake" / "slurm_logs").rglob("*.log"))
    log_ids = {f.stem.split("_")[0] for f in logs}
    assert log_ids == set(submitted.values()), (sorted(map(str, logs)), submitted)
    n_slurm = 3 if variant == "grouped" else sum(rule_jobs.values())
    assert len(log_ids) == n_slurm
    if variant == "grouped":
        assert len([f for f in logs if "group_obj" in str(f)]) == 2
    # the controller allocated every one of them
    ctld = (cdir / "log" / "slurmctld.log").read_text()
    for j in log_ids:
        assert re.search(rf"JobId={j}\b", ctld), j

    # MLflow: every rule job's run carries the id of the SLURM job it ran in; one parent
    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{work / 'results' / 'mlflow.db'}")
    runs = mlflow.search_runs(experiment_names=["nbv-custom-meshes"])
    jobs = runs[runs["tags.nbv.rule"] != "workflow"]
    stages = {"prepare": "prepare_object", "render": "render_views", "label": "label_oracle",
              "dataset_summary": "dataset_summary", "train": "train_model",
              "screen": "screen_meshes"}
    counts = jobs["tags.nbv.rule"].map(lambda r: stages.get(r, r)).value_counts().to_dict()
    assert counts == {**rule_jobs, **LOCAL_JOBS}, counts
    assert (jobs["status"] == "FINISHED").all()
    local = jobs["tags.nbv.rule"].isin(["screen", "dataset_index"])
    assert jobs[local]["tags.nbv.slurm.job_id"].isna().all()
    jobs = jobs[~local]
    assert set(jobs["tags.nbv.slurm.job_id"]) == log_ids
    assert (jobs["tags.nbv.slurm.cluster"] == "nbvtest").all()
    parent = runs[runs["tags.nbv.rule"] == "workflow"]
    assert len(parent) == 1 and parent["status"].iloc[0] == "FINISHED"
    assert (jobs["tags.mlflow.parentRunId"] == parent["run_id"].iloc[0]).all()


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_hydra_multirun_through_submitit(cluster, tmp_path):
    from .test_train import make_dataset

    cdir, cenv = cluster
    index = make_dataset(tmp_path / "data", n_obj=2, n=20)
    res = tmp_path / "results"
    sweep = tmp_path / "multirun"
    # `python -m nbv.stages.train` defines main() in __main__, which cloudpickle (submitit's job transport)
    # copies by value and cannot; importing it from nbv.stages.train sends a reference (docs/faults.md)
    cmd = ["timeout", "-k", "10", "300", sys.executable, "-c", "from nbv.stages.train import main; main()",
           "--config-path", str(REPO / "conf"), "-m", "hydra/launcher=slurm", "hydra.job.name=train",
           "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=2", "hydra.launcher.timeout_min=10",
           "experiment=quick", "model=fc,voxnet", f"io.index={index}", f"hydra.sweep.dir={sweep}",
           "train.epochs=1", "train.batch_size=20", "train.threads=1", "train.progress=false",
           "train.log_model=false"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=360,
                       env={**env_for(tmp_path), **cenv, "NBV_RESULTS": str(res)})
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-5000:]
    ms = [json.loads((sweep / str(j) / "metrics.json").read_text()) for j in (0, 1)]
    assert [m["model"] for m in ms] == ["fc", "voxnet"]
    # the jobs ran under SLURM: a job array, one submitit folder (and log) per task
    tasks = sorted({f.parent.name for f in (sweep / ".submitit").rglob("*_log.out")})
    assert len(tasks) == 2 and len({t.split("_")[0] for t in tasks}) == 1, tasks
    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{res / 'mlflow.db'}")
    client = mlflow.MlflowClient()
    runs = [client.get_run(m["mlflow_run_id"]) for m in ms]
    assert len({r.data.tags["nbv.slurm.job_id"] for r in runs}) == 2
    assert {r.data.tags["nbv.slurm.cluster"] for r in runs} == {"nbvtest"}
    parents = {r.data.tags.get("mlflow.parentRunId") for r in runs}
    assert len(parents) == 1 and None not in parents
