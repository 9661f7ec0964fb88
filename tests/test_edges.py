"""Trust at the edges (docs/faults.md, "Edge cases"): meshes in other units or enclosing the
cameras, far coordinates, configs refused while the DAG is built (before Snakemake deletes
anything), two mesh folders of one name, empty values, zero examples, odd folders."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from nbv.geometry.mesh import list_mesh_dir, load_mesh
from nbv.io import NBVError

from .dagutil import REPO, SMALL, SNAKEMAKE, env_for, hydra_list, make_meshes
from .test_bad_input import app, box, no_output, refused

SNAKEFILE = str(REPO / "Snakefile")


def sphere(path: Path, radius: float, offset=(0.0, 0.0, 0.0)) -> Path:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=20)
    m.translate(offset)
    assert o3d.io.write_triangle_mesh(str(path), m)
    return path


def teapot_like(path: Path, shift=(0.0, 0.0, 0.0)) -> Path:
    """A text OBJ of an asymmetric 0.235 x 0.145 x 0.112 m shape (a box and a sphere), written
    with 17 significant digits, optionally translated far from the origin."""
    import open3d as o3d

    a = o3d.geometry.TriangleMesh.create_box(0.16, 0.145, 0.112).subdivide_midpoint(2)
    b = o3d.geometry.TriangleMesh.create_sphere(0.04, resolution=16)
    b.translate((0.195, 0.0725, 0.056))
    m = a + b
    v = np.asarray(m.vertices) + np.asarray(shift, dtype=np.float64)
    t = np.asarray(m.triangles) + 1
    with open(path, "w") as f:
        f.writelines(f"v {x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in v)
        f.writelines(f"f {i} {j} {k}\n" for i, j, k in t)
    return path


def prepare(folder: Path, name: str, out: Path, *extra: str):
    return app("prepare", "objects=dir", f"objects.dir={folder}", f"object={name}",
               f"io.out={out}", *extra)


# ---------------------------------------------------------------- silently wrong data: meshes

def test_an_object_that_encloses_the_cameras_is_refused(tmp_path):
    """Case 1: a ball of radius 0.45 m around cameras at 0.4 m; a 1.2 m object likewise."""
    d = tmp_path / "m"
    d.mkdir()
    sphere(d / "ball.ply", 0.45)
    box(d / "bigbox.ply", 1.2)
    for name in ("ball", "bigbox"):
        p = prepare(d, name, tmp_path / "out" / name)
        refused(p, f"{name}.ply.*reaches .* m from its centre.*viewsphere.radius")
        assert "Traceback" not in p.stderr
    no_output(tmp_path / "out")


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_meshes_in_other_units_get_a_hint_and_objects_scale(tmp_path):
    """Case 2: a unit-box mesh and a millimetre mesh are refused with the unit their extent
    suggests; objects.scale=auto / a factor prepares them, recorded in info.json."""
    d = tmp_path / "m"
    d.mkdir()
    box(d / "unit.ply", 1.0)
    box(d / "mm.ply", 150.0)
    refused(prepare(d, "unit", tmp_path / "o1"), r"unit box or sphere \(objects.scale=auto\)")
    refused(prepare(d, "mm", tmp_path / "o2"), r"millimetres \(objects.scale=0.001\)")
    no_output(tmp_path / "o1")
    no_output(tmp_path / "o2")
    p = prepare(d, "unit", tmp_path / "o3", "objects.scale=auto")
    assert p.returncode == 0, p.stderr[-2000:]
    info = json.loads((tmp_path / "o3" / "info.json").read_text())
    assert max(info["extent_m"]) == pytest.approx(0.166, abs=1e-6)
    assert info["scale"] == pytest.approx(0.166) and info["scale_option"] == "auto"
    p = prepare(d, "mm", tmp_path / "o4", "objects.scale=0.001")
    assert p.returncode == 0, p.stderr[-2000:]
    info = json.loads((tmp_path / "o4" / "info.json").read_text())
    assert info["extent_m"] == pytest.approx([0.15, 0.15, 0.15], abs=1e-9)
    refused(prepare(d, "mm", tmp_path / "o5", "objects.scale=-2"), "objects.scale=-2")


def test_far_coordinates_keep_their_shape_or_are_refused(tmp_path):
    """Case 3: a double-precision text OBJ translated by (1e6, 2e6, 300) m comes back with the
    untranslated shape (float64, recentred first); a float32 STL of it is refused."""
    near = load_mesh(teapot_like(tmp_path / "near.obj"))
    far = load_mesh(teapot_like(tmp_path / "far.obj", (1e6, 2e6, 300.0)))
    assert far.extent == pytest.approx([0.235, 0.145, 0.112], abs=1e-6)
    # through the app: the prepared object has the shape and the face count of the original
    p = prepare(tmp_path, "far", tmp_path / "out" / "far")
    assert p.returncode == 0, p.stderr[-2000:]
    info = json.loads((tmp_path / "out" / "far" / "info.json").read_text())
    assert info["extent_m"] == pytest.approx([0.235, 0.145, 0.112], abs=1e-6)
    assert info["triangles"] == len(near.triangles)
    assert len(far.triangles) == len(near.triangles)
    key = lambda v: v[np.lexsort(np.round(v, 7).T)]      # the same points, in any order
    assert np.abs(key(far.vertices) - key(near.vertices)).max() < 1e-6
    assert far.area() == pytest.approx(near.area(), rel=1e-6)
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(tmp_path / "far.obj"))
    m.compute_triangle_normals()
    o3d.io.write_triangle_mesh(str(tmp_path / "far.stl"), m)
    with pytest.raises(NBVError, match=r"far.stl: coordinates up to .* float32 .* Recentre"):
        load_mesh(tmp_path / "far.stl")
    (tmp_path / "far.obj").unlink()
    refused(prepare(tmp_path, "far", tmp_path / "out2" / "far"), "far.stl: coordinates up to")
    no_output(tmp_path / "out2")


# ---------------------------------------------------------------- configs refused up front

def dry(work: Path, *config: str, check=False) -> subprocess.CompletedProcess:
    return subprocess.run([SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work), "--cores", "1",
                           "--config", *config], capture_output=True, text=True,
                          env=env_for(work, NBV_TRACKING="off"), timeout=300)


@pytest.mark.parametrize("config,match", [
    (("objects=[025_mug,025_mug]",), "025_mug listed more than once"),
    (("objects=[006_mustard_bottle,025_mug]",), "006_mustard_bottle is a held-out test object"),
    (("objects=[]",), r"objects=\[\]: empty"),
    (("meshes=",), "meshes=: empty value"),
    ((hydra_list(["sensor.width=-5"]),), r"sensor.width=-5: expected an integer >= 1"),
    ((hydra_list(["grid.resolution=33"]),), "grid.resolution=33: .*only 32"),
    ((hydra_list(["viewsphere.n_classes=7"]),), "viewsphere.n_classes=7: .*only 14"),
    ((hydra_list(["sensor.noise.base=-1"]),), r"sensor.noise.base=-1: expected a number >= 0"),
    ((hydra_list(["oracle.max_iter=0"]),), r"oracle.max_iter=0: expected an integer >= 1"),
    ((hydra_list(["objects.scale=big"]),), r"objects.scale='big'"),
])
def test_bad_configs_are_refused_before_any_job_and_nothing_is_deleted(tmp_path, config, match):
    """Cases 4-7: refused while the DAG is built, so the outputs of an earlier run stay."""
    work = tmp_path / "w"
    old = work / "results" / "quick" / "dataset"
    old.mkdir(parents=True)
    (old / "index.json").write_text("{}")
    (old / "summary.md").write_text("old")
    p = dry(work, *config)
    msg = refused(p, match)
    assert (old / "index.json").read_text() == "{}" and (old / "summary.md").read_text() == "old"
    assert not (work / "results" / "quick" / "logs").exists()       # no job started


def test_a_stage_refuses_n_classes_other_than_14(tmp_path):
    """Case 4 through the app (a job run by hand): label and render refuse it by name."""
    p = app("views", "experiment=quick", "object=box", f"io.mesh={tmp_path / 'm.ply'}",
            f"io.out={tmp_path / 'r.npz'}", "viewsphere.n_classes=7")
    refused(p, "viewsphere.n_classes=7")
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_two_mesh_folders_of_one_name_do_not_share_results(tmp_path):
    """Case 7: a/hidden3 and b/hidden3 both map to results/custom-hidden3/: the second is refused
    (naming both folders and --config name=), the first's results stay."""
    work = tmp_path / "w"
    a, b = make_meshes(tmp_path / "a" / "hidden3", 1), make_meshes(tmp_path / "b" / "hidden3", 1)
    base = [SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work), "--cores", "1"]
    target = "results/custom-hidden3/objects/box0/info.json"
    env = env_for(work, NBV_TRACKING="off")
    p = subprocess.run(base + [target, "--config", f"meshes={a}"], capture_output=True,
                       text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    before = (work / target).read_bytes()
    p = subprocess.run(base + [target, "--config", f"meshes={b}"], capture_output=True,
                       text=True, env=env, timeout=300)
    refused(p, f"holds the objects of {a}.*not of meshes={b}.*--config name=NAME")
    assert (work / target).read_bytes() == before
    p = subprocess.run(base + ["-n", "--config", f"meshes={b}", "name=hidden3-b"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]


# ---------------------------------------------------------------- clear errors, odd folders

@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_zero_examples_is_a_clear_error(tmp_path):
    """Case 10: min_keypoints=1000 leaves no candidate: the label job writes a shard of 0
    examples that says why (case A8: tests/test_no_examples.py), and with no other object the
    index job fails naming it; no index is written."""
    work = tmp_path / "w"
    make_meshes(work / "meshes", 1)
    p = subprocess.run([SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work), "--cores", "1",
                        "results/z/dataset/index.json", "--config", f"meshes={work / 'meshes'}",
                        "name=z", hydra_list(SMALL + ["oracle.min_keypoints=1000"])],
                       capture_output=True, text=True, env=env_for(work, NBV_TRACKING="off"),
                       timeout=300)
    assert p.returncode != 0
    z = work / "results" / "z"
    side = json.loads((z / "shards" / "box0.json").read_text())
    assert side["n_examples"] == 0 and "min_keypoints=1000" in side["reason"]
    log = (z / "logs" / "dataset_index.log").read_text()
    assert "no dataset: none of the 1 objects yields an example; box0: the oracle labelled no " \
           "example" in log and "min_keypoints=1000" in log, log
    assert "Traceback" not in log
    assert not (z / "dataset" / "index.json").exists()


def test_odd_mesh_folders(tmp_path):
    """Case 13: a dangling link and a file name with shell characters are skipped with a warning
    naming them (the other meshes stay); a nested layout says that subfolders are not searched."""
    d = tmp_path / "m"
    make_meshes(d, 2)
    (d / "gone.ply").symlink_to(tmp_path / "nowhere.ply")
    box(d / "evil;rm -rf.ply", 0.1)
    said = []
    found = list_mesh_dir(d, warn=lambda _name, msg: said.append(msg))
    assert sorted(found) == ["ball1", "box0"]
    assert any("gone.ply" in s and "does not exist" in s for s in said)
    assert any("evil;rm -rf.ply" in s and "skipped" in s for s in said)
    nest = tmp_path / "nested"
    make_meshes(nest / "set1", 1)
    with pytest.raises(NBVError, match="subfolders are not searched.*set1"):
        list_mesh_dir(nest)
    # through the app: the skipped files are named in screen.json, the nested folder refused
    p = app("screen", "experiment=quick", "objects=dir", f"objects.dir={d}",
            f"io.out={tmp_path / 's.json'}")
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["accepted"] == ["ball1", "box0"]
    assert set(s["refused"]) == {"gone.ply", "evil;rm -rf.ply"}
    refused(app("screen", "experiment=quick", "objects=dir", f"objects.dir={nest}",
                f"io.out={tmp_path / 'n.json'}"), "subfolders are not searched.*set1")


# ---------------------------------------------------------------- resume and faults (case 8)

def _procs_with(text: str) -> list[int]:
    """Pids of processes whose command line contains ``text``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text.encode() in (d / "cmdline").read_bytes():
                    out.append(int(d.name))
            except OSError:
                pass
    return out


def _cwd(pid: int) -> Path | None:
    try:
        return Path(os.readlink(f"/proc/{pid}/cwd")).resolve()
    except OSError:
        return None


def _start_training_dag(work: Path, epochs: int, n_meshes: int = 2):
    from .dagutil import start_training_dag

    return start_training_dag(work, epochs, n_meshes)


@pytest.mark.slow
def test_kill9_then_the_same_command_resumes_and_marks_killed_runs(tmp_path):
    """kill -9 of the whole process group during training; the same command (no --unlock, no
    --rerun-incomplete on the command line) finishes, and no MLflow run stays RUNNING."""
    import mlflow

    from .dagutil import kill_group

    work = tmp_path / "k"
    proc, cmd = _start_training_dag(work, 60)
    kill_group(proc)
    p = subprocess.run(cmd, capture_output=True, text=True, env=env_for(work), timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    m = json.loads((work / "results" / "custom-meshes" / "train" / "example" / "voxnet" /
                    "metrics.json").read_text())
    assert m["epochs_run"] == 60
    runs = mlflow.MlflowClient(f"sqlite:///{work / 'results' / 'mlflow.db'}").search_runs(
        [e.experiment_id for e in mlflow.MlflowClient(
            f"sqlite:///{work / 'results' / 'mlflow.db'}").search_experiments()])
    status = [r.info.status for r in runs]
    assert "RUNNING" not in status and "KILLED" in status, status


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_a_job_stops_when_its_driver_is_gone_and_a_busy_folder_is_refused(tmp_path):
    """The mechanism of case 8 on its own (fast): a training job started with the NBV_DRIVER_*
    of a stand-in driver process stops within seconds of that process's kill -9; while it runs,
    a second trainer on its folder is refused, naming it."""
    import signal
    import sys
    import time

    from nbv.app import driver_env

    from .test_train import make_dataset

    index = make_dataset(tmp_path / "data", n_obj=2, n=40)
    driver = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        import nbv.app as app_mod

        env = {**os.environ, "NBV_TRACKING": "off", **{
            k: v for k, v in (("NBV_DRIVER_PID", str(driver.pid)),
                              ("NBV_DRIVER_START", app_mod.process_start(driver.pid) or ""),
                              ("NBV_DRIVER_HOST", driver_env()["NBV_DRIVER_HOST"]))}}
        env.pop("SLURM_JOB_ID", None)
        out = tmp_path / "out"
        cmd = [sys.executable, "-m", "nbv.stages.train", "experiment=quick", "model=voxnet",
               f"io.index={index}", f"io.out={out}", "train.epochs=500", "train.batch_size=8",
               "train.threads=1", "train.progress=false", "train.val_fraction=0"]
        job = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 120
        while not (out / "last.pt").exists() and job.poll() is None and time.time() < deadline:
            time.sleep(0.1)
        assert job.poll() is None, job.stderr.read()[-2000:]
        second = subprocess.run(cmd[:-4] + ["train.epochs=1", "train.progress=false"], cwd=REPO,
                                env={**env, "NBV_DRIVER_PID": ""}, capture_output=True,
                                text=True, timeout=300)
        refused(second, rf"out: pid {job.pid} is training into this folder")
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait()
        t0 = time.time()
        try:
            job.wait(timeout=20)
        except subprocess.TimeoutExpired:
            job.kill()
            raise AssertionError("the job outlived its driver by 20 s")
        assert job.returncode == 70 and time.time() - t0 < 10
        assert "is gone: stopping" in job.stderr.read()
    finally:
        if driver.poll() is None:
            driver.kill()


@pytest.mark.slow
def test_a_job_dies_with_its_snakemake_and_two_trainers_never_share_a_folder(tmp_path):
    """kill -9 of the Snakemake process alone: its training job stops within seconds instead of
    writing on as an orphan. A second trainer on a folder in use is refused, naming the first."""

    work = tmp_path / "o"
    proc, _ = _start_training_dag(work, 400, n_meshes=1)
    try:
        _orphan_checks(work, proc, tmp_path)
    finally:
        from .dagutil import kill_group

        kill_group(proc)
        for p in _procs_with("nbv.stages.train"):
            if _cwd(p) == work.resolve():
                os.kill(p, 9)


def _orphan_checks(work, proc, tmp_path):
    import signal
    import sys
    import time

    out = work / "results" / "custom-meshes" / "train" / "example" / "voxnet"
    from .test_train import make_dataset

    index = make_dataset(tmp_path / "data", n_obj=2, n=10)
    second = subprocess.run([sys.executable, "-m", "nbv.stages.train", "experiment=quick",
                             "model=voxnet", f"io.index={index}", f"io.out={out}",
                             "train.epochs=1", "train.progress=false", "tracking=false"],
                            cwd=REPO, capture_output=True, text=True, timeout=300)
    refused(second, r"voxnet: pid \d+ is training into this folder")
    trainers = [p for p in _procs_with("nbv.stages.train") if _cwd(p) == work.resolve()]
    assert trainers
    os.kill(proc.pid, signal.SIGKILL)                 # Snakemake alone, not its group
    proc.wait()
    deadline = time.time() + 20
    while time.time() < deadline and any(Path(f"/proc/{p}").exists() for p in trainers):
        time.sleep(0.2)
    left = [p for p in trainers if Path(f"/proc/{p}").exists()
            and b"zombie" not in Path(f"/proc/{p}/status").read_bytes().lower()]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, "the training job outlived its Snakemake process"


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_a_corrupt_mlflow_store_is_named_and_tracking_off_gets_past_it(tmp_path):
    """Case 11: a truncated mlflow.db: one line naming the file and what to do; with
    NBV_TRACKING=off the workflow runs without touching it."""
    work = tmp_path / "c"
    make_meshes(work / "meshes", 1)
    db = work / "results" / "mlflow.db"
    db.parent.mkdir(parents=True)
    db.write_bytes(b"SQLite format 3\0" + b"\x07" * 3000)
    base = [SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work), "--cores", "1",
            "results/c/objects/box0/info.json", "--config", f"meshes={work / 'meshes'}", "name=c"]
    p = subprocess.run(base, capture_output=True, text=True, env=env_for(work), timeout=300)
    refused(p, f"MLflow store {db} cannot be read.*NBV_TRACKING=off")
    p = subprocess.run(base, capture_output=True, text=True,
                       env=env_for(work, NBV_TRACKING="off"), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (work / "results" / "c" / "objects" / "box0" / "info.json").is_file()


# ---------------------------------------------------------------- a folder with one bad mesh

def test_screening_accepts_the_good_meshes_and_with_scale_auto_all(tmp_path):
    """Case 9 at the stage: three good meshes and one normalised to a unit box; the screening
    accepts the three and names the fourth with the fix; with objects.scale=auto all four."""
    import open3d as o3d

    d = make_meshes(tmp_path / "m", 3)
    assert o3d.io.write_triangle_mesh(str(d / "unit.ply"),
                                      o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0))
    for extra, accepted in (([], ["ball1", "box0", "box2"]),
                            (["objects.scale=auto"], ["ball1", "box0", "box2", "unit"])):
        out = tmp_path / f"screen{len(extra)}.json"
        p = app("screen", "experiment=quick", "objects=dir", f"objects.dir={d}", f"io.out={out}",
                *extra)
        assert p.returncode == 0, p.stderr[-2000:]
        s = json.loads(out.read_text())
        assert s["accepted"] == accepted
        if not extra:
            assert list(s["refused"]) == ["unit"] and "objects.scale=auto" in s["refused"]["unit"]
            assert "refused unit" in p.stdout
    # no usable mesh at all: an error naming each mesh, nothing written
    bad = tmp_path / "bad"
    bad.mkdir()
    box(bad / "huge.ply", 1.0)
    p = app("screen", "experiment=quick", "objects=dir", f"objects.dir={bad}",
            f"io.out={tmp_path / 'none.json'}")
    refused(p, "no mesh can be an object; huge:")
    assert not (tmp_path / "none.json").exists()


def test_a_damaged_shard_and_a_damaged_sidecar_are_told_apart_and_set_aside(tmp_path, capsys):
    """Case 12 at the functions the workflow calls while the DAG is built (the DAG-level route:
    tests/test_workflow.py): a flipped byte of a shard, a truncated sidecar and a missing sidecar
    are each named for what they are; finding them reads only; setting them aside moves the pair
    under damaged/<time>-<what>/ with its bytes, and an intact shard is left alone."""
    from nbv.damage import DamageLedger, set_aside, shard_damage

    from .test_train import make_dataset

    shards = tmp_path / "results" / "x" / "shards"
    make_dataset(shards, n_obj=4, n=5)
    a, b, c, d = (shards / f"obj{i}.npz" for i in range(4))
    assert [shard_damage(p) for p in (a, b, c, d)] == [None] * 4
    assert shard_damage(shards / "nope.npz") is None
    raw = bytearray(a.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    a.write_bytes(bytes(raw))
    side_b = b.with_suffix(".json")
    side_b.write_text(side_b.read_text()[:20])
    c.with_suffix(".json").unlink()
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in shards.iterdir()}
    ledger = DamageLedger()
    found = {p.name: ledger.check(p) for p in (a, b, c, d)}
    assert found["obj3.npz"] is None
    assert found["obj0.npz"].kind == "shard-checksum-mismatch"
    assert found["obj1.npz"].kind == "sidecar-unreadable"
    assert "obj1.json is unreadable" in found["obj1.npz"].detail
    assert "passes its own zip CRCs" in found["obj1.npz"].detail     # the shard itself is intact
    assert found["obj2.npz"].kind == "sidecar-missing"
    err = capsys.readouterr().err
    assert "obj0.npz does not match the sha256" in err and "a dry run changes nothing" in err
    assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in shards.iterdir()} == before
    ledger.check(a)                                   # reported once
    assert capsys.readouterr().err == ""
    moved = set_aside([found["obj0.npz"], found["obj1.npz"]], stamp="T")
    damaged = tmp_path / "results" / "x" / "damaged"
    assert sorted(p.relative_to(damaged).as_posix() for p in moved) == [
        "T-shard-checksum-mismatch/obj0.json", "T-shard-checksum-mismatch/obj0.npz",
        "T-sidecar-unreadable/obj1.json", "T-sidecar-unreadable/obj1.npz"]
    assert (damaged / "T-shard-checksum-mismatch" / "obj0.npz").read_bytes() == bytes(raw)
    assert not a.exists() and not b.exists() and d.exists() and c.exists()


@pytest.mark.slow
def test_a_refused_mesh_does_not_block_the_others_and_a_damaged_shard_is_rebuilt(tmp_path):
    """Cases 9 and 12: three good meshes and one normalised to a unit box: the dataset holds the
    three and its summary names the refused one; with objects.scale=auto it holds all four. A
    shard with a flipped byte is set aside when the run starts and labelled again (same bytes)."""
    import open3d as o3d

    work = tmp_path / "u"
    meshes = make_meshes(work / "meshes", 3)
    assert o3d.io.write_triangle_mesh(str(meshes / "unit.ply"),
                                      o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0))

    def run(name: str, extra: list[str]) -> Path:
        p = subprocess.run([SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work), "--cores", "2",
                            "--config", f"meshes={meshes}", f"name={name}",
                            hydra_list(SMALL + extra)], capture_output=True, text=True,
                           env=env_for(work, NBV_TRACKING="off"), timeout=600)
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
        return work / "results" / name / "dataset"

    d = run("plain", [])
    idx = json.loads((d / "index.json").read_text())
    assert sorted(s["object"] for s in idx["shards"]) == ["ball1", "box0", "box2"]
    assert "unit" in idx["refused_meshes"] and "objects.scale=auto" in idx["refused_meshes"]["unit"]
    assert "## Refused meshes" in (d / "summary.md").read_text()
    assert not (work / "results" / "plain" / "objects" / "unit").exists()

    shard = work / "results" / "plain" / "shards" / "box0.npz"
    good = shard.read_bytes()
    b = bytearray(good)
    b[len(b) // 2] ^= 0xFF
    shard.write_bytes(bytes(b))
    run("plain", [])
    assert shard.read_bytes() == good

    d = run("auto", ["objects.scale=auto"])
    idx = json.loads((d / "index.json").read_text())
    assert sorted(s["object"] for s in idx["shards"]) == ["ball1", "box0", "box2", "unit"]
    assert idx["refused_meshes"] == {}
    info = json.loads((work / "results" / "auto" / "objects" / "unit" / "info.json").read_text())
    assert max(info["extent_m"]) == pytest.approx(0.166, abs=1e-6)
