"""Faults: kill -9 of the whole DAG at random moments, then the same command (no ``--unlock``, no
``--rerun-incomplete``) gives outputs identical to an uninterrupted run; kill -9 of training mid-epoch, then resume gives the same
metrics; the same seed gives the same bytes.

Reduced preset (tests/dagutil.py): 2 meshes, 6 initial views at 160x120, a 2-epoch VoxNet, tracking
on. Default: 2 kills; ``-m slow``: 10 kills. The seed of the kill moments is
printed (NBV_FAULT_SEED=... replays it)."""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from .dagutil import (REF_CONFIG, REF_OVERRIDES, REF_TARGETS, REPO, diff_digests, env_for,
                      kill_group, no_temp_files, npz_complete, output_digest, reference_run, smk,
                      smk_cmd)


def check_no_partial_outputs(out: Path) -> None:
    """Every file under its final name is complete (atomic writes): .npz load fully, .json parse,
    checkpoints load; temporary files may remain (kill -9 cannot clean up) but never as outputs."""
    for p in out.rglob("*"):
        if not p.is_file() or p.name.startswith("."):
            continue
        if p.suffix == ".npz":
            assert npz_complete(p), f"{p}: truncated"
        elif p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".pt":
            import torch

            torch.load(p, map_location="cpu", weights_only=True)


@pytest.mark.slow      # 55-96 s with its random kill moments (the default run keeps the training one)
@pytest.mark.parametrize("kills", [2, 10])
def test_kill9_dag_then_rerun_incomplete_is_identical(tmp_path_factory, tmp_path, kills):
    ref = reference_run(tmp_path_factory)
    seed = int(os.environ.get("NBV_FAULT_SEED", time.time_ns() % 100000))
    rng = random.Random(seed)
    print(f"NBV_FAULT_SEED={seed}")
    work = tmp_path / "killed"
    work.mkdir()
    meshes = ref / "meshes"          # the same source files (their path is in the configs)
    out = work / "results" / "custom-meshes"
    moments = []
    finished_early = 0
    # every start is the same command, with no --unlock or --rerun-incomplete: a kill -9 leaves
    # Snakemake's lock and incomplete jobs behind, which the workflow clears (stale locks) and the
    # default profile reruns (rerun-incomplete)
    cmd = smk_cmd(work, *REF_TARGETS, meshes=meshes, overrides=REF_OVERRIDES, config=REF_CONFIG)
    for k in range(kills):
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=env_for(work), start_new_session=True)
        t = rng.uniform(2.0, 14.0)
        moments.append(round(t, 1))
        try:
            proc.wait(timeout=t)
            finished_early += 1       # the DAG was done before this moment
            break
        except subprocess.TimeoutExpired:
            kill_group(proc)          # snakemake and every job it started
        check_no_partial_outputs(out)
    print(f"killed at {moments} s after each start; finished before the kill: {finished_early}")
    p = subprocess.run(cmd, capture_output=True, text=True, env=env_for(work), timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-4000:]
    check_no_partial_outputs(out)
    # no MLflow run of a killed job or invocation stays RUNNING
    import mlflow

    client = mlflow.MlflowClient(f"sqlite:///{work / 'results' / 'mlflow.db'}")
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert not [r.info.run_name for r in runs if r.info.status == "RUNNING"]
    a = output_digest(ref / "results" / "custom-meshes", ref, ref / "meshes")
    b = output_digest(out, work, ref / "meshes")
    assert len(a) > 20 and any(k.startswith("shards/") for k in a) and "train/example/voxnet/best.pt" in a
    assert not diff_digests(a, b), diff_digests(a, b)
    # the uninterrupted reference left no temporary files at all
    assert not no_temp_files(ref / "results")


# Same seed, two uninterrupted runs, identical shard bytes: the MLflow-server test runs the reduced
# DAG a second time and compares every output with the reference run
# (tests/test_mlflow_server.py::test_dag_logs_to_a_server_like_to_the_embedded_store); training
# curves: tests/test_train.py::test_resume_equals_uninterrupted_and_seed_determinism.


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_kill9_training_mid_epoch_resumes_to_the_same_metrics(tmp_path, monkeypatch):
    """kill -9 of `python -m nbv.stages.train` during an epoch (after >= 1 checkpoint), then the same
    command: it resumes from last.pt and ends with the metrics of an uninterrupted run.
    (Library-level clean stop + resume: tests/test_train.py::test_resume_equals_uninterrupted_and_seed_determinism.)"""
    from .test_train import make_dataset

    index = make_dataset(tmp_path / "data", n_obj=3, n=60)
    res = tmp_path / "results"
    env = {**env_for(tmp_path), "NBV_RESULTS": str(res)}

    def cmd(out: Path) -> list[str]:
        return [sys.executable, "-m", "nbv.stages.train", "experiment=quick", "model=nbvnet",
                f"io.index={index}", f"io.out={out}", "train.epochs=4", "train.batch_size=20",
                "train.threads=1", "train.progress=false", "train.log_model=false",
                "train.checkpoint_every=1"]

    a, b = tmp_path / "a", tmp_path / "b"
    r = subprocess.run(cmd(a), cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    killed_in = None
    for _attempt in range(3):
        shutil.rmtree(b, ignore_errors=True)
        proc = subprocess.Popen(cmd(b), cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
        last = b / "last.pt"
        deadline = time.time() + 240
        while not last.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        if proc.poll() is not None:
            continue
        import torch

        time.sleep(0.3)          # into the next epoch
        kill_group(proc)
        epoch_done = int(torch.load(last, map_location="cpu", weights_only=True)["epoch"])
        if epoch_done < 4 and not (b / "metrics.json").exists():
            killed_in = epoch_done + 1
            break
    assert killed_in, "could not kill training mid-run (it finished first three times)"
    r = subprocess.run(cmd(b), cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming" in (r.stdout + r.stderr)
    ha, hb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    for k in ("train_loss", "train_acc", "test_loss", "test_acc", "test_top3"):
        np.testing.assert_allclose(hb["history"][k], ha["history"][k], rtol=1e-6, atol=1e-7,
                                   err_msg=f"{k} (killed in epoch {killed_in})")
    print(f"killed in epoch {killed_in}")
