"""A user's folder of meshes through the DAG (README, "Your own meshes"): ``meshes=DIR`` builds
its dataset only; ``evaluate=shipped`` evaluates the shipped network and the other planners on
its meshes and writes REPORT.md under ``shipped/`` (no labels, no training); ``evaluate=trained``
trains on its meshes and evaluates on the settings preset's held-out YCB objects. Dry runs for
the three DAGs and the refusals; one real ``evaluate=shipped`` run of two meshes to REPORT.md."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from .dagutil import FOLDER, env_for, make_meshes, smk, smk_cmd

DRY = ["-n", "--quiet", "rules"]


def jobs(p: subprocess.CompletedProcess) -> dict[str, int]:
    """{rule: count} of a dry run's job table."""
    return {m.group(1): int(m.group(2))
            for m in re.finditer(r"^(\w+)\s+(\d+)$", p.stdout + p.stderr, re.M)
            if m.group(1) != "total"}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    w = tmp_path_factory.mktemp("user")
    make_meshes(w / "meshes", 2)           # box0.ply, ball1.obj
    return w


def test_each_form_of_a_users_folder_runs_its_own_dag(work):
    data = jobs(smk(work, *DRY))
    assert {"screen_meshes", "dataset_index", "dataset_summary"} <= set(data)
    assert not {"train_model", "evaluate_object", "build_report", "shipped_report"} & set(data)

    shipped = jobs(smk(work, *DRY, config=("evaluate=shipped",)))
    assert shipped.get("shipped_report") == 1 and "screen_meshes" in shipped
    # no labels, no dataset, no training: the meshes are test objects here
    assert not {"label_oracle", "dataset_index", "train_model", "evaluate_object"} & set(shipped)

    trained = jobs(smk(work, *DRY, config=("evaluate=trained",)))
    assert trained.get("train_model", 0) >= 1 and trained.get("build_report") == 1
    # Table 1's three YCB objects: prepared (with the two meshes) and evaluated
    # (the two meshes' jobs follow the screening checkpoint: not in a dry run's table)
    assert trained.get("evaluate_object") == 3 and trained.get("prepare_object") == 3, trained


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_a_trained_folders_test_objects_come_from_ycb_in_metres(work):
    p = smk(work, "-n", "--printshellcmds", "results/" + FOLDER + "/objects/035_power_drill/info.json",
            config=("evaluate=trained",))
    cmd = next(line for line in p.stdout.splitlines() if "nbv.stages.prepare" in line)
    assert "objects.source=ycb" in cmd and "objects.scale=null" in cmd, cmd
    p = smk(work, "-n", "--printshellcmds", "results/" + FOLDER + "/objects/box0/info.json",
            config=("evaluate=trained",))
    cmd = next(line for line in p.stdout.splitlines() if "nbv.stages.prepare" in line)
    assert "objects.source=ycb" not in cmd, cmd


@pytest.mark.parametrize("config,message", [
    (("evaluate=everything",), r"evaluate"),
])
def test_a_bad_evaluate_is_refused(work, config, message):
    p = smk(work, "-n", config=config, check=False)
    assert p.returncode != 0 and re.search(message, p.stdout + p.stderr), p.stdout[-2000:]


def test_evaluate_without_meshes_is_refused(tmp_path):
    cmd = [c for c in smk_cmd(tmp_path, "-n", config=("evaluate=shipped",))
           if not c.startswith("meshes=")]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env_for(tmp_path), timeout=300)
    assert p.returncode != 0
    assert "evaluate=shipped is for a folder of your own meshes: add meshes=" in p.stdout, \
        p.stdout[-2000:]


def test_a_users_mesh_named_like_a_test_object_is_refused_when_trained(tmp_path):
    make_meshes(tmp_path / "meshes", 1)
    (tmp_path / "meshes" / "box0.ply").rename(tmp_path / "meshes" / "006_mustard_bottle.ply")
    p = smk(tmp_path, "-n", config=("evaluate=trained",), check=False)
    assert p.returncode != 0
    assert "006_mustard_bottle is a held-out test object of evaluate=trained" in p.stdout, \
        p.stdout[-2000:]


@pytest.mark.slow      # a real run: two meshes, three planners, one episode (~40 s)
def test_a_folder_of_two_meshes_reaches_its_report_with_the_shipped_network(work):
    ov = ["viewsphere.n_initial=6", "sensor.width=160", "sensor.height=120", "sensor.fx=131.25",
          "sensor.fy=131.25", "eval.n_episodes=1", "eval.planners=[random,unknown_voxels]",
          "eval.budget=3"]
    p = smk(work, overrides=ov, config=("evaluate=shipped",))
    out = work / "results" / FOLDER / "shipped"
    report = (out / "REPORT.md").read_text()
    table = (out / "report" / "table1.md").read_text()
    for mesh in ("box0", "ball1"):
        for planner in ("nbvnet_shipped", "random", "unknown_voxels"):
            assert re.search(rf"^\| {mesh} \| {planner} \|", table, re.M), (mesh, planner, table)
    assert "the shipped NBV-Net as `nbvnet_shipped`" in report
    assert (out / "report" / "fig6_coverage.png").stat().st_size > 0
    # no dataset and no training in the folder
    assert not (work / "results" / FOLDER / "dataset").exists()
    assert not (work / "results" / FOLDER / "train").exists()
    assert f"results/{FOLDER}/shipped/REPORT.md" in p.stderr
