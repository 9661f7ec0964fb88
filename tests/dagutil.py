"""Shared helpers of the fault, bad-input, MLflow-server and SLURM tests: tiny meshes, reduced
DAG runs in a temporary --directory (the pattern of tests/test_workflow.py), output comparison."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
SNAKEMAKE = str(BIN / "snakemake")
SNAKEFILE = str(REPO / "Snakefile")
# the results folder of these tests' runs: a user's folder `meshes` with extra Hydra overrides would
# go to results/custom-meshes-<hash>/; smk_cmd names it `custom-meshes` (--config name=...)
FOLDER = "custom-meshes"
# 6 initial views at 160x120 (the same field of view as 640x480 at fx=525)
SMALL = ["viewsphere.n_initial=6", "sensor.width=160", "sensor.height=120", "sensor.fx=131.25",
         "sensor.fy=131.25"]
# one short training epoch (train_model targets of a custom preset)
TINY_TRAIN = ["train.epochs=2", "train.batch_size=8", "train.log_model=false"]


def hydra_list(overrides: list[str]) -> str:
    return "hydra=[" + ",".join(f'"{o}"' for o in overrides) + "]"


def make_meshes(folder: Path, n: int = 2) -> Path:
    """``n`` small, distinct, valid meshes (boxes and spheres of a few centimetres)."""
    import open3d as o3d

    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        if i % 2 == 0:
            m = o3d.geometry.TriangleMesh.create_box(0.12 - 0.01 * i, 0.08, 0.1)
            name = f"box{i}.ply"
        else:
            m = o3d.geometry.TriangleMesh.create_sphere(0.05 + 0.005 * i, resolution=20)
            name = f"ball{i}.obj"
        assert o3d.io.write_triangle_mesh(str(folder / name), m)
    return folder


def env_for(work: Path, **extra: str) -> dict[str, str]:
    env = {**os.environ, "NBV_TRACKING": "on", "NBV_RESULTS": str(work / "results")}
    for k in ("MLFLOW_TRACKING_URI", "NBV_INVOCATION", "NBV_PARENT_RUN_ID", "SLURM_CONF"):
        env.pop(k, None)
    env.update(extra)
    return env


def smk_cmd(work: Path, *args: str, meshes: Path | None = None, overrides: list[str] | None = None,
            cores: int | None = 2, config: tuple[str, ...] = ()) -> list[str]:
    """snakemake ARGS (targets, options) --config meshes=... hydra=[...] name=custom-meshes CONFIG
    (last: --config takes every following word; a name=... in CONFIG replaces the name)."""
    cmd = [SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work)]
    if cores:
        cmd += ["--cores", str(cores)]
    name = [] if any(c.startswith("name=") for c in config) else [f"name={FOLDER}"]
    return cmd + list(args) + ["--config", f"meshes={meshes or work / 'meshes'}",
                               hydra_list(overrides or SMALL), *name, *config]


def smk(work: Path, *args: str, check: bool = True, timeout: float = 600, env=None,
        **kw) -> subprocess.CompletedProcess:
    p = subprocess.run(smk_cmd(work, *args, **kw), capture_output=True, text=True,
                       env=env or env_for(work), timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"snakemake failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-4000:]}")
    return p


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL a process started with ``start_new_session=True`` and everything in its group."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def wait_healthy(url: str, proc: subprocess.Popen, log: Path, limit: float = 120) -> None:
    """Wait until the server at ``url`` answers /health (its process alive; its log on failure)."""
    import time
    import urllib.request

    deadline = time.time() + limit
    while True:
        try:
            with urllib.request.urlopen(url + "/health", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        assert proc.poll() is None, log.read_text()[-3000:]
        assert time.time() < deadline, f"mlflow server did not start in {limit:.0f} s"
        time.sleep(0.5)


# ----------------------------------------------------------------------------- comparison

VOLATILE = {"seconds", "timings", "time", "timestamp", "created", "date", "mlflow_run_id", "run_id",
            "host", "git_commit", "elapsed", "duration", "path", "log", "wall_seconds",
            "epoch_seconds", "job_seconds"}


def strip_volatile(o):
    """JSON with the fields that hold times, hosts, run ids or absolute paths removed."""
    if isinstance(o, dict):
        return {k: strip_volatile(v) for k, v in o.items()
                if not any(t in k.lower() for t in VOLATILE)}
    if isinstance(o, list):
        return [strip_volatile(v) for v in o]
    return o


def output_digest(root: Path, work: Path | None = None, meshes: Path | None = None) -> dict[str, object]:
    """What must be identical between an interrupted+resumed and an uninterrupted run:
    bytes of shards, meshes, W_obj samples, renders and tables; JSON values without times, run ids
    and hosts (the source ``meshes`` folder written as <M>, the work folder ``work`` as <W>);
    checkpoint tensors and values."""
    subs = [(str(m), t) for m, t in ((meshes, "<M>"), (work, "<W>")) if m]

    def norm(text: str) -> str:
        for m, t in subs:
            text = text.replace(m, t)
        return text

    out: dict[str, object] = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = str(p.relative_to(root))
        if rel.startswith(("logs/", "benchmarks/")) or "/." in "/" + rel:
            continue
        if p.suffix in (".npz", ".ply", ".csv"):
            out[rel] = p.read_bytes()
        elif p.suffix == ".json":
            out[rel] = norm(json.dumps(strip_volatile(json.loads(p.read_text())), sort_keys=True))
        elif p.suffix == ".md":
            out[rel] = norm(p.read_text())
        elif p.suffix == ".pt":
            import torch

            ck = torch.load(p, map_location="cpu", weights_only=True)
            vals = {}
            for k, v in _flat(ck).items():
                if any(t in k.lower() for t in VOLATILE):
                    continue
                if k == "config" and isinstance(v, str):
                    v = json.dumps(strip_volatile(json.loads(v)), sort_keys=True)
                vals[k] = v.numpy().tobytes() if hasattr(v, "numpy") else norm(repr(v))
            out[rel] = vals
        elif p.suffix == ".png":
            out[rel] = "png"       # figures: present (matplotlib embeds no time with our savefig)
    return out


def _flat(d, prefix=""):
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
    elif isinstance(d, (list, tuple)):
        for i, v in enumerate(d):
            out.update(_flat(v, f"{prefix}{i}."))
    else:
        out[prefix[:-1]] = d
    return out


def diff_digests(a: dict, b: dict) -> list[str]:
    bad = sorted(set(a) ^ set(b))
    bad += [k for k in sorted(set(a) & set(b)) if a[k] != b[k]]
    return bad


def no_temp_files(root: Path) -> list[str]:
    """Left-over temporary files of atomic writes (``.name.tmp-PID.ext``)."""
    return [str(p) for p in root.rglob(".*tmp-*")]


def npz_complete(p: Path) -> bool:
    try:
        with np.load(p, allow_pickle=False) as z:
            for k in z.files:
                z[k]
        return True
    except Exception:
        return False


# ----------------------------------------------------------------------------- a reference run

_REFERENCE: dict[str, Path] = {}
REF_TARGETS = ("all", f"results/{FOLDER}/train/example/voxnet/metrics.json")
REF_OVERRIDES = SMALL + TINY_TRAIN
REF_CONFIG = ("threads_train=1",)


def reference_run(tmp_path_factory) -> Path:
    """One uninterrupted run of the reduced DAG (2 meshes, 6 views at 160x120, a 2-epoch VoxNet;
    tracking on, embedded SQLite), shared by the tests of one pytest session; returns its work
    folder (meshes in <work>/meshes, outputs in <work>/results/custom-meshes, see FOLDER)."""
    if "work" not in _REFERENCE:
        work = tmp_path_factory.mktemp("reference")
        make_meshes(work / "meshes", 2)
        smk(work, *REF_TARGETS, overrides=REF_OVERRIDES, config=REF_CONFIG)
        _REFERENCE["work"] = work
    return _REFERENCE["work"]


def start_training_dag(work: Path, epochs: int, n_meshes: int = 2, log: Path | None = None):
    """The DAG of ``n_meshes`` small meshes up to a VoxNet trained for ``epochs`` epochs (tracking
    on), started in its own process group (as a terminal's foreground job); returns (process,
    command) once the training job has logged an epoch. ``log``: Snakemake's output there."""
    import time

    make_meshes(work / "meshes", n_meshes)
    target = f"results/{FOLDER}/train/example/voxnet/metrics.json"
    cmd = smk_cmd(work, target, overrides=SMALL + [f"train.epochs={epochs}", "train.batch_size=4",
                                                   "train.log_model=false", "train.val_fraction=0"],
                  config=("threads_train=1",))
    out = open(log, "w") if log else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT if log else subprocess.DEVNULL,
                            env=env_for(work), start_new_session=True)
    train_log = work / "results" / FOLDER / "logs" / "train" / "example" / "voxnet.log"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if train_log.is_file() and "epoch 1:" in train_log.read_text(errors="replace"):
            return proc, cmd
        time.sleep(0.2)
    raise AssertionError(f"training did not start (rc {proc.poll()})"
                         + (":\n" + log.read_text()[-3000:] if log else ""))
