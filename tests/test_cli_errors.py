"""`nbv plan` / `nbv reconstruct` refuse bad input through the real command line (issue 33, item 5):
each case exits non-zero with exactly one `nbv error:` line on stderr naming the option or file and
what is wrong, and writes nothing (the working folder's files and --out are untouched). The
accepted forms beside them (float grids of any width, a checkpoint whose network is --planner's
or is left to name it) still plan. Cases E1 .. E19 of the issue; rows of docs/faults.md."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from nbv.cli import main
from nbv.io import NBVError
from nbv.planning.user_data import read_grid

REPO = Path(__file__).resolve().parents[1]
SENSOR = "0.3,0.1,0.25"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """One folder of inputs: grids (good, NaN, non-real dtypes), checkpoints (good, contradicting
    itself, with options of another network), a cloud and a mesh, a folder and a file."""
    import open3d as o3d
    import torch
    import trimesh

    from nbv.models import build

    d = tmp_path_factory.mktemp("inputs")
    g = np.full((32, 32, 32), 0.5, np.float32)
    g[10:22, 10:22, 10:14] = 0.9
    np.save(d / "g.npy", g)
    nan = g.copy()
    nan[3, 4, 5] = np.nan
    np.save(d / "nan.npy", nan)
    np.save(d / "complex.npy", g.astype(np.complex64))
    np.save(d / "bool.npy", g > 0.6)
    np.save(d / "int.npy", (g > 0.6).astype(np.int64))
    np.save(d / "str.npy", g.astype(str))
    np.save(d / "object.npy", g.astype(object), allow_pickle=True)
    net = build("nbvnet").state_dict()
    conf = {"name": "nbvnet", "stride": 1, "dropout": 0.3}
    torch.save({"model": net, "model_name": "nbvnet", "config": json.dumps({"model": conf})},
               d / "nbvnet.pt")
    # model_name and the stored config disagree (E12b), with and without the config's name
    torch.save({"model": net, "model_name": "voxnet", "config": json.dumps({"model": conf})},
               d / "contradicts.pt")
    opts = {k: v for k, v in conf.items() if k != "name"}
    torch.save({"model": net, "model_name": "voxnet", "config": json.dumps({"model": opts})},
               d / "misfit.pt")
    # a cloud: points of a 10 cm box's faces that a sensor at SENSOR sees
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (400, 3))
    pts[:200, 0], pts[200:, 2] = 0.05, 0.05
    o3d.io.write_point_cloud(str(d / "v0.ply"),
                             o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    trimesh.creation.box(extents=(0.1, 0.1, 0.1)).export(d / "box.stl")
    (d / "folder").mkdir()
    (d / "file").write_text("not a folder\n")
    return d


def tree(d: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(d)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(d.rglob("*"))}


def nbv(inputs: Path, *args: str) -> tuple[subprocess.CompletedProcess, float]:
    """Run `python -m nbv.cli ARGS` in the inputs folder; assert it wrote nothing there."""
    before = tree(inputs)
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "nbv.cli", *args], cwd=inputs, capture_output=True,
                       text=True, timeout=300,
                       env={**os.environ, "NBV_TRACKING": "off", "PYTHONPATH": os.pathsep.join(
                           [str(REPO), os.environ.get("PYTHONPATH", "")])})
    wall = time.monotonic() - t
    assert tree(inputs) == before, f"{args}: wrote into the working folder"
    return p, wall


def refused(p: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit 1, nothing on stdout, and stderr exactly one `nbv error:` line holding the needles."""
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 1, (p.returncode, p.stderr[-2000:])
    assert p.stdout == "", p.stdout[-2000:]
    assert len(lines) == 1 and lines[0].startswith("nbv error: "), p.stderr[-2000:]
    for n in needles:
        assert n in lines[0], f"{n!r} not in: {lines[0]}"
    return lines[0]


