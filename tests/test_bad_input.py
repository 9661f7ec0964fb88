"""Bad input at the command line: each row of the bad-input table (docs/faults.md) run through the
real app or the DAG. Each must exit non-zero, with a message naming the file or option and the
problem, and leave no output. Library-level twins: tests/test_mesh.py, tests/test_shards.py,
tests/test_train.py. Also the security basics: paths stay inside results/, secrets are redacted."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from .conftest import class_fields
from .dagutil import REPO, SNAKEMAKE, env_for, make_meshes, smk

PY = sys.executable


def app(mod: str, *args: str, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", f"nbv.stages.{mod}", *args], cwd=REPO, capture_output=True, text=True,
                          env=env or {**os.environ, "NBV_TRACKING": "off"}, timeout=timeout)


def refused(p: subprocess.CompletedProcess, *needles: str) -> str:
    """Non-zero exit, one line saying what is wrong, no Python traceback for a user error."""
    msg = p.stdout + p.stderr
    assert p.returncode != 0, msg[-2000:]
    for n in needles:
        assert re.search(n, msg), f"{n!r} not in:\n{msg[-2000:]}"
    return msg


def no_output(path: Path) -> None:
    left = [str(p) for p in path.rglob("*")] if path.exists() else []
    assert not left, f"partial output left: {left}"


# ----------------------------------------------------------------------------- meshes

def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def box(path: Path, size: float) -> Path:
    import open3d as o3d

    assert o3d.io.write_triangle_mesh(str(path), o3d.geometry.TriangleMesh.create_box(size, size, size))
    return path


MESHES = {
    "missing": (lambda d: d / "missing.obj", "missing.*(not found|no mesh|not in)"),
    "empty": (lambda d: write(d / "empty.obj", ""), "empty.obj.*file is empty"),
    "not_a_mesh": (lambda d: write(d / "junk.obj", "this is not a mesh\n"), "junk.obj.*no triangles"),
    "nan_vertex": (lambda d: write(d / "nanvertex.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n"),
                   "nanvertex.obj.*NaN"),
    "zero_area": (lambda d: write(d / "flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n"),
                  "flat.obj.*(degenerate|zero)"),
    "absurd_scale": (lambda d: box(d / "huge.ply", 100.0), "huge.ply.*absurd scale"),
}


@pytest.mark.parametrize("kind", list(MESHES))
def test_bad_mesh_cli(tmp_path, kind):
    make, match = MESHES[kind]
    folder = tmp_path / "meshes"
    folder.mkdir()
    box(folder / "good.ply", 0.1)              # the folder holds a good mesh too
    src = make(folder)
    name = src.stem
    out = tmp_path / "out" / name
    p = app("prepare", "objects=dir", f"objects.dir={folder}", f"object={name}", f"io.out={out}")
    refused(p, match)
    assert "Traceback" not in p.stderr
    no_output(tmp_path / "out")


def test_unknown_object_cli(tmp_path):
    p = app("prepare", "experiment=quick", "object=999_teapot", f"io.out={tmp_path / 'out'}")
    refused(p, "999_teapot.*not a YCB object")
    no_output(tmp_path / "out")


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_unknown_object_in_dag_and_empty_meshes_folder(tmp_path):
    # --config objects=[...] with a name that is no YCB object: its prepare job fails, named
    from nbv.folders import folder_of

    work = tmp_path / "w1"
    folder = folder_of("quick", {"preset": "quick", "meshes": None, "objects": ["999_teapot"]})
    p = subprocess.run([SNAKEMAKE, "-s", str(REPO / "Snakefile"), "--directory", str(work), "--cores", "1",
                        f"results/{folder}/objects/999_teapot/info.json", "--config", "objects=[999_teapot]"],
                       capture_output=True, text=True, env=env_for(work, NBV_TRACKING="off"), timeout=300)
    msg = refused(p)
    log = (work / "results" / folder / "logs" / "prepare" / "999_teapot.log").read_text()
    assert "999_teapot" in log and "not a YCB object" in log, msg[-2000:] + log
    no_output(work / "results" / folder / "objects")
    # a meshes folder without meshes: refused while the DAG is built, naming the folder
    empty = tmp_path / "nomeshes"
    empty.mkdir()
    (empty / "README.txt").write_text("no meshes here")
    work = tmp_path / "w2"
    p = smk(work, "-n", meshes=empty, check=False)
    refused(p, "nomeshes.*no mesh files")
    no_output(work / "results")


# ----------------------------------------------------------------------------- shards

def _shards(folder: Path, labels=None):
    from nbv.shards import PER_EXAMPLE, quantise, write_shard

    rng = np.random.default_rng(0)
    paths = []
    for name in ("a", "b"):
        n = 5
        fields = {k: rng.integers(0, 14, n) if k == "labels" else rng.random(n) for k in PER_EXAMPLE}
        fields.update(class_fields(fields["labels"]))
        write_shard(folder / f"{name}.npz", quantise(rng.random((n, 32, 32, 32))), fields,
                    np.full((n, 10), -1), {"object": name})
        paths.append(folder / f"{name}.npz")
    return paths


def _truncate(p: Path):
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _flip(p: Path):
    b = bytearray(p.read_bytes())
    b[-200] ^= 0xFF
    p.write_bytes(bytes(b))


def _grid16(p: Path):
    from nbv.shards import PER_EXAMPLE, write_shard

    write_shard(p, np.zeros((3, 16, 16, 16), np.uint8),
                {**{k: np.zeros(3, d) for k, d in PER_EXAMPLE.items()}, **class_fields(np.zeros(3))},
                np.full((3, 10), -1), {"object": p.stem})


def _labels(p: Path):
    from nbv.io import save_npz
    from nbv.shards import read_json, sidecar_path

    with np.load(p, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["labels"][0] = 14
    side = read_json(sidecar_path(p))
    side["sha256"] = save_npz(p, **arrays)        # consistent checksum: only the labels are wrong
    sidecar_path(p).write_text(json.dumps(side))


SHARDS = {"truncated": (_truncate, "b.npz.*(checksum mismatch|truncated)"),
          "wrong_checksum": (_flip, "b.npz.*checksum"),
          "wrong_grid_size": (_grid16, r"b.npz.*expected \(32, 32, 32\)"),
          "labels_out_of_range": (_labels, "b.npz.*labels span .*outside")}


@pytest.mark.parametrize("kind", list(SHARDS))
def test_bad_shard_cli(tmp_path, kind):
    spoil, match = SHARDS[kind]
    paths = _shards(tmp_path)
    spoil(paths[1])
    out = tmp_path / "dataset"
    p = app("summarize", "experiment=quick", "io.shards=[" + ",".join(map(str, paths)) + "]",
            f"io.out={out}")
    refused(p, match)
    no_output(out)


# ----------------------------------------------------------------------------- configs, models

@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_unknown_model_unknown_key_bad_value(tmp_path):
    out = tmp_path / "t"
    refused(app("train", "model=resnet", f"io.out={out}"), "resnet")           # Hydra names the option
    refused(app("prepare", "sensor.widht=100", "object=x", f"io.out={out}"), "sensor.widht")
    refused(app("train", "experiment=quick", "train.precision=fp8", f"io.index={tmp_path / 'i.json'}",
                f"io.out={out}"), "(train.precision|i.json)")
    refused(app("train", "experiment=quick", "train.epochs=many", f"io.out={out}"), "(train.epochs|many)")
    no_output(out)


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_corrupt_and_foreign_checkpoints_are_refused(tmp_path):
    """last.pt (training resume) and best.pt (evaluation) are read with weights_only=True: a corrupt
    file or one holding arbitrary pickled objects is refused with a message naming it."""
    import torch

    from .test_train import make_dataset

    index = make_dataset(tmp_path / "data", n_obj=2, n=10)
    out = tmp_path / "train"
    out.mkdir()
    base = ["experiment=quick", "model=fc", f"io.index={index}", f"io.out={out}", "train.epochs=1",
            "train.progress=false", "train.log_model=false", "tracking=false"]
    (out / "last.pt").write_bytes(b"PK\x03\x04 this is not a checkpoint")
    p = app("train", *base)
    refused(p, "last.pt.*cannot be loaded")
    assert not (out / "metrics.json").exists() and not (out / "best.pt").exists()

    class Evil:                                     # a foreign pickle: weights_only must refuse it
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "PWNED"),))

    torch.save({"model": Evil()}, out / "last.pt")
    p = app("train", *base)
    refused(p, "last.pt.*cannot be loaded")
    assert not (tmp_path / "PWNED").exists()
    assert not (out / "metrics.json").exists()

    from nbv.io import NBVError
    from nbv.planning import load_network as network_planner

    torch.save({"model": Evil()}, tmp_path / "best.pt")
    with pytest.raises(NBVError, match="best.pt.*cannot be loaded"):
        network_planner(tmp_path / "best.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")   # a plain foreign state dict
    with pytest.raises(NBVError, match="other.pt"):
        network_planner(tmp_path / "other.pt")
    assert not (tmp_path / "PWNED").exists()


# ----------------------------------------------------------------------------- tracking

def test_unreachable_tracking_uri_fails_before_any_work(tmp_path):
    bad = "http://127.0.0.1:9"         # discard port: nothing listens
    env = {**os.environ, "NBV_TRACKING": "on", "MLFLOW_TRACKING_URI": bad, "NBV_RESULTS": str(tmp_path / "r")}
    t0 = time.perf_counter()
    p = app("prepare", "experiment=quick", "object=006_mustard_bottle", f"io.out={tmp_path / 'o'}", env=env)
    refused(p, "MLFLOW_TRACKING_URI=http://127.0.0.1:9.*unreachable")
    assert time.perf_counter() - t0 < 60
    no_output(tmp_path / "o")
    # the workflow: onstart checks it before the first job
    work = tmp_path / "w"
    make_meshes(work / "meshes", 1)
    p = smk(work, check=False, env={**env_for(work), "MLFLOW_TRACKING_URI": bad})
    refused(p, "unreachable")
    assert not (work / "results" / "custom-meshes").exists()


# ----------------------------------------------------------------------------- security basics

def test_paths_cannot_escape_results(tmp_path):
    from nbv.geometry.mesh import NAME_PATTERN
    from nbv.io import NBVError
    from nbv.folders import PRESET_RE, custom_name, folder_of
    from nbv.workflow import object_sets

    obj_re = NAME_PATTERN      # the object wildcard constraint (common.smk)
    common = (REPO / "workflow" / "rules" / "common.smk").read_text()
    assert "object=NAME_PATTERN," in common and "preset=folders.PRESET_RE" in common
    for bad in ("../x", "a/b", "..", "/etc/passwd", ".hidden", "a/../../b", "-rf", "a b", "a;b",
                "$(id)", "a\n", "a\u202eb", "a\u00a0b", "a\udce9", "\u0301a", "a" * 101):
        assert not re.fullmatch(obj_re, bad), bad
    for good in ("025_mug", "tasse_à_café", "杯子", "cafe\u0301", "हिन्दी", "a.pose1"):
        assert re.fullmatch(obj_re, good), good
    for bad in ("../quick", "custom-a/../../x", "quick/.."):
        assert not re.fullmatch(PRESET_RE, bad)
    assert re.fullmatch(PRESET_RE, custom_name("/tmp/my meshes/evil;rm -rf"))
    assert "/" not in custom_name("/tmp/a/..") and ";" not in custom_name("/x/evil;rm")
    config = {"objects": ["../../etc/passwd"], "hydra": []}   # (objects= has a folder of its own)
    with pytest.raises(NBVError, match="not a valid object name"):
        object_sets(folder_of("quick", config), config)
    # a target outside results/ or through .. matches no rule
    p = subprocess.run([SNAKEMAKE, "-s", str(REPO / "Snakefile"), "--directory", str(tmp_path), "-n",
                        "results/quick/objects/../../../outside/info.json"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode != 0 and "MissingRuleException" in p.stdout + p.stderr
    assert not (tmp_path.parent / "outside").exists()


def test_secrets_are_redacted():
    from nbv.mlflow_store import redact_uri, safe_params

    p = safe_params({"db": {"password": "hunter2", "uri": "http://bob:hunter2@127.0.0.1:5000/x"},
                     "api_key": "k-123", "token": "t", "sensor": {"width": 160}})
    assert "hunter2" not in json.dumps(p) and "k-123" not in json.dumps(p)
    assert p["db.uri"] == "http://127.0.0.1:5000/x" and p["sensor.width"] == "160"
    assert redact_uri("https://u:p@host:1/a") == "https://host:1/a"
