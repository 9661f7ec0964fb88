"""`nbv plan` / `nbv reconstruct` and nbv.plan: grid files, clouds integrated as the simulator
does, the shipped model, and the errors for bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from nbv.cli import main
from nbv.io import NBVError
from nbv.networks import SHIPPED_MODEL
from nbv.planning.user_data import Cube, depth_image, grid_from_clouds, read_grid

from .conftest import box_mesh, make_cfg

SMALL = ["sensor.width=160", "sensor.height=120", "sensor.fx=131.25", "sensor.fy=131.25"]


def test_read_grid_forms_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    p = rng.random((32, 32, 32)).astype(np.float32)
    np.save(tmp_path / "p.npy", p)
    got, vis = read_grid(tmp_path / "p.npy")
    assert np.array_equal(got, p) and vis == []
    q = np.rint(p * 254).astype(np.uint8)
    np.save(tmp_path / "q.npy", q)
    assert np.allclose(read_grid(tmp_path / "q.npy")[0], q / 254.0, atol=1e-7)
    visited = np.array([[14, -1, -1], [14, 3, 7]], np.int16)
    np.savez(tmp_path / "s.npz", grids=np.stack([q, q[::-1]]), visited=visited)
    g1, v1 = read_grid(tmp_path / "s.npz", index=1)
    assert np.allclose(g1, q[::-1] / 254.0) and v1 == [14, 3, 7]
    for bad, msg in ((np.zeros((16, 16, 16), np.float32), "expected (32, 32, 32)"),
                     (np.full((32, 32, 32), 1.5, np.float32), "in [0, 1]"),
                     (np.full((32, 32, 32), 255, np.uint8), "codes above 254")):
        np.save(tmp_path / "bad.npy", bad)
        with pytest.raises(NBVError, match=msg.replace("(", r"\(").replace(")", r"\)")
                           .replace("[", r"\[").replace("]", r"\]")):
            read_grid(tmp_path / "bad.npy")
    with pytest.raises(NBVError, match="out of range"):
        read_grid(tmp_path / "s.npz", index=5)
    with pytest.raises(NBVError, match="no such file"):
        read_grid(tmp_path / "none.npy")


def test_clouds_give_the_simulators_grid(tmp_path):
    """Clouds of rendered views, integrated by nbv.planning.user_data, give the grid the simulator builds from
    the same renders (depth images recovered from the points themselves)."""
    from nbv.geometry.render import Camera, Renderer
    from nbv.geometry.viewsphere import look_at
    from nbv.recon.grid import GridSettings, GridSpec, integrate, probabilities, update_codes
    from nbv.specs import build, plain

    cfg = make_cfg("experiment=quick", *SMALL)
    mesh = box_mesh((0.12, 0.08, 0.06))
    cam = Camera.from_config(plain(cfg.sensor))
    ren = Renderer(mesh, cam)
    gs = build(GridSettings, cfg.grid)
    spec = GridSpec.for_extent(mesh.vertices.min(0), mesh.vertices.max(0), gs)
    cube = Cube(np.asarray(spec.origin), spec.voxel_size * spec.resolution)
    pos = [np.array([0.3, 0.1, 0.25]), np.array([-0.25, -0.2, 0.2])]
    pers = [ren.render(p, look_at(p)) for p in pos]
    # the depth image comes back from the points alone
    d = depth_image(pers[0].points.astype(np.float64), pos[0], look_at(pos[0]), cam)
    hit = np.isfinite(pers[0].depth)
    assert np.array_equal(np.isfinite(d), hit)
    assert np.allclose(d[hit], pers[0].depth[hit], atol=1e-5)
    want = probabilities(spec, integrate(spec, [update_codes(spec, cam, p) for p in pers]))
    got, _ = grid_from_clouds([p.points.astype(np.float64) for p in pers], pos, gs, cam, cube)
    assert (np.abs(got - want) < 1e-6).mean() > 0.999
    # the default cube is the clouds' extent with the margin; points outside a given cube fail
    got2, cube2 = grid_from_clouds([p.points.astype(np.float64) for p in pers], pos, gs, cam)
    assert cube2.side > 0 and got2.shape == (32, 32, 32)
    with pytest.raises(NBVError, match="points lie outside the grid cube"):
        grid_from_clouds([pers[0].points.astype(np.float64)], pos[:1], gs, cam,
                         Cube(np.array([0.5, 0.5, 0.5]), 0.1))
    with pytest.raises(NBVError, match="one sensor position per cloud"):
        grid_from_clouds([pers[0].points.astype(np.float64)], pos, gs, cam)


def test_plan_cli_for_a_grid_and_a_cloud(tmp_path, capsys):
    import open3d as o3d

    from nbv.geometry.render import Camera, Renderer
    from nbv.geometry.viewsphere import look_at
    from nbv.specs import plain

    # a grid: the shipped NBV-Net answers with a class, a pose looking at the centre, 14 scores
    g = np.full((32, 32, 32), 0.5, np.float32)
    g[10:22, 10:22, 10:14] = 0.9
    np.save(tmp_path / "g.npy", g)
    assert main(["plan", str(tmp_path / "g.npy"), "--visited", "3", "--out",
                 str(tmp_path / "plan.json")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == json.loads((tmp_path / "plan.json").read_text())
    assert 0 <= out["class"] < 14 and out["class"] != 3 and "scores" not in out
    # the raw outputs are the NumPy forward's logits of the .npz that ran, and their softmax
    from nbv.networks import SHIPPED_WEIGHTS
    from nbv.planning.numpy_net import NumpyNBVNet
    from nbv.shards import dequantise, quantise

    want = NumpyNBVNet.load(SHIPPED_WEIGHTS).logits(dequantise(quantise(g))).astype(np.float64)
    assert np.allclose(out["logits"], want, atol=2e-6)
    e = np.exp(want - want.max())
    assert np.allclose(out["probabilities"], e / e.sum(), atol=2e-6)
    assert out["class"] == int(np.argmax(np.where(np.arange(14) == 3, -np.inf, want)))
    assert out["source"] == str(SHIPPED_WEIGHTS) and out["backend"] == "numpy"
    R, p = np.array(out["rotation_camera_to_world"]), np.array(out["position_m"])
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-5)
    assert np.allclose(R[:, 2], -p / np.linalg.norm(p), atol=1e-5)    # looks at the centre
    assert np.isclose(np.linalg.norm(p), 0.4, atol=1e-5)              # on the view sphere
    # a cloud with its sensor position; a classic utility needs (and gets) the cube
    mesh = box_mesh()
    pos = np.array([0.3, 0.1, 0.25])
    cam = Camera.from_config(plain(make_cfg("experiment=paper").sensor))
    per = Renderer(mesh, cam).render(pos, look_at(pos))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(per.points.astype(np.float64)))
    o3d.io.write_point_cloud(str(tmp_path / "v0.ply"), pc)
    for planner in ("nbvnet", "unknown_voxels"):
        assert main(["plan", "--cloud", str(tmp_path / "v0.ply"), "--sensor", "0.3,0.1,0.25",
                     "--planner", planner]) == 0
        out = json.loads(capsys.readouterr().out)
        assert 0 <= out["class"] < 14 and out["cube"]["side_m"] > 0.1
    # errors: one line naming the option or file
    for args, msg in ((["plan", str(tmp_path / "g.npy"), "--planner", "resnet"], "--planner 'resnet'"),
                      (["plan", "--cloud", str(tmp_path / "v0.ply")], "1 --cloud but 0 --sensor"),
                      (["plan", "--cloud", str(tmp_path / "v0.ply"), "--sensor", "0.3,0.1",
                        "--planner", "random"], "expected 3 comma-separated numbers"),
                      (["plan", "--cloud", str(tmp_path / "v0.ply"), "--sensor", "0.3,0.1,0.25",
                        "--cube=1,1,1,0.1"], "lie outside the grid cube"),
                      (["plan", str(tmp_path / "g.npy"), "--planner", "unknown_voxels"], "--cube"),
                      (["plan", str(tmp_path / "g.npy"), "--visited", "20"], "not in 0..13")):
        assert main(args) == 1, args
        err = capsys.readouterr().err
        assert err.startswith("nbv error:") and msg in err, (args, err)


def test_set_repeats_one_override_each_and_leaves_the_grid_alone(tmp_path, capsys):
    """`--set` takes one KEY=VALUE per use (repeatable, applied in order, the last wins): the
    positional grid after it stays the grid. A second value after one --set is refused with the
    fix (not read as the grid)."""
    from nbv.geometry.viewsphere import ViewSphereSpec
    from nbv.planning.user_data import view_of
    from nbv.specs import plain

    g = np.full((32, 32, 32), 0.5, np.float32)
    g[10:22, 10:22, 10:14] = 0.9
    np.save(tmp_path / "g.npy", g)
    assert main(["plan", "--set", "viewsphere.radius=0.3", str(tmp_path / "g.npy"),
                 "--set", "viewsphere.classes=authors", "--set", "viewsphere.radius=0.5"]) == 0
    out = json.loads(capsys.readouterr().out)
    vs = ViewSphereSpec.from_config(plain(make_cfg(
        "experiment=paper", "viewsphere.radius=0.5", "viewsphere.classes=authors").viewsphere))
    want = view_of(out["class"], vs)
    assert out["position_m"] == want["position_m"]
    assert np.isclose(np.linalg.norm(want["position_m"]), 0.5)
    assert out["input"]["grid"] == str(tmp_path / "g.npy")
    # the default view sphere puts that class elsewhere: the override was applied
    even = view_of(out["class"],
                   ViewSphereSpec.from_config(plain(make_cfg("experiment=paper").viewsphere)))
    assert not np.allclose(even["position_m"], want["position_m"])
    assert main(["plan", "--set", "viewsphere.radius=0.5", "viewsphere.classes=authors"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("nbv error: grid 'viewsphere.classes=authors': no such file") and \
        "give each one its own --set (--set viewsphere.classes=authors)" in err


def test_all_visited_is_refused_unless_repeats_are_allowed(tmp_path, capsys):
    """With every class visited (by --visited, or by a shard's record) and no --allow-repeat
    there is no unvisited view: refused, naming --allow-repeat; with it, the network's argmax."""
    g = np.full((32, 32, 32), 0.5, np.float32)
    g[10:22, 10:22, 4:8] = 0.9
    np.save(tmp_path / "g.npy", g)
    every = ",".join(map(str, range(14)))
    assert main(["plan", str(tmp_path / "g.npy"), "--visited", every, "--out",
                 str(tmp_path / "plan.json")]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"nbv error: --visited {every}: every class 0..13 is already visited")
    assert "give --allow-repeat" in err and not (tmp_path / "plan.json").exists()
    assert main(["plan", str(tmp_path / "g.npy"), "--visited", every, "--allow-repeat"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["visited"] == list(range(14)) and out["class"] == int(np.argmax(out["logits"]))
    # a shard whose record took every class (the initial view 14 first), and one that did not
    q = np.rint(g * 254).astype(np.uint8)
    visited = np.array([[14, *range(14)], [14, 2, *[-1] * 13]], np.int16)
    np.savez(tmp_path / "s.npz", grids=np.stack([q, q]), visited=visited)
    assert main(["plan", str(tmp_path / "s.npz"), "--index", "0"]) == 1
    err = capsys.readouterr().err
    assert f"{tmp_path / 's.npz'} (grid 0: the views its record took): every class 0..13" in err
    assert "--allow-repeat" in err
    assert main(["plan", str(tmp_path / "s.npz"), "--index", "0", "--visited", "5"]) == 0
    assert json.loads(capsys.readouterr().out)["visited"] == [5]
    assert main(["plan", str(tmp_path / "s.npz"), "--index", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["visited"] == [2] and out["class"] != 2


def test_plan_names_the_outputs_and_the_checkpoint_that_ran(tmp_path, capsys):
    """With --model the answer's logits are the PyTorch module's outputs and its source the
    checkpoint; an ensemble's outputs are its mean log-softmax (not called logits), with the
    members' normalised geometric mean as probabilities."""
    import torch

    from nbv import kernels
    from nbv.models import build
    from nbv.shards import dequantise, quantise

    g = np.full((32, 32, 32), 0.5, np.float32)
    g[8:20, 12:24, 4:9] = 0.95
    np.save(tmp_path / "g.npy", g)
    x = torch.from_numpy(np.ascontiguousarray(dequantise(quantise(g)), np.float32))[None, None]
    paths, logits = [], []
    for seed in (0, 1):
        torch.manual_seed(seed)
        m = build("nbvnet").eval()
        paths.append(str(tmp_path / f"m{seed}.pt"))
        torch.save({"model": m.state_dict(), "model_name": "nbvnet"}, paths[-1])
        with torch.no_grad():
            logits.append(m(x)[0].double().numpy())
    with kernels.switched(False):
        assert main(["plan", str(tmp_path / "g.npy"), "--model", paths[0]]) == 0
        one = json.loads(capsys.readouterr().out)
        assert main(["plan", str(tmp_path / "g.npy"), "--model", "+".join(paths)]) == 0
        ens = json.loads(capsys.readouterr().out)
    assert np.allclose(one["logits"], logits[0], atol=1e-5)
    assert one["source"] == paths[0] and one["backend"] == "torch"
    assert np.isclose(sum(one["probabilities"]), 1, atol=1e-5)
    lsm = [lg - np.log(np.exp(lg).sum()) for lg in logits]
    mean = np.mean(lsm, axis=0)
    assert "logits" not in ens and np.allclose(ens["mean_log_softmax"], mean, atol=1e-5)
    geo = np.exp(mean) / np.exp(mean).sum()
    assert np.allclose(ens["probabilities"], geo, atol=1e-5)
    assert ens["source"] == " + ".join(paths) and ens["class"] == int(np.argmax(mean))


def test_a_closed_stdout_ends_the_plan_quietly(tmp_path, repo):
    """`nbv plan ... | head -c 10`: a reader that is gone ends the command with 141 (as SIGPIPE
    would), no traceback, no "Exception ignored" at exit; through a shell pipe the reader gets
    the answer's first bytes."""
    import os

    np.save(tmp_path / "g.npy", np.full((32, 32, 32), 0.5, np.float32))
    r, w = os.pipe()
    os.close(r)                                   # the reader is gone before the answer
    try:
        p = subprocess.run([sys.executable, "-m", "nbv", "plan", str(tmp_path / "g.npy")],
                           cwd=repo, stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(w)
    assert p.returncode == 141 and p.stderr == "", p.stderr
    sh = subprocess.run(["bash", "-c", f"set -o pipefail; {sys.executable} -m nbv plan "
                         f"{tmp_path / 'g.npy'} | head -c 10"], cwd=repo, capture_output=True,
                        text=True, timeout=120)
    assert sh.stdout == '{\n "planner'[:10] and "Traceback" not in sh.stderr, sh.stderr
    assert sh.returncode in (0, 141), sh


def test_reconstruct_cli_on_a_user_mesh(tmp_path, capsys):
    import trimesh

    trimesh.creation.box(extents=(0.12, 0.08, 0.1)).export(tmp_path / "crate.stl")
    out = tmp_path / "rec"
    assert main(["reconstruct", str(tmp_path / "crate.stl"), "--planner", "unknown_voxels",
                 "--budget", "3", "--preset", "quick", "--out", str(out), "--quiet",
                 *(a for kv in (*SMALL, "viewsphere.n_initial=12") for a in ("--set", kv))]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 1 and len(s["views"][0]) == 4
    cov = np.loadtxt(out / "coverage.csv", delimiter=",", skiprows=1)[:, 3]
    assert np.all(np.diff(cov) >= 0) and cov[-1] > cov[0] and cov[-1] > 0.8
    assert (out / "coverage.png").stat().st_size > 0 and (out / "grids.png").stat().st_size > 0
    assert np.load(out / "grids.npz")["grids"].shape == (4, 32, 32, 32)
    assert main(["reconstruct", str(tmp_path / "crate.stl"), "--planner", "foo"]) == 1
    assert "--planner 'foo'" in capsys.readouterr().err


def test_shipped_model_loads_and_keeps_its_recorded_choices(repo):
    """The committed NBV-Net: a state dict that loads with weights_only=True, and its choices on
    the stored grids are the recorded ones (tests/data/shipped_choices.npz)."""
    import torch

    from nbv import kernels
    from nbv.planning.base import State
    from nbv.planning.network import load_network

    ck = torch.load(SHIPPED_MODEL, map_location="cpu", weights_only=True)
    assert set(ck["model"]) and all(isinstance(v, torch.Tensor) for v in ck["model"].values())
    rec = np.load(repo / "tests" / "data" / "shipped_choices.npz")
    for on in (False, kernels.enabled()):
        with kernels.switched(on):
            net = load_network(SHIPPED_MODEL, "nbvnet")
            got = [int(np.argmax(net.scores(State(g / 254.0, (), 0, None, False))))
                   for g in rec["grids"]]
            assert got == rec["choices"].tolist()
            s = net.scores(State(rec["grids"][0] / 254.0, (), 0, None, False))
            assert np.allclose(s, rec["scores0"], atol=1e-3)
    card = (SHIPPED_MODEL.parent / "MODEL_CARD.md").read_text()
    for word in ("commit", "epochs", "**Teacher**", "**Development objects**",
                 "**Benchmark test objects**", ".venv/bin/snakemake", "scripts/ship_model.py"):
        assert word in card, word


def test_console_script_is_declared(repo):
    import tomllib

    py = tomllib.loads((repo / "pyproject.toml").read_text())
    assert py["project"]["scripts"]["nbv"] == "nbv.cli:main"
    assert not any("==" in d for d in py["project"]["dependencies"])      # pins: requirements.lock
    p = subprocess.run([sys.executable, "-m", "nbv.cli", "--help"], capture_output=True, text=True)
    assert p.returncode == 0 and "reconstruct" in p.stdout


def test_numpy_nbvnet_equals_the_torch_module_and_the_shipped_weights_agree(repo):
    """`nbv plan`'s torch-free path: NumpyNBVNet gives the PyTorch module's logits (random
    weights and grids), the shipped .npz holds the .pt's weights, and its choices on the stored
    grids are the recorded ones."""
    import torch

    from nbv.models import NBVNet
    from nbv.networks import SHIPPED_WEIGHTS
    from nbv.planning.numpy_net import NumpyNBVNet

    torch.manual_seed(0)
    m = NBVNet().eval()
    net = NumpyNBVNet({k: v.numpy() for k, v in m.state_dict().items()})
    rng = np.random.default_rng(0)
    for _ in range(3):
        g = rng.random((32, 32, 32)).astype(np.float32)
        with torch.no_grad():
            want = m(torch.from_numpy(g)[None, None])[0].numpy()
        assert np.allclose(net.logits(g), want, rtol=1e-4, atol=1e-5)
    ck = torch.load(SHIPPED_MODEL, map_location="cpu", weights_only=True)["model"]
    with np.load(SHIPPED_WEIGHTS, allow_pickle=False) as z:
        assert set(z.files) == set(ck)
        for k in z.files:
            assert np.array_equal(z[k], ck[k].numpy()), k
    shipped = NumpyNBVNet.load(SHIPPED_WEIGHTS)
    rec = np.load(repo / "tests" / "data" / "shipped_choices.npz")
    assert [int(np.argmax(shipped.logits(g / 254.0))) for g in rec["grids"]] == \
        rec["choices"].tolist()
    assert np.allclose(shipped.logits(rec["grids"][0] / 254.0), rec["scores0"], atol=1e-3)


def test_quaternion_and_ply_clouds(tmp_path):
    """The closed-form quaternion equals SciPy's (w >= 0); PLY clouds (binary and ASCII) read
    through plyfile and PCD clouds through Open3D give the points written; a PLY without
    vertices is refused, named."""
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    from nbv.planning.user_data import quaternion, read_cloud

    for R in [*Rotation.random(200, random_state=3).as_matrix(), np.diag([1.0, -1, -1]),
              np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)]:
        q = Rotation.from_matrix(R).as_quat()
        q = q if q[3] >= 0 else -q
        got = np.array(quaternion(R))
        assert np.allclose(got, q, atol=1e-9) or (abs(q[3]) < 1e-9 and np.allclose(got, -q))
    pts = np.random.default_rng(1).random((50, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    for name, ascii_ in (("b.ply", False), ("a.ply", True), ("b.pcd", False), ("a.pcd", True)):
        o3d.io.write_point_cloud(str(tmp_path / name), pc, write_ascii=ascii_)
        assert np.allclose(read_cloud(tmp_path / name), pts, atol=1e-6)
    (tmp_path / "junk.ply").write_text("not a ply\n")
    with pytest.raises(NBVError, match="junk.ply: no points"):
        read_cloud(tmp_path / "junk.ply")


def test_ensemble_of_checkpoints_plans_by_mean_log_softmax(repo, tmp_path):
    """Several checkpoints (a list or joined by '+') make one planner whose scores are the mean
    of the members' log-softmax, computed here directly with torch."""
    import torch

    from nbv import kernels
    from nbv.models import build
    from nbv.planning.base import State
    from nbv.planning.network import EnsemblePlanner, load_network

    paths, mods = [], []
    for seed in (0, 1):
        torch.manual_seed(seed)
        m = build("nbvnet").eval()
        p = tmp_path / f"m{seed}.pt"
        torch.save({"model": m.state_dict(), "model_name": "nbvnet"}, p)
        paths.append(str(p)); mods.append(m)
    rec = np.load(repo / "tests" / "data" / "shipped_choices.npz")
    for src in ("+".join(paths), paths):
        with kernels.switched(False):
            ens = load_network(src, "both")
        assert isinstance(ens, EnsemblePlanner) and ens.name == "both"
        assert ens.source == " + ".join(paths)
        for g in rec["grids"][:3]:
            prob = g / 254.0
            x = torch.from_numpy(np.ascontiguousarray(prob, np.float32))[None, None]
            with torch.no_grad():
                want = sum(torch.log_softmax(m(x)[0].double(), 0) for m in mods) / 2
            got = ens.scores(State(prob, (), 0, None, False))
            assert np.allclose(got, want.numpy(), atol=1e-9)
            assert ens.select(State(prob, (int(np.argmax(got)),), 0, None, True)) \
                != int(np.argmax(got))
    with kernels.switched(False):
        one = load_network(paths[0], "one")
    assert not isinstance(one, EnsemblePlanner)
    with pytest.raises(NBVError, match="empty model source"):
        load_network(" + ", "none")


def test_vote_scores_by_hand():
    """Three members' log-softmax over 4 classes: members 0 and 1 rank class 2 first, member 2
    class 0; the vote takes class 2 although the mean log-softmax ranks class 0 first."""
    from nbv.planning.network import vote_scores

    p = np.array([[0.40, 0.05, 0.50, 0.05],
                  [0.40, 0.05, 0.45, 0.10],
                  [0.90, 0.04, 0.03, 0.03]])
    logps = list(np.log(p))
    mean = np.log(p).mean(0)
    assert int(np.argmax(mean)) == 0
    s = vote_scores(logps)
    np.testing.assert_allclose(s, np.array([1, 0, 2, 0]) + 0.5 * np.exp(mean))
    assert int(np.argmax(s)) == 2
    # with classes 2 and 0 visited, members vote for their best unvisited class:
    # member 0: 1 or 3 (0.05 each: argmax takes 1), member 1: 3, member 2: 1 -> class 1 (2 votes)
    sv = vote_scores(logps, visited=(2, 0))
    np.testing.assert_allclose(sv[[1, 3]], np.array([2, 1]) + 0.5 * np.exp(mean[[1, 3]]))
    # a tie of votes goes by the mean: two members, one vote each for classes 0 and 2
    tie = vote_scores(logps[1:])
    assert int(np.argmax(tie)) == int(np.argmax(np.where([1, 0, 1, 0], np.log(p[1:]).mean(0), -9)))


def test_vote_ensemble_never_repeats_a_view_in_the_fixed_budget(repo, tmp_path):
    import torch

    from nbv import kernels
    from nbv.models import build
    from nbv.planning import PlannerSpec, make_planners
    from nbv.planning.base import State
    from nbv.planning.network import EnsemblePlanner

    paths = []
    for seed in (0, 1, 2):
        torch.manual_seed(seed)
        p = tmp_path / f"m{seed}.pt"
        torch.save({"model": build("nbvnet").eval().state_dict(), "model_name": "nbvnet"}, p)
        paths.append(str(p))
    with kernels.switched(False):
        (ens,) = make_planners(PlannerSpec(("nbvnet",), 14, {"nbvnet": "+".join(paths)},
                                           ensemble="vote"), None)
    assert isinstance(ens, EnsemblePlanner) and ens.rule == "vote"
    g = np.load(repo / "tests" / "data" / "shipped_choices.npz")["grids"][0] / 254.0
    visited: list[int] = []
    for _ in range(14):
        a = ens.select(State(g, tuple(visited), 0, None, True))
        assert a not in visited
        assert ens.first_choice == int(np.argmax(ens.scores(State(g, (), 0, None, False))))
        visited.append(a)
    assert sorted(visited) == list(range(14))
    # the paper protocol takes the vote over every class, repeat or not
    assert ens.select(State(g, tuple(visited), 0, None, False)) == ens.first_choice
    with pytest.raises(NBVError, match="eval.ensemble='median'"):
        make_planners(PlannerSpec(("nbvnet",), 14, {"nbvnet": "+".join(paths)},
                                  ensemble="median"), None)


def test_the_readmes_example_clouds_mark_their_sensors_classes_visited(tmp_path, capsys):
    """examples/ (scripts/make_examples.py, which writes the same bytes again): the README's
    `nbv plan` of two clouds whose sensors stood at classes 2 and 9 counts both as visited and
    plans another; a sensor a few cm off every class marks nothing; with every class visited by
    --visited and the sensors together the plan is refused; --at-class must be > 0."""
    import shlex
    from pathlib import Path

    repo = Path(__file__).resolve().parent.parent
    subprocess.run([sys.executable, str(repo / "scripts" / "make_examples.py"), "--out",
                    str(tmp_path / "ex")], check=True, capture_output=True, timeout=300)
    for f in sorted((repo / "examples").iterdir()):
        if f.name == "README.md":
            continue
        assert (tmp_path / "ex" / f.name).read_bytes() == f.read_bytes(), f.name
    line = next(x for x in (repo / "examples" / "commands.txt").read_text().splitlines()
                if x.startswith("nbv plan "))
    args = [a.replace("examples/", str(repo / "examples") + "/") for a in shlex.split(line)[1:]]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["input"]["sensor_classes"] == [2, 9] and out["visited"] == [2, 9]
    assert out["class"] not in (2, 9)
    # the first sensor moved 5 cm: off class 2 (the default tolerance is 2 cm at 0.4 m)
    moved = list(args)
    i = next(k for k, a in enumerate(moved) if a.startswith("--sensor="))
    xyz = np.array([float(v) for v in moved[i].split("=", 1)[1].split(",")]) * 1.125
    moved[i] = "--sensor=" + ",".join(f"{v:.6f}" for v in xyz)
    assert main(moved + ["--planner", "random"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["input"]["sensor_classes"] == [None, 9] and out["visited"] == [9]
    # with a looser tolerance the moved sensor counts again
    assert main(moved + ["--planner", "random", "--at-class", "0.06"]) == 0
    assert json.loads(capsys.readouterr().out)["input"]["sensor_classes"] == [2, 9]
    others = ",".join(str(c) for c in range(14) if c not in (2, 9))
    assert main(args + ["--visited", others]) == 1
    assert "every class 0..13 is already visited" in capsys.readouterr().err
    assert main(args + ["--at-class", "0"]) == 1
    assert "--at-class 0: expected a distance > 0" in capsys.readouterr().err


def test_the_saved_compositions_are_hydras_and_go_stale_with_any_config_edit(tmp_path):
    """nbv/data/composed.json (nbv.composed, what `nbv plan` reads without --set) holds exactly
    Hydra's composition of each preset for the configs of this checkout (run `python -m
    nbv.composed` after editing conf/ when this fails); a config folder with one byte changed
    has another digest, so its presets are composed by Hydra instead."""
    import shutil

    from omegaconf import OmegaConf

    from nbv import composed
    from nbv.configs import conf_dir

    for preset in composed.PRESETS:
        got = composed.load(preset)
        assert got is not None, "nbv/data/composed.json is out of date: python -m nbv.composed"
        want = composed.compose_preset(preset)
        assert OmegaConf.to_container(got, resolve=False) == \
            OmegaConf.to_container(want, resolve=False)
        assert OmegaConf.is_struct(got)
        with pytest.raises(Exception):
            got.no_such_key                       # struct mode, as Hydra's
    assert composed.load("no_such_preset") is None
    copy = tmp_path / "conf"
    shutil.copytree(conf_dir(), copy)
    assert composed.digest(copy) == composed.digest()
    f = copy / "grid" / "default.yaml"
    f.write_text(f.read_text() + "\n")
    assert composed.digest(copy) != composed.digest()
    assert composed.load("quick", path=tmp_path / "missing.json") is None


def test_the_numpy_planner_runs_one_forward_per_grid():
    """select then scores of one grid: one forward (the second call reuses it), and another
    grid gets its own logits."""
    from nbv.networks import SHIPPED_WEIGHTS
    from nbv.planning.base import State
    from nbv.planning.numpy_net import NumpyNBVNet, NumpyNetworkPlanner
    from nbv.shards import dequantise, quantise

    net = NumpyNBVNet.load(SHIPPED_WEIGHTS)
    calls = []
    forward = net.logits
    net.logits = lambda g: calls.append(1) or forward(g)
    pl = NumpyNetworkPlanner(net)
    rng = np.random.default_rng(0)
    grids = [rng.random((32, 32, 32)).astype(np.float32) for _ in range(2)]
    st = State(grids[0], (), 0, None, True)
    c = pl.select(st)
    s = pl.scores(st)
    assert len(calls) == 1 and c == int(np.argmax(s))
    s2 = pl.scores(State(grids[1], (), 0, None, True))
    assert len(calls) == 2
    assert np.allclose(s2, forward(dequantise(quantise(grids[1]))), atol=1e-6)
    assert not np.allclose(s, s2)
