"""End to end: the Snakemake data DAG on a user's folder of two small meshes (plus a bad one); dry
runs of the whole DAG: one training rule over both splits, results folders of overridden runs,
`name=` and `models=` validation, the default workflow profile."""

import hashlib
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

REPO = Path(__file__).resolve().parent.parent
SNAKEMAKE = str(Path(sys.executable).parent / "snakemake")
SNAKEFILE = str(REPO / "Snakefile")
SMALL_LIST = ["viewsphere.n_initial=6", "sensor.width=160", "sensor.height=120", "sensor.fx=131.25",
              "sensor.fy=131.25"]
SMALL = "[" + ",".join(f'"{o}"' for o in SMALL_LIST) + "]"


def digest(overrides: list[str]) -> str:
    """The results folder suffix of extra Hydra overrides: sha256 of the sorted ones, 8 hex."""
    return hashlib.sha256("\n".join(sorted(overrides)).encode()).hexdigest()[:8]


# the user's folder `meshes` with the SMALL overrides: results/custom-meshes-<digest>/
FOLDER = f"custom-meshes-{digest(SMALL_LIST)}"


def smk(work: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "NBV_TRACKING": "on", "NBV_RESULTS": str(work / "results")}
    env.pop("MLFLOW_TRACKING_URI", None)
    p = subprocess.run([SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work), "--cores", "2",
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


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_a_bad_mesh_is_refused_and_the_dag_completes_with_the_others(work):
    out = work / "results" / FOLDER                           # overridden: not custom-meshes/
    smk(work)                                                 # no --keep-going needed
    assert not (work / "results" / "custom-meshes").exists()
    log = (out / "logs" / "screen.log").read_text()
    assert "bad.obj" in log and "NaN" in log
    assert not (out / "objects" / "bad").exists()              # nothing written for it
    for name in ("box", "1e3"):                               # the others ran
        assert (out / "shards" / f"{name}.npz").is_file()
    idx = json.loads((out / "dataset" / "index.json").read_text())
    assert list(idx["refused_meshes"]) == ["bad"] and "NaN" in idx["refused_meshes"]["bad"]
    assert "`bad`" in (out / "dataset" / "summary.md").read_text()
    (work / "meshes" / "bad.obj").unlink()                    # the folder changed: screened again
    smk(work)
    idx = json.loads((out / "dataset" / "index.json").read_text())
    assert idx["refused_meshes"] == {}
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
    runs = mlflow.search_runs(experiment_names=[f"nbv-{FOLDER}"])
    ok = runs[runs["status"] == "FINISHED"]
    last = ok[ok["tags.nbv.rule"] == "dataset_summary"]["tags.nbv.invocation"].iloc[0]
    mine = runs[runs["tags.nbv.invocation"] == last]
    parent = mine[mine["tags.nbv.rule"] == "workflow"]
    assert len(parent) == 1 and parent["status"].iloc[0] == "FINISHED"
    children = mine[mine["tags.nbv.rule"] != "workflow"]
    assert (children["tags.mlflow.parentRunId"] == parent["run_id"].iloc[0]).all()
    # the second invocation re-ran only what the folder's change touched: screen, index, summary
    assert sorted(children["tags.nbv.rule"]) == ["dataset_index", "dataset_summary", "screen"]
    labels = ok[ok["tags.nbv.rule"] == "label"]
    assert sorted(labels["tags.nbv.wildcard.object"]) == ["1e3", "box"]
    assert (labels["metrics.examples"] > 0).all()
    assert labels["params.oracle.gap"].astype(float).eq(0.005).all()
    assert labels["tags.output.shard.sha256"].str.len().eq(64).all()
    assert not (runs["status"] == "FAILED").any()             # a refused mesh fails no job
    screens = ok[ok["tags.nbv.rule"] == "screen"].sort_values("start_time")
    assert list(screens["metrics.refused"]) == [1.0, 0.0]


def snapshot(root: Path) -> dict[str, tuple[bytes, int]]:
    """Every file under ``root``: its bytes and mtime (ns)."""
    return {str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow      # two real data DAG runs (~45 s); the default run keeps
# test_reading_the_snakefile_changes_no_file and the set-aside unit test (test_edges.py)
def test_reading_changes_no_file_and_a_damaged_shard_is_set_aside_by_the_run(work):
    """Cases D2 and D4: a flipped byte of a shard, then a truncated sidecar beside an intact shard:
    `snakemake -n` and --summary leave every file's bytes and mtime as they were,
    name what is damaged (the shard, or the sidecar and not the shard) and plan its label job and
    what reads it; the run moves the pair under damaged/<time>-<what>/ and labels the object again
    (the same bytes)."""
    smk(work)                                                 # up to date (after the test above)
    out = work / "results" / FOLDER
    shard = out / "shards" / "box.npz"
    side = shard.with_suffix(".json")
    good, good_side = shard.read_bytes(), side.read_bytes()
    for damage in ("shard", "sidecar"):
        if damage == "shard":
            raw = bytearray(good)
            raw[len(raw) // 2] ^= 0xFF
            shard.write_bytes(bytes(raw))
        else:
            side.write_bytes(good_side[: len(good_side) // 2])
        before = snapshot(work / "results")
        for extra in (["-n"], ["--summary"]):     # --lint, more modes: test below
            p = subprocess.run(
                [SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work), "--cores", "2", *extra,
                 "--config", f"meshes={work / 'meshes'}", f"hydra={SMALL}"],
                capture_output=True, text=True, timeout=600,
                env={**os.environ, "NBV_TRACKING": "on", "NBV_RESULTS": str(work / "results")})
            assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
            assert snapshot(work / "results") == before, extra
            if extra == ["-n"]:
                if damage == "shard":
                    assert "box.npz does not match the sha256 in its sidecar box.json" in p.stderr
                else:
                    assert "sidecar box.json is unreadable" in p.stderr
                    assert "the shard box.npz passes its own zip CRCs" in p.stderr
                    assert "does not match the sha256" not in p.stderr
                counts = job_counts(p.stdout)
                assert counts["label_oracle"] == "1" and counts["dataset_index"] == "1", p.stdout
                assert "prepare_object" not in counts and "render_views" not in counts
        smk(work)
        kind = "shard-checksum-mismatch" if damage == "shard" else "sidecar-unreadable"
        aside = sorted((out / "damaged").glob(f"*-{kind}"))
        assert len(aside) == 1 and sorted(f.name for f in aside[0].iterdir()) == ["box.json",
                                                                                   "box.npz"]
        assert shard.read_bytes() == good                     # labelled again: the same bytes
        assert json.loads(side.read_text())["sha256"] == json.loads(good_side)["sha256"]
        assert "Nothing to be done" in smk(work, "-n").stdout


def test_reading_the_snakefile_changes_no_file(tmp_path):
    """Parsing the Snakefile and building the DAG without running a job (`snakemake -n`,
    --summary, --lint) in a directory that holds a small results folder of the quick preset: a
    damaged shard, a shard without its sidecar, an object's info.json, the journal record of a
    killed job and a lock left by a killed run all keep their bytes and mtimes, and no file
    appears outside Snakemake's own .snakemake/ (no MLflow store, no other results folder). No
    job runs, so this needs no DAG run first (the custom-folder case after a run:
    test_reading_changes_no_file_and_a_damaged_shard_is_set_aside_by_the_run)."""
    from nbv.workflow import object_sets

    a, b = object_sets("quick", {"preset": "quick"})[0][:2]
    out = tmp_path / "results" / "quick"
    files = {
        out / "shards" / f"{a}.npz": b"not the shard the sidecar names",
        out / "shards" / f"{a}.json": json.dumps({"sha256": "0" * 64}).encode(),
        out / "shards" / f"{b}.npz": b"a shard without its sidecar",
        out / "objects" / a / "info.json": json.dumps({"name": a}).encode(),
        tmp_path / "results" / ".mlflow-journal" / "killed.json": json.dumps(
            {"schema": "nbv-journal/1", "status": "RUNNING", "tags": {"nbv.pid": "1"}}).encode(),
        tmp_path / ".snakemake" / "locks" / "0.input.lock": b"/nowhere/input\n",
    }
    for f, data in files.items():
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(data)
        os.utime(f, ns=(1_600_000_000_000_000_000, 1_600_000_000_000_000_000))
    before = snapshot(tmp_path)
    env = {**os.environ, "NBV_TRACKING": "on", "NBV_RESULTS": str(tmp_path / "results")}
    for k in ("MLFLOW_TRACKING_URI", "NBV_INVOCATION", "NBV_PARENT_RUN_ID"):
        env.pop(k, None)
    for extra in (["-n"], ["--summary"], ["--lint"]):
        p = subprocess.run([SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(tmp_path), "--cores", "2",
                            *extra], capture_output=True, text=True, timeout=600, env=env)
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
        after = snapshot(tmp_path)
        assert {f: after.get(f) for f in before} == before, extra
        new = sorted(set(after) - set(before))
        assert all(f.startswith(".snakemake/") for f in new), (extra, new)
        if extra == ["-n"]:
            assert f"{a}.npz does not match the sha256 in its sidecar {a}.json" in p.stderr
            assert f"{b}.json is missing beside {b}.npz" in p.stderr
            assert "(a dry run changes nothing)" in p.stderr


def dry(cwd: Path, *args: str, snakefile: str | None = SNAKEFILE, directory: Path | None = None,
        ok: bool = True) -> subprocess.CompletedProcess:
    """snakemake -n [-s SNAKEFILE] [--directory DIR] ARGS in ``cwd``, tracking off."""
    cmd = [SNAKEMAKE] + (["-s", snakefile] if snakefile else [])
    cmd += ["--directory", str(directory or cwd), "-n", "-p", *args]
    env = {**os.environ, "NBV_TRACKING": "off", "NBV_RESULTS": str((directory or cwd) / "results")}
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300, env=env)
    if ok:
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    else:
        assert p.returncode != 0, p.stdout[-2000:]
    return p


def job_counts(stdout: str) -> dict[str, str]:
    return dict(re.findall(r"^(\w+)\s+(\d+)\s*$", stdout, flags=re.M))


def test_dry_run_of_reproduce_paper_lists_paper_scale_jobs(tmp_path):
    # no --cores: the default workflow profile next to the Snakefile (profiles/default) is used
    p = dry(tmp_path, "reproduce_paper", "--config", "epochs=10")
    paper = f"paper-{digest(['--config epochs=10'])}"     # epochs= names its own folder
    assert f"profile {REPO / 'profiles' / 'default'}" in p.stderr
    counts = job_counts(p.stdout)
    assert counts["prepare_object"] == "17"       # 14 training + 3 held-out objects
    assert counts["render_views"] == "14" and counts["label_oracle"] == "14"
    # one training rule: 3 networks x 2 splits
    assert counts["train_model"] == "6" and "train_model_object_split" not in p.stdout
    for split in ("example", "object"):
        for m in ("nbvnet", "voxnet", "fc"):
            assert f"results/{paper}/train/{split}/{m}/metrics.json" in p.stdout
            assert f"results/{paper}/logs/train/{split}/{m}.log" in p.stdout
    assert "train.split=object train.log_model=false" in p.stdout
    assert "train.split=example train.threads" in p.stdout
    # evaluation uses the example split's checkpoints
    assert f"++eval.models.voxnet=results/{paper}/train/example/voxnet/best.pt" in p.stdout
    assert "train.epochs=10" in p.stdout
    # epochs= is a training-only override: the data stages are the paper folder's own
    assert "results/paper/shards/077_rubiks_cube.npz" in p.stdout
    assert f"results/{paper}/shards/" not in p.stdout
    assert "results/paper/train/" not in p.stdout and "results/paper/eval/" not in p.stdout
    assert "python -m nbv.stages.train" in p.stdout          # the environment's python


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_bare_snakemake_uses_the_default_profile(tmp_path):
    # `snakemake` in the repository, no -s, no --cores: ./Snakefile and its profile (cores:
    # all, rerun-incomplete). A real (not dry) run gets past the cores check to the DAG.
    env = {**os.environ, "NBV_TRACKING": "off", "NBV_RESULTS": str(tmp_path / "results")}
    cmd = [SNAKEMAKE, "--directory", str(tmp_path), "results/no/such/target.txt"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=env)
    out = p.stdout + p.stderr
    assert "workflow specific profile profiles/default " in out, out[-2000:]
    assert "cores have to be specified" not in out and "MissingRuleException" in out, out[-2000:]
    p = subprocess.run(cmd + ["--workflow-profile", "none"], cwd=REPO, capture_output=True,
                       text=True, timeout=300, env=env)
    assert "cores have to be specified" in p.stdout + p.stderr       # what the profile prevents
    prof = (REPO / "profiles" / "default" / "config.yaml").read_text()
    assert re.search(r"^rerun-incomplete: true", prof, flags=re.M)
    assert re.search(r"^cores: all", prof, flags=re.M)
    p = dry(REPO, snakefile=None, directory=tmp_path)          # the quick preset, no --cores
    assert job_counts(p.stdout)["train_model"] == "1" and "results/quick/REPORT.md" in p.stdout


@pytest.mark.slow      # ~20-30 s of dry runs; the default run keeps test_an_override_never_writes_a_presets_training
def test_hydra_overrides_write_to_their_own_folder(tmp_path):
    ov = ["sensor.noise.base=0.0012", "oracle.gap=0.006"]
    folder = f"quick-{digest(ov)}"
    p = dry(tmp_path, "--config", "hydra=[" + ",".join(ov) + "]")
    assert f"results/{folder}/REPORT.md" in p.stdout and "results/quick/" not in p.stdout
    assert f"experiment=quick preset={folder} sensor.noise.base=0.0012" in p.stdout   # MLflow nbv-<folder>
    # the order of the overrides does not matter
    p2 = dry(tmp_path, "--config", "hydra=[" + ",".join(reversed(ov)) + "]")
    assert f"results/{folder}/REPORT.md" in p2.stdout
    # reproduce_paper with the same overrides: results/paper-<digest>/
    p = dry(tmp_path, "reproduce_paper", "--config", f"hydra=[{ov[0]}]")
    assert f"results/paper-{digest(ov[:1])}/REPORT.md" in p.stdout and "results/paper/" not in p.stdout
    # the preset's own folder cannot be written with overrides
    p = dry(tmp_path, "results/quick/dataset/index.json", "--config", f"hydra=[{ov[0]}]", ok=False)
    assert f"results/quick-{digest(ov[:1])}/" in p.stdout + p.stderr
    # the workflow chooses `preset`
    p = dry(tmp_path, "--config", "hydra=[preset=quick]", ok=False)
    assert "name=NAME" in p.stdout + p.stderr
    # no overrides: the preset's folder
    p = dry(tmp_path)
    assert "results/quick/REPORT.md" in p.stdout and "experiment=quick preset=" not in p.stdout


def test_a_stage_gets_only_the_overrides_of_what_it_reads(tmp_path):
    # a training or evaluation override reruns the training and what follows, never the data
    # stages: their command lines (Snakemake's params) stay those without it
    ov = ["oracle.gap=0.006", "train.epochs=3", "train.lr=0.002", "model=voxnet", "eval.n_episodes=2"]
    folder = f"quick-{digest(ov)}"
    p = dry(tmp_path, "--config", "hydra=[" + ",".join(ov) + "]")
    cmds = {m: [ln for ln in p.stdout.splitlines() if f"python -m nbv.stages.{m} " in ln]
            for m in ("prepare", "views", "label", "index", "summarize", "train", "evaluate",
                      "report")}
    assert all(cmds.values()), {k: len(v) for k, v in cmds.items()}
    # the data stages: the folder of their own overrides (nbv.folders.data_folder)
    data = f"experiment=quick preset=quick-{digest(ov[:1])} oracle.gap=0.006"
    for m in ("prepare", "views", "label", "index", "summarize"):
        for ln in cmds[m]:
            assert data in ln and "train." not in ln.split(data)[1].split(" io.")[0]
            assert "model=voxnet" not in ln and "eval.n_episodes" not in ln
    base = f"experiment=quick preset={folder} oracle.gap=0.006"
    for ln in cmds["train"]:
        assert f"{base} train.epochs=3 train.lr=0.002 model=voxnet" in ln and "eval.n_" not in ln
    for m in ("evaluate", "report"):
        for ln in cmds[m]:
            assert f"{base} train.epochs=3 train.lr=0.002 model=voxnet eval.n_episodes=2" in ln
    # every stage still writes to the folder that names all of them
    assert f"results/{folder}/REPORT.md" in p.stdout


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_name_chooses_the_folder_and_is_validated(tmp_path):
    p = dry(tmp_path, "--config", "name=my_run-2", "hydra=[sensor.noise.base=0.0012]")
    assert "results/my_run-2/REPORT.md" in p.stdout and "preset=my_run-2" in p.stdout
    assert "results/quick" not in p.stdout
    p = dry(tmp_path, "reproduce_paper", "--config", "name=mine", "preset=paper")
    assert "results/mine/REPORT.md" in p.stdout and "experiment=paper preset=mine" in p.stdout
    p = dry(tmp_path, "reproduce_paper", "--config", "name=mine", ok=False)   # mine is quick's
    assert "preset=paper" in p.stdout + p.stderr
    for bad, msg in (("quick", "folder of the preset quick"), ("paper", "folder of the preset paper"),
                     ("a/b", "does not match"), ("x.y", "does not match")):
        p = dry(tmp_path, "--config", f"name={bad}", ok=False)
        assert msg in p.stdout + p.stderr, (bad, p.stderr[-2000:])
    assert not (tmp_path / "results").exists()


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_models_come_from_conf_model(tmp_path):
    from nbv.app import model_names

    assert "nbvnet_stride2" in model_names()
    p = dry(tmp_path, "--config", "models=[nbvnet,nbvnet_stride2]")
    q = f"quick-{digest(['--config models=[nbvnet,nbvnet_stride2]'])}"   # models= names a folder
    assert job_counts(p.stdout)["train_model"] == "2"      # quick: train.dag_splits=[example]
    assert f"results/{q}/train/example/nbvnet_stride2/metrics.json" in p.stdout
    # models= is a training-only override: the data stages are results/quick/'s own
    assert "results/quick/train/" not in p.stdout and f"results/{q}/train/object/" not in p.stdout
    assert f"results/{q}/shards/" not in p.stdout and "results/quick/shards/" in p.stdout
    assert f"++eval.models.nbvnet_stride2=results/{q}/train/example/nbvnet_stride2/best.pt" in p.stdout
    assert f"results/{q}/train/example/voxnet" not in p.stdout
    p = dry(tmp_path, "--config", "models=[nbvnet,nbvnet_stride2]",
            'hydra=["train.dag_splits=[example,object]"]')
    assert job_counts(p.stdout)["train_model"] == "4"
    assert "/train/object/nbvnet_stride2/metrics.json" in p.stdout
    # by default each preset trains its train.dag_models: quick NBV-Net alone, the paper all three
    p = dry(tmp_path)
    assert "results/quick/train/example/nbvnet/best.pt" in p.stdout
    assert "results/quick/train/example/voxnet/" not in p.stdout
    assert "results/quick/train/example/fc/" not in p.stdout
    assert "'eval.planners=[nbvnet,oracle,oracle_free,lookahead_free_sum,random,unknown_voxels,entropy_ig]'" \
        in p.stdout
    p = dry(tmp_path, "--config", "models=[nbvnet,fc]")
    q = f"quick-{digest(['--config models=[nbvnet,fc]'])}"
    assert f"results/{q}/train/example/fc/best.pt" in p.stdout and "/voxnet/" not in p.stdout
    assert "'eval.planners=[nbvnet,fc,oracle," in p.stdout
    p = dry(tmp_path, "--config", 'hydra=["train.dag_splits=[object]"]', ok=False)
    assert "train.dag_splits=['object']" in p.stdout + p.stderr
    # train.dag_seeds: one training per seed, and the evaluation plans with their ensemble
    # (train.dag_* choose jobs, like models=: they name the folder but reach no job's command)
    p = dry(tmp_path, "--config", 'hydra=["train.dag_seeds=[3,0]","train.epochs=3"]')
    assert job_counts(p.stdout)["train_model_seed"] == "2" and "train_model " not in p.stdout
    q = f"quick-{digest(['train.dag_seeds=[3,0]', 'train.epochs=3'])}"
    t = f"results/{q}/train/example/nbvnet"
    for s in (3, 0):
        assert (f"python -m nbv.stages.train experiment=quick preset={q}"
                f" train.epochs=3 model=nbvnet io.index=") in p.stdout
        assert (f"io.out={t}/seed{s} train.split=example train.threads=2 train.progress=false  "
                f"train.seed={s} >") in p.stdout
    assert f"'++eval.models.nbvnet=[{t}/seed3/best.pt,{t}/seed0/best.pt]'" in p.stdout
    assert not [ln for ln in p.stdout.splitlines() if "python -m nbv" in ln and "dag_" in ln]
    for bad in ("[]", "[1,1]", "[-2]"):
        p = dry(tmp_path, "--config", f'hydra=["train.dag_seeds={bad}"]', ok=False)
        assert "train.dag_seeds=" in p.stdout + p.stderr and "distinct" in p.stdout + p.stderr
    # a seed that is no integer: the schema refuses it when the config is composed
    p = dry(tmp_path, "--config", 'hydra=["train.dag_seeds=[a]"]', ok=False)
    assert ("hydra: Error merging override train.dag_seeds=[a]: Value 'a' of type 'str' could not "
            "be converted to Integer") in p.stdout + p.stderr
    p = dry(tmp_path, "--config", "models=[nbvnet,resnet50]", ok=False)
    err = p.stdout + p.stderr
    assert "'resnet50' is not a network of conf/model/" in err and "nbvnet_stride2" in err
    # a network outside conf/model/ matches no rule either
    p = dry(tmp_path, "results/quick/train/example/resnet50/best.pt", ok=False)
    assert "MissingRuleException" in p.stdout + p.stderr


_SLOW = pytest.mark.slow     # the same route as the cases kept in the default run


@pytest.mark.parametrize("config", [
    ("objects=[025_mug]",), pytest.param(("models=[voxnet]",), marks=_SLOW),
    pytest.param(("epochs=2",), marks=_SLOW),
    pytest.param(('hydra=["train.dag_seeds=[1,2]"]',), marks=_SLOW),
    pytest.param(('hydra=["train.dag_models=[fc]"]',), marks=_SLOW),
    pytest.param(('hydra=["train.dag_splits=[example,object]"]',), marks=_SLOW)])
def test_an_override_never_writes_a_presets_training(tmp_path, config):
    """Cases B16, B17: each --config override that changes what a folder holds plans every job in
    results/quick-<8 hex>/ but the data stages of a training-only override (models=, epochs=,
    train.dag_*), which are results/quick/'s own (nbv.folders.data_folder: the same command lines
    as without it); a target in results/quick/ that the command does not write is refused before
    any job, naming the folder the command writes."""
    import yaml

    from nbv.folders import data_folder, folder_of

    key, _, val = config[0].partition("=")          # as Snakemake reads --config KEY=VALUE
    cfg = {"preset": "quick", "meshes": None, key: yaml.safe_load(val)}
    folder = folder_of("quick", cfg)
    assert folder.startswith("quick-") and len(folder) == len("quick-") + 8
    data = data_folder(folder, cfg)
    assert data == (folder if key == "objects" else "quick")
    p = dry(tmp_path, "-p", "--config", *config)
    jobs = _planned(p.stdout)
    assert jobs and all(o.startswith(f"results/{data if r in DATA_RULES else folder}/")
                        for r, os_ in jobs.items() for o in os_), {r: o[:2] for r, o in jobs.items()}
    assert ("results/quick/" in p.stdout) == (data == "quick")
    if data == "quick":
        assert not [ln for ln in p.stdout.splitlines() if "python -m nbv" in ln and "preset=" in ln
                    and any(f" nbv.stages.{m} " in ln for m in ("prepare", "views", "label"))]
        dry(tmp_path, "results/quick/dataset/index.json", "--config", *config)
    target = "results/quick/dataset/index.json" if data != "quick" else \
        "results/quick/train/example/nbvnet/metrics.json"
    p = dry(tmp_path, target, "--config", *config, ok=False)
    assert f"results/{folder}/" in p.stdout + p.stderr
    assert ("name=NAME" if data != "quick" else "holds only the data stages") in p.stdout + p.stderr
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("override,message", [
    ("train.lr=0", "train.lr=0: expected a learning rate > 0"),
    pytest.param("train.lr=-0.1", "train.lr=-0.1: expected a non-negative number", marks=_SLOW),
    ("model.dropout=1.0", "model.dropout=1.0 (nbvnet): expected drop probabilities in [0, 1)"),
    pytest.param("model.dropout=1.5", "model.dropout=1.5 (nbvnet): expected drop probabilities "
                 "in [0, 1)", marks=_SLOW),
    ("grid.margin=50", "grid.margin=50: expected a fraction in [0, 1.5]; the object would span 0.32"),
    ("+train.foo=1", "'+train.foo=1': train.foo is no option of the config (train: batch_size"),
    pytest.param("++model.dropuot=0.2", "model.dropuot is no option of the config", marks=_SLOW),
])
def test_configs_that_cannot_learn_or_see_are_refused_before_any_job(tmp_path, override, message):
    """Cases B8-B11, B13: refused while the DAG is built (a dry run), by option, value and range;
    a model option is checked for each network the folder trains (voxnet's per-layer list too)."""
    p = dry(tmp_path, "--config", f'hydra=["{override}"]', ok=False)
    assert message in p.stdout + p.stderr, (p.stdout + p.stderr)[-2000:]
    assert not (tmp_path / "results").exists()


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_each_trained_networks_options_are_checked_and_existing_keys_pass(tmp_path):
    p = dry(tmp_path, "--config", "models=[voxnet]", 'hydra=["model.dropout=[0.2,1.0,0.4]"]',
            ok=False)
    assert "model.dropout=[0.2, 1.0, 0.4] (voxnet)" in p.stdout + p.stderr
    dry(tmp_path, "--config", 'hydra=["++train.lr=0.002","model.dropout=0.0"]')    # existing keys


def test_config_digest_follows_what_each_stage_reads():
    # a rule's `config` param: Snakemake reruns a job when the composed config its stage reads
    # changes (an edit under conf/ as much as a --config hydra= override)
    from nbv.folders import folder_of
    from nbv.workflow import config_digest

    base = {"preset": "quick", "hydra": [], "meshes": None, "models": None}

    def digests(*ov):
        cfg = {**base, "hydra": list(ov)}
        folder = folder_of("quick", cfg)
        return {s: config_digest(folder, cfg, s) for s in ("data", "train", "eval")}

    ref = digests()
    assert len(set(ref.values())) == 3 and all(len(d) == 16 for d in ref.values())
    lr = digests("train.lr=0.002")
    assert lr["data"] == ref["data"] and lr["train"] != ref["train"] and lr["eval"] != ref["eval"]
    cov = digests("oracle.s_cov=0.9")
    assert cov["data"] != ref["data"]
    budget = digests("eval.budget=5")
    assert budget["data"] == ref["data"] and budget["train"] == ref["train"]
    assert budget["eval"] != ref["eval"]
    # switches of speed and logging, and the object lists (the jobs' wildcards), are not results
    assert digests("kernels=false", "tracking=false") == ref
    assert digests("objects.train=[025_mug]")["data"] == ref["data"]
    # train.seed trains again on the same data; null is the top-level seed (the digest of before)
    ts = digests("train.seed=1")
    assert ts["data"] == ref["data"] and ts["train"] != ref["train"]
    assert digests("train.seed=null") == ref
    assert digests("seed=1")["data"] != ref["data"]
    # DAgger rounds train again on the same data; without rounds their options are inert
    dg = digests("train.dagger_at=[2]")
    assert dg["data"] == ref["data"] and dg["train"] != ref["train"]
    assert digests("train.dagger_budget=3", "train.dagger_starts=5") == ref
    from nbv.workflow import dagger_on

    assert not dagger_on("quick", base)
    on = {**base, "hydra": ["train.dagger_at=[2]"]}
    assert dagger_on(folder_of("quick", on), on)


def test_added_keys_of_a_users_own_namespace_pass_and_typos_in_the_config_do_not():
    """``+db.password=...`` (a top-level name of the user's own: logged, redacted) passes; a key
    added under a node of the config, or a new top-level key, is refused by name."""
    from nbv.io import NBVError
    from nbv.workflow import check_added_keys

    base = ["experiment=quick"]
    check_added_keys(base, ["+db.password=x", "++run.note=y", "++eval.models.extra=a.pt"])
    for bad, msg in (("+train.foo=1", "train.foo is no option"), ("+seeds=3", "seeds is no option"),
                     ("++grid.resolutoin=16", "grid.resolutoin is no option")):
        with pytest.raises(NBVError, match=msg):
            check_added_keys(base, [bad])


def test_a_finished_run_names_its_report_and_how_to_browse_the_runs(tmp_path, monkeypatch):
    """onsuccess (nbv.workflow.finished_message): the default folder's REPORT.md when it exists,
    the MLflow UI command on the embedded store, a server's URI without its password."""
    from nbv.workflow import finished_message

    cfg = {"preset": "quick", "meshes": None, "hydra": []}
    monkeypatch.setenv("NBV_RESULTS", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setenv("NBV_TRACKING", "on")
    msg = finished_message("quick", cfg, results=tmp_path)
    assert "REPORT.md" not in msg                                   # none written yet
    assert f"mlflow ui --backend-store-uri sqlite:///{tmp_path.resolve() / 'mlflow.db'}" in msg
    # no store yet: the experiment list in the model-training view (and no store is made)
    assert msg.endswith("then open http://127.0.0.1:5000/#/experiments?workflowType=machine_learning"
                        " (docs/tracking.md)"), msg
    assert not (tmp_path / "mlflow.db").exists()
    from nbv import mlflow_store

    exp = mlflow_store.ensure_experiment("nbv-quick")               # the store's id is named
    msg = finished_message("quick", cfg, results=tmp_path)
    assert (f"then open http://127.0.0.1:5000/#/experiments/{exp}/runs?workflowType="
            "machine_learning&compareRunsMode=CHART&viewStateShareKey=nbv-training-curves") in msg
    (tmp_path / "quick").mkdir()
    (tmp_path / "quick" / "REPORT.md").write_text("# report\n")
    msg = finished_message("quick", cfg, results=tmp_path)
    assert msg.splitlines()[0] == (f"nbv: the report is {tmp_path / 'quick' / 'REPORT.md'} "
                                   f"(figures in {tmp_path / 'quick' / 'report'}/)")
    other = {**cfg, "hydra": ["train.epochs=2"]}                    # another folder: its own
    assert "REPORT.md" not in finished_message("quick", other, results=tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://me:secret@127.0.0.1:9")  # nothing listens
    msg = finished_message("quick", cfg, results=tmp_path)
    assert "http://127.0.0.1:9" in msg and "secret" not in msg
    assert "open http://127.0.0.1:9/#/experiments?workflowType=machine_learning" in msg
    monkeypatch.setenv("NBV_TRACKING", "off")
    assert finished_message("quick", cfg, results=tmp_path).count("\n") == 0


def _planned(stdout: str) -> dict[str, list[str]]:
    """{rule: the outputs of its planned jobs} of a ``snakemake -n`` listing."""
    out: dict[str, list[str]] = {}
    rule = None
    for ln in stdout.splitlines():
        m = re.match(r"^(?:local)?(?:rule|checkpoint) (\w+):", ln)
        if m:
            rule = m.group(1)
        elif rule and ln.strip().startswith("output:"):
            out.setdefault(rule, []).extend(x.strip() for x in ln.split(":", 1)[1].split(","))
            rule = None
    return out


DATA_RULES = ("screen_meshes", "prepare_object", "render_views", "label_oracle", "dataset_index",
              "dataset_summary")


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_a_training_only_override_reuses_the_data_of_the_folder_it_came_from(tmp_path):
    """hydra=["train.epochs=2"] trains and evaluates in results/quick-<8 hex>/ on the dataset of
    results/quick/ (nbv.folders.data_folder): with that folder's data complete, a dry run plans no
    data job; the training reads results/quick/dataset/index.json. A data override next to it
    (oracle.gap) reads the data of the folder of that override alone."""
    from nbv.shards import PER_EXAMPLE, write_shard

    from .conftest import class_fields

    ov = 'hydra=["train.epochs=2"]'
    folder = f"quick-{digest(['train.epochs=2'])}"
    p = dry(tmp_path, "--config", ov)
    jobs = _planned(p.stdout)
    data = {r: jobs.pop(r, []) for r in DATA_RULES}
    assert data["label_oracle"] and all(o.startswith("results/quick/") for os_ in data.values()
                                        for o in os_), data
    assert jobs and all(o.startswith(f"results/{folder}/") for os_ in jobs.values() for o in os_)
    assert f"io.index=results/quick/dataset/index.json io.out=results/{folder}/train/" in p.stdout
    assert "io.mesh=results/quick/objects/" in p.stdout          # the evaluation's objects
    for m in ("prepare", "views", "label", "index", "summarize"):
        assert not [ln for ln in p.stdout.splitlines()
                    if f"python -m nbv.stages.{m} " in ln and "preset=" in ln]   # quick's own
    # results/quick/'s data, complete (stand-ins, in the order the rules write them)
    now = time.time() - 100
    for k, rule in enumerate(DATA_RULES):
        for o in data[rule]:
            f = tmp_path / o
            f.parent.mkdir(parents=True, exist_ok=True)
            if rule == "label_oracle" and o.endswith(".npz"):
                labels = np.arange(4) % 14
                fields = {n: np.zeros(4, dt) for n, dt in PER_EXAMPLE.items()}
                fields.update(labels=labels, **class_fields(labels))
                write_shard(f, np.zeros((4, 32, 32, 32), np.uint8), fields, -np.ones((4, 3)),
                            {"object": f.stem})
            elif not f.exists():
                f.write_text("stand-in\n")
        for o in data[rule]:
            os.utime(tmp_path / o, (now + k, now + k))
    before = sorted(str(f) for f in tmp_path.rglob("*") if ".snakemake" not in f.parts)
    p = dry(tmp_path, "--config", ov)
    jobs = _planned(p.stdout)
    assert not [r for r in DATA_RULES if r in jobs], {r: jobs[r][:2] for r in DATA_RULES if r in jobs}
    assert job_counts(p.stdout)["train_model"] == "1" and "build_report" in jobs
    assert sorted(str(f) for f in tmp_path.rglob("*") if ".snakemake" not in f.parts) == before
    # with a data override too: the data of that override's own folder
    q = dry(tmp_path, "--config", 'hydra=["oracle.gap=0.006","train.epochs=2"]')
    d = f"quick-{digest(['oracle.gap=0.006'])}"
    jobs = _planned(q.stdout)
    assert all(o.startswith(f"results/{d}/") for r in DATA_RULES for o in jobs.get(r, []))
    assert jobs["label_oracle"] and f"io.index=results/{d}/dataset/index.json" in q.stdout
    # a target in the data folder is this command's; one of its training in results/quick/ is not
    dry(tmp_path, "results/quick/dataset/index.json", "--config", ov)
    r = dry(tmp_path, "results/quick/REPORT.md", "--config", ov, ok=False)
    assert f"results/{folder}/" in r.stdout + r.stderr


def test_the_workflow_start_names_only_the_folders_its_targets_write():
    """nbv.workflow.target_folders (onstart creates these folders' experiments, no other): the
    default preset's folder for rule targets or none, ``<folder>`` of ``results/<folder>/...``."""
    from types import SimpleNamespace

    from nbv.workflow import target_folders

    cfg = {"preset": "quick", "meshes": None, "hydra": []}
    assert target_folders(SimpleNamespace(targets=[]), "quick", cfg) == ["quick"]
    assert target_folders(SimpleNamespace(targets=["benchmark"]), "quick", cfg) == ["quick"]
    assert target_folders(SimpleNamespace(targets=["results/ood500/train/example/nbvnet/best.pt"]),
                          "quick", cfg) == ["ood500"]
    paper, other = target_folders(SimpleNamespace(targets=["all", "results/paper/REPORT.md"]),
                                  "quick", {**cfg, "hydra": ["train.epochs=2"]})
    assert paper == "paper" and other.startswith("quick-") and len(other) == len("quick-") + 8
