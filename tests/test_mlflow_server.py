"""MLflow beyond the embedded store: a real ``mlflow server`` on 127.0.0.1 receives the same runs
(parent/child grouping, params, artifacts) as the embedded SQLite store of the reference run; and
8 concurrent jobs on one SQLite store (``snakemake --cores 8``, and a Hydra multirun of 8 jobs
launched at once) log with no ``database is locked`` failure."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from .dagutil import (BIN, REF_CONFIG, REF_OVERRIDES, REF_TARGETS, REPO, SMALL, diff_digests, env_for,
                      kill_group, make_meshes, output_digest, reference_run, smk, wait_healthy)

SECRET = "s3cret-Pw-417"          # the server password, in MLFLOW_TRACKING_URI
PARAM_SECRET = "hunter2-Xq9"       # a secret-looking config value (db.password=...)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, as in /proc/net/tcp*) of sockets listening on ``port``."""
    out = set()
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(f).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, _remote, state = line.split()[1:4]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                out.add(addr)
    return out


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("mlflow-server")
    port = free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    cmd = [str(BIN / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{d / 'server.db'}",
           "--artifacts-destination", str(d / "artifacts"), "--host", "127.0.0.1", "--port", str(port),
           "--workers", "1"]
    log = open(d / "server.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        url = f"http://127.0.0.1:{port}"
        wait_healthy(url, proc, d / "server.log")
        yield url, port, d
    finally:
        kill_group(proc)              # the server and its workers, by process group
        log.close()


def runs_of(uri: str, experiment: str):
    import mlflow

    mlflow.set_tracking_uri(uri)
    return mlflow.search_runs(experiment_names=[experiment])


@pytest.mark.slow   # a whole DAG (2-4 min on 2 cores)
def test_dag_logs_to_a_server_like_to_the_embedded_store(server, tmp_path_factory, tmp_path):
    url, port, sdir = server
    # bound to the loopback interface only
    assert listening_addresses(port) and listening_addresses(port) <= {"0100007F", "0000000000000000FFFF00000100007F"}
    ref = reference_run(tmp_path_factory)
    work = tmp_path / "srv"
    work.mkdir()
    # credentials in the URI: sent to the server, never logged
    uri = f"http://nbv:{SECRET}@127.0.0.1:{port}"
    p = smk(work, *REF_TARGETS, meshes=ref / "meshes", overrides=REF_OVERRIDES + ["+db.password=" + PARAM_SECRET],
            config=REF_CONFIG, env=env_for(work, MLFLOW_TRACKING_URI=uri))
    assert not (work / "results" / "mlflow.db").exists()          # nothing went to SQLite
    # (Snakemake echoes its own command line, PARAM_SECRET included: secrets belong in the
    # environment, not on command lines; the URI's password is never printed)
    assert SECRET not in p.stdout + p.stderr
    for f in (work / "results").rglob("*"):
        if f.is_file() and f.suffix in (".log", ".json", ".md", ".txt", ".csv"):
            text = f.read_text(errors="replace")
            assert SECRET not in text and PARAM_SECRET not in text, f

    # the same seed: the outputs are those of the reference run (shards byte for byte)
    a = output_digest(ref / "results" / "custom-meshes", ref, ref / "meshes")
    b = output_digest(work / "results" / "custom-meshes", work, ref / "meshes")
    assert not diff_digests(a, b), diff_digests(a, b)

    # the same runs, grouping, params and artifacts as in the embedded store
    exp = "nbv-custom-meshes"
    emb = runs_of(f"sqlite:///{ref / 'results' / 'mlflow.db'}", exp)
    srv = runs_of(f"http://127.0.0.1:{port}", exp)

    def shape(runs, client_uri):
        import mlflow

        client = mlflow.MlflowClient(client_uri)
        parents = runs[runs["tags.nbv.rule"] == "workflow"]
        assert len(parents) == 1 and (parents["status"] == "FINISHED").all()
        kids = runs[runs["tags.nbv.rule"] != "workflow"]
        assert (kids["tags.mlflow.parentRunId"] == parents["run_id"].iloc[0]).all()
        assert (kids["status"] == "FINISHED").all()
        out = {}
        for _, r in kids.iterrows():
            key = (r["tags.nbv.rule"], r.get("tags.nbv.wildcard.object") or r.get("tags.nbv.wildcard.model"))
            arts = sorted(a.path for a in client.list_artifacts(r["run_id"]))
            params = sorted(c[7:] for c in runs.columns if c.startswith("params.") and r[c] is not None
                            and str(r[c]) != "nan")
            out[key] = (arts, params)
        return out

    se, ss = shape(emb, f"sqlite:///{ref / 'results' / 'mlflow.db'}"), shape(srv, f"http://127.0.0.1:{port}")
    assert set(se) == set(ss) and len(se) == 10    # screen, 2 x (prepare, render, label), index,
                                                   # summary, train
    for k in se:
        assert se[k][0] == ss[k][0], (k, se[k][0], ss[k][0])                  # artifacts
        assert set(se[k][1]) <= set(ss[k][1]) and set(ss[k][1]) - set(se[k][1]) <= {"db.password"}, k
    # the secret param is redacted; the artifacts are files of the server's artifact store
    kids = srv[srv["tags.nbv.rule"] == "label"]
    assert (kids["params.db.password"] == "***").all()
    assert any(sdir.joinpath("artifacts").rglob("info.json"))
    for col in srv.columns:
        for secret in (SECRET, PARAM_SECRET):
            assert not srv[col].astype(str).str.contains(secret).any(), col


def _no_lock_errors(*texts: str) -> None:
    for t in texts:
        assert "database is locked" not in t.lower() and "duplicate column" not in t.lower(), t[-3000:]


def _sweep_cmd(module: str, sweep: Path, *overrides: str) -> list[str]:
    """A Hydra multirun through hydra-submitit-launcher's local launcher: one process per job,
    all started at once. (`python -m nbv.X` defines main in __main__, which submitit's cloudpickle
    cannot send: import it instead; --config-path then names the config folder.)"""
    return [sys.executable, "-c", f"from nbv.stages.{module} import main; main()", "--config-path",
            str(REPO / "conf"), "-m", "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10",
            "hydra.launcher.cpus_per_task=1", f"hydra.job.name={module}", f"hydra.sweep.dir={sweep}",
            *overrides]


@pytest.mark.slow
def test_16_concurrent_jobs_on_one_sqlite_store(tmp_path):
    """8 jobs of `snakemake --cores 8` and, at the same moment, an 8-job Hydra multirun whose jobs
    run in processes of their own, all on one fresh SQLite store: no `database is locked`, no
    schema-migration race, every run FINISHED, one parent per invocation."""
    work = tmp_path / "c8"
    make_meshes(work / "meshes", 8)
    names = sorted(p.stem for p in (work / "meshes").iterdir())
    targets = [f"results/custom-meshes/objects/{n}/info.json" for n in names]
    env = env_for(work)
    sweep = tmp_path / "multirun"
    cmd = _sweep_cmd("prepare", sweep, "experiment=quick", "objects=dir", f"objects.dir={work / 'meshes'}",
                     "preset=custom-meshes", "object=" + ",".join(names),
                     f"io.out={tmp_path / 'sweep-out'}/${{object}}")
    hydra = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env=env, start_new_session=True)
    try:
        p = smk(work, *targets, cores=8, overrides=SMALL)
        hydra_out, _ = hydra.communicate(timeout=600)
    finally:
        if hydra.poll() is None:
            kill_group(hydra)
    assert hydra.returncode == 0, hydra_out[-4000:]
    logs = [f.read_text(errors="replace") for f in (work / "results").rglob("*.log")]
    logs += [f.read_text(errors="replace") for f in (sweep / ".submitit").rglob("*_log.*")]
    _no_lock_errors(p.stdout + p.stderr, hydra_out, *logs)
    runs = runs_of(f"sqlite:///{work / 'results' / 'mlflow.db'}", "nbv-custom-meshes")
    kids = runs[runs["tags.nbv.rule"] == "prepare"]
    assert len(kids) == 16 and (kids["status"] == "FINISHED").all()
    parents = runs[runs["tags.nbv.rule"] == "workflow"]
    assert len(parents) == 2                                   # the DAG's and the sweep's
    assert kids["tags.mlflow.parentRunId"].nunique() == 2
    assert set(kids["tags.mlflow.parentRunId"]) == set(parents["run_id"])
    assert sorted(n for n in os.listdir(tmp_path / "sweep-out")) == names


@pytest.mark.slow
def test_8_concurrent_training_jobs_of_a_multirun_on_sqlite(tmp_path):
    """Slow variant: a sweep of 8 training jobs (fc, voxnet x 4 seeds) started at once."""
    from .test_train import make_dataset

    index = make_dataset(tmp_path / "data", n_obj=2, n=10)
    res = tmp_path / "results"
    sweep = tmp_path / "multirun"
    cmd = _sweep_cmd("train", sweep, "experiment=quick", "model=fc,voxnet", "seed=0,1,2,3",
                     f"io.index={index}", "train.epochs=1", "train.batch_size=20", "train.threads=1",
                     "train.progress=false", "train.log_model=false")
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900,
                       env={**env_for(tmp_path), "NBV_RESULTS": str(res)})
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-5000:]
    logs = [f.read_text(errors="replace") for f in (sweep / ".submitit").rglob("*_log.*")]
    _no_lock_errors(p.stdout + p.stderr, *logs)
    ms = [json.loads((sweep / str(j) / "metrics.json").read_text()) for j in range(8)]
    runs = runs_of(f"sqlite:///{res / 'mlflow.db'}", "nbv-quick")
    kids = runs[runs["run_id"].isin([m["mlflow_run_id"] for m in ms])]
    assert len(kids) == 8 and (kids["status"] == "FINISHED").all()
    assert kids["tags.mlflow.parentRunId"].nunique() == 1