CLOUD = ["--cloud", "v0.ply", "--sensor", SENSOR]
CASES = {
    # E1: NaN is named as NaN, not as a range "0.5 .. 0.5"
    "E1_nan_grid": (["plan", "nan.npy"], ["grid nan.npy", "1 of 32768 values are NaN"]),
    # E5: a real floating grid (or uint8 codes) only
    "E5_complex_grid": (["plan", "complex.npy"], ["grid complex.npy", "dtype complex64",
                                                  "real floating"]),
    "E5_bool_grid": (["plan", "bool.npy"], ["grid bool.npy", "dtype bool", "real floating"]),
    "E5_int_grid": (["plan", "int.npy"], ["grid int.npy", "dtype int64", "uint8 codes"]),
    "E5_string_grid": (["plan", "str.npy"], ["grid str.npy", "dtype <U", "real floating"]),
    "E5_object_grid": (["plan", "object.npy"], ["grid object.npy", "cannot be read", "Object"]),
    # E12a: --planner and the checkpoint's recorded network must agree
    "E12a_planner_model_disagree": (["plan", "g.npy", "--planner", "voxnet", "--model",
                                     "nbvnet.pt"],
                                    ["--planner voxnet", "--model nbvnet.pt", "disagree",
                                     "holds nbvnet"]),
    "E12a_reconstruct_disagree": (["reconstruct", "box.stl", "--planner", "voxnet", "--model",
                                   "nbvnet.pt", "--quiet"],
                                  ["--planner voxnet", "--model nbvnet.pt", "holds nbvnet"]),
    "E12a_model_for_no_network": (["plan", "g.npy", "--planner", "random", "--model", "nbvnet.pt"],
                                  ["--planner random", "--model nbvnet.pt", "not a network"]),
    # E12b: a checkpoint whose model_name and stored config disagree
    "E12b_checkpoint_contradicts": (["plan", "g.npy", "--model", "contradicts.pt"],
                                    ["checkpoint contradicts.pt", "model_name 'voxnet'",
                                     "model.name is 'nbvnet'"]),
    "E12b_checkpoint_options_misfit": (["plan", "g.npy", "--model", "misfit.pt"],
                                       ["checkpoint misfit.pt", "stride", "voxnet"]),
    # E15: --visited: the option, the value, the range
    "E15_visited_not_a_number": (["plan", "g.npy", "--visited", "a"],
                                 ["--visited 'a'", "class indices", "0..13"]),
    "E15_visited_out_of_range": (["plan", "g.npy", "--visited", "3,-1"],
                                 ["--visited '3,-1'", "[-1]", "not in 0..13"]),
    # E16: --out checked before any work
    "E16_plan_out_is_a_folder": (["plan", "g.npy", "--out", "folder"],
                                 ["--out folder", "is a folder", "JSON file"]),
    "E16_plan_out_under_a_file": (["plan", "g.npy", "--out", "file/plan.json"],
                                  ["--out file/plan.json", "is a file, not a folder"]),
    "E16_reconstruct_out_is_a_file": (["reconstruct", "box.stl", "--planner", "random", "--out",
                                       "file", "--quiet"], ["--out file", "existing file"]),
    # E17: settings the networks cannot take
    "E17_plan_grid_resolution": (["plan", "g.npy", "--set", "grid.resolution=16"],
                                 ["--set grid.resolution=16", "32^3"]),
    "E17_reconstruct_grid_resolution": (["reconstruct", "box.stl", "--planner", "random", "--set",
                                         "grid.resolution=16", "--quiet"],
                                        ["--set grid.resolution=16", "32^3"]),
    # E18: the view sphere's radius, checked for plan as for reconstruct
    "E18_plan_cloud_radius": (["plan", *CLOUD, "--set", "viewsphere.radius=-1"],
                              ["--set viewsphere.radius=-1", "> 0"]),
    "E18_plan_grid_radius": (["plan", "g.npy", "--set", "viewsphere.radius=0"],
                             ["--set viewsphere.radius=0", "> 0"]),
    # E19: a sensor beyond its own reach
    "E19_sensor_beyond_far": (["plan", "--cloud", "v0.ply", "--sensor", "1e9,0,0"],
                              ["--sensor 1e9,0,0", "beyond the sensor's reach", "sensor.far=3.5"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_cli_refuses(inputs, case):
    args, needles = CASES[case]
    p, wall = nbv(inputs, *args)
    line = refused(p, *needles)
    if case == "E1_nan_grid":
        assert "found" not in line
    if case == "E16_reconstruct_out_is_a_file":
        assert wall < 30, f"refused after {wall:.0f} s: the check came after the work"


def test_plan_and_reconstruct_share_the_view_sphere_check(inputs):
    """E18: `nbv plan` refuses a view-sphere radius with reconstruct's own check: the same line."""
    plan, _ = nbv(inputs, "plan", *CLOUD, "--set", "viewsphere.radius=-1")
    rec, _ = nbv(inputs, "reconstruct", "box.stl", "--planner", "random", "--quiet",
                 "--set", "viewsphere.radius=-1")
    assert refused(plan, "viewsphere.radius") == refused(rec, "viewsphere.radius")


def test_out_is_checked_before_the_mesh_is_read(inputs):
    """E16: reconstruct's --out is refused before the mesh is even opened (a missing mesh is not
    the error reported), and plan's before the grid is."""
    refused(nbv(inputs, "reconstruct", "missing.stl", "--planner", "random", "--out", "file")[0],
            "--out file", "existing file")
    refused(nbv(inputs, "plan", "missing.npy", "--out", "folder")[0], "--out folder", "is a folder")


def test_accepted_forms_still_plan(inputs, tmp_path, capsys):
    """Beside the refusals: float16/32/64 grids and uint8 codes are read; a checkpoint plans under
    its own network's name, given or left out; --out may name a file in folders still to make."""
    g = np.load(inputs / "g.npy")
    for dt in (np.float16, np.float64, np.dtype(">f4")):
        np.save(tmp_path / "x.npy", g.astype(dt))
        assert np.allclose(read_grid(tmp_path / "x.npy")[0], g, atol=1e-3)
    np.save(tmp_path / "u.npy", np.rint(g * 254).astype(np.uint8))
    assert np.allclose(read_grid(tmp_path / "u.npy")[0], g, atol=1 / 254)
    with pytest.raises(NBVError, match="NaN"):
        read_grid(inputs / "nan.npy")
    out = tmp_path / "new" / "sub" / "plan.json"
    for extra in ([], ["--planner", "nbvnet"]):
        assert main(["plan", str(inputs / "g.npy"), "--model", str(inputs / "nbvnet.pt"),
                     "--out", str(out), *extra]) == 0
        res = json.loads(capsys.readouterr().out)
        assert res["planner"] == "nbvnet" and len(res["logits"]) == 14 and "scores" not in res
        assert res["source"] == str(inputs / "nbvnet.pt")          # the checkpoint that ran
        assert res["backend"] in ("torch", "kernel")
        assert json.loads(out.read_text()) == res
    assert main(["plan", "--cloud", str(inputs / "v0.ply"), "--sensor", SENSOR,
                 "--planner", "random"]) == 0
    assert 0 <= json.loads(capsys.readouterr().out)["class"] < 14
