"""Evaluation: the loop's stop rules, planner determinism, the oracle's bound, classic utilities on
a shape with an obvious unseen side, zero information gain of known voxels, the network planner's one path,
and the report builder on a tiny fake result set."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from nbv.app import CONF_DIR
from nbv.recon.coverage import pack
from nbv.recon.episode import Episode, Protocol, Reconstruction, World, WorldSpec, run_episode
from nbv.tables import summarise, write_results
from nbv.recon.grid import GridSpec, integrate, update_codes
from nbv.models import build
from nbv.planning import (NetworkPlanner, OraclePlanner, Planner, RandomPlanner,
                          RayTable, State, UtilityPlanner, entropy, load_network)
from nbv.geometry.render import Camera
from nbv.shards import dequantise, quantise
from nbv.specs import plain
from nbv.geometry.viewsphere import look_at


def cfg_small(*extra):
    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        return compose("config", overrides=[
            "experiment=quick", "sensor.width=160", "sensor.height=120", "sensor.fx=131.25",
            "sensor.fy=131.25", "viewsphere.n_initial=12", "eval.n_episodes=3", "tracking=false",
            *extra])


def box_mesh(size=(0.1, 0.1, 0.1)):
    import open3d as o3d

    from nbv.geometry.mesh import CleanMesh

    m = o3d.geometry.TriangleMesh.create_box(*size)
    v = np.asarray(m.vertices) - np.asarray(size) / 2
    return CleanMesh(v, np.asarray(m.triangles), True, 0, 0, np.zeros(3))


@pytest.fixture(scope="module")
def box_world():
    from nbv.geometry.mesh import sample_surface

    cfg = cfg_small()
    mesh = box_mesh()
    W = sample_surface(mesh, 0.004, seed=0)
    return World(mesh, W, WorldSpec.from_config(plain(cfg)), "box")


# ------------------------------------------------------------------ the loop's stop rules

class Scripted(Planner):
    name = "scripted"

    def __init__(self, seq):
        self.seq = list(seq)

    def select(self, state):
        return self.seq[min(len(state.visited), len(self.seq) - 1)] if len(self.seq) else 0


def fake_world():
    """3 classes, 1 initial view, 16 reference points: class 0 sees 0-7, class 1 sees 0-3 (nothing
    new after class 0), class 2 sees 8-15; the initial view sees 0-3."""
    sees = {0: range(8), 1: range(4), 2: range(8, 16), 3: range(4)}
    seen = np.zeros((4, 16), bool)
    for v, r in sees.items():
        seen[v, list(r)] = True
    spec = GridSpec((0.0, 0.0, 0.0), 1.0, 2)
    masks = SimpleNamespace(seen=pack(seen), near=pack(np.ones((4, 8), bool)),
                            cells=pack(np.ones((4, 8), bool)), n_cells=np.full(4, 8))
    ref = pack(np.ones(16, bool))
    return SimpleNamespace(codes=np.zeros((4, 8), np.int8), masks=masks, ref=ref, n_ref=16,
                           n_classes=3, spec=spec, cls_seen=masks.seen[:3], kp=masks.cells[:3],
                           params=SimpleNamespace(thresh_overlap=0.5, min_keypoints=0),
                           initial_row=lambda e: 3, positions=np.zeros((4, 3)))


def test_paper_protocol_stops_on_a_repeat_without_moving():
    w = fake_world()
    e = run_episode(w, Scripted([0, 0]), 0, Protocol("paper"))
    assert e.stop_reason == "repeat"
    assert e.views == [-1, 0] and e.iterations == 1
    assert e.coverage == [0.25, 0.5]
    assert len(e.decision_ms) == 2          # the stopping decision is timed too


def test_paper_protocol_stops_when_coverage_does_not_increase():
    w = fake_world()
    e = run_episode(w, Scripted([0, 1, 2]), 0, Protocol("paper"))
    assert e.stop_reason == "no_gain"
    assert e.views == [-1, 0, 1] and e.iterations == 2   # the non-improving move is made
    assert e.final_coverage == 0.5


def test_paper_protocol_max_steps():
    w = fake_world()
    e = run_episode(w, Scripted([2, 0, 1]), 0, Protocol("paper", max_steps=1))
    assert e.stop_reason == "max_steps" and e.views == [-1, 2]


def test_budget_protocol_takes_exactly_k_views_and_repeats_gain_nothing():
    w = fake_world()
    e = run_episode(w, Scripted([0, 0, 2]), 0, Protocol("budget", budget=4))
    assert e.iterations == 4 and e.stop_reason == "budget"
    assert e.views == [-1, 0, 0, 0, 0]          # visited stays [0]: the script keeps repeating
    assert e.repeated == [False, False, True, True, True]
    assert e.coverage == [0.25, 0.5, 0.5, 0.5, 0.5]
    np.testing.assert_array_equal(e.grids[1], e.grids[4])   # a repeat changes nothing
    e2 = run_episode(w, Scripted([0, 2, 1]), 0, Protocol("budget", budget=3))
    assert e2.coverage == [0.25, 0.5, 1.0, 1.0]


def test_summary_numbers():
    eps = [Episode("a", "paper", i, [-1, 0], [0.2, c], [1.0, 3.0], [False, False], [], "repeat")
           for i, c in enumerate([0.5, 0.7])]
    s = summarise(eps)["a"]
    assert s["paper"]["coverage_mean"] == pytest.approx(60.0)
    assert s["paper"]["coverage_std"] == pytest.approx(np.std([50, 70], ddof=1))
    assert s["paper"]["iterations_mean"] == 1.0 and s["median_decision_ms"] == 2.0


# ------------------------------------------------------------------ planners

def _networks(tmp_path):
    out = []
    for n in ("nbvnet", "voxnet", "fc"):
        torch.manual_seed(0)
        m = build(n).eval()
        p = tmp_path / f"{n}.pt"
        torch.save({"format": "nbv-train-ckpt/1", "model": m.state_dict(), "model_name": n,
                    "config": json.dumps({"model": {"name": n}})}, p)
        out.append(load_network(p, n))
    return out


def _all_planners(world, tmp_path):
    rays = world.ray_table()
    return [OraclePlanner(True), OraclePlanner(False), RandomPlanner(14, 0),
            UtilityPlanner(rays, "unknown_voxels"), UtilityPlanner(rays, "entropy_ig"),
            *_networks(tmp_path)]


def test_planners_are_deterministic_and_oracle_free_gain_is_an_upper_bound(box_world, tmp_path):
    w = box_world
    planners = _all_planners(w, tmp_path)
    for e in range(w.n_episodes):
        rec = Reconstruction(w)
        rec.perceive(w.initial_row(e))
        for step in range(2):
            st = rec.state(e, True)
            gains = st.truth.gains()
            choice = {p.name: p.select(st) for p in planners}
            again = {p.name: p.select(rec.state(e, True)) for p in planners}
            assert choice == again
            best = gains[choice["oracle_free"]]
            assert best == gains.max()
            for n, c in choice.items():
                assert gains[c] <= best, n
            rec.perceive(choice["oracle"])


def test_network_planner_path_is_fixed_and_matches_the_plain_network():
    """One forward path per planner, chosen by the kernels switch (no race), recorded in
    ``path``; its scores are the plain network's on the quantised grid."""
    from nbv import kernels

    torch.manual_seed(1)
    m = build("nbvnet").eval()
    rng = np.random.default_rng(0)
    pl = NetworkPlanner(m, "nbvnet")
    assert pl.path == ("kernel" if kernels.enabled() else "torch")
    with kernels.switched(False):
        assert NetworkPlanner(m, "nbvnet").path == "torch"
    for g in (rng.random((32, 32, 32)), np.full((32, 32, 32), 0.5)):
        with torch.no_grad():
            ref = m(torch.from_numpy(dequantise(quantise(g)))[None, None]).numpy()[0]
        np.testing.assert_allclose(pl.scores(State(g, ())), ref, rtol=1e-4, atol=1e-5)


def test_classic_utilities_pick_a_view_facing_the_unseen_side(box_world):
    w = box_world
    pos = np.array([0.4 * np.cos(0.3), 0.0, 0.4 * np.sin(0.3)])      # +x, 17 deg elevation
    per = w.renderer.render(pos, look_at(pos))
    L = integrate(w.spec, [update_codes(w.spec, w.camera, per)])
    prob = (1 / (1 + np.exp(-L))).reshape((32,) * 3)
    rays = w.ray_table()
    cls_pos = w.positions[:w.n_classes]
    st = State(prob, ())
    for u in ("unknown_voxels", "entropy_ig"):
        c = UtilityPlanner(rays, u).select(st)
        assert cls_pos[c] @ pos < 0, (u, c, cls_pos[c])


def test_information_gain_of_known_voxels_is_zero():
    spec = GridSpec((-0.05, -0.05, -0.05), 0.1 / 32)
    prob = np.zeros((32, 32, 32))
    prob[16] = 1.0               # an occupied wall at x index 16, certain
    prob[:16] = 0.5              # unknown behind it (x < 0); free (p = 0) in front
    cam = Camera(160, 120, 131.25, 131.25)
    positions = np.array([[0.4, 0.0, 0.0], [-0.4, 0.0, 0.0]])
    rays = RayTable.build(spec, cam, positions, np.stack([look_at(p) for p in positions]), 24)
    st = State(prob, ())
    ig = UtilityPlanner(rays, "entropy_ig").scores(st)
    uv = UtilityPlanner(rays, "unknown_voxels").scores(st)
    assert ig[0] == 0.0 and uv[0] == 0.0          # sees only the wall and free space
    assert ig[1] > 100 and uv[1] > 1000            # the other side: 16 x 32 x 32 unknown voxels
    assert uv[1] <= 16 * 32 * 32
    assert entropy(np.array([0.0, 0.5, 1.0])).tolist() == [0.0, 1.0, 0.0]


def test_classic_utilities_equal_a_ray_by_ray_loop_of_their_formulas():
    """The vectorised utilities against the module doc's formulas, one ray and voxel at a time,
    on a random grid with unknown, free and occupied voxels along the rays."""
    spec = GridSpec((-0.05, -0.05, -0.05), 0.1 / 32)
    rng = np.random.default_rng(3)
    prob = rng.choice([0.12, 0.4, 0.5, 0.5, 0.5, 0.7, 0.97], size=(32, 32, 32))
    cam = Camera(160, 120, 131.25, 131.25)
    positions = np.array([[0.4, 0.0, 0.0], [0.0, -0.3, 0.25], [-0.2, 0.2, -0.3]])
    rays = RayTable.build(spec, cam, positions, np.stack([look_at(p) for p in positions]), 8)
    q_unknown, tol = 0.2, 0.01
    p = np.append(prob.ravel(), 0.0)
    ig_ref, uv_ref = [], []
    for c in range(len(positions)):
        ig, seen = 0.0, set()
        for r in range(rays.idx.shape[1]):
            vis = 1.0
            for v in rays.idx[c, r]:
                if v == rays.r3:
                    continue                                   # padding: transparent, H = 0
                unknown = abs(p[v] - 0.5) <= tol
                ig += vis * float(entropy(np.array([p[v]]))[0])
                if unknown:
                    seen.add(int(v))
                if p[v] > 0.5 + tol:
                    break                                      # the first occupied voxel ends it
                vis *= 1.0 - (q_unknown if unknown else p[v])
        ig_ref.append(ig)
        uv_ref.append(len(seen))
    st = State(prob, ())
    ig = UtilityPlanner(rays, "entropy_ig", tol, unknown_occupancy=q_unknown).utility_values(st)
    uv = UtilityPlanner(rays, "unknown_voxels", tol).utility_values(st)
    assert min(uv_ref) > 0 and min(ig_ref) > 1.0
    np.testing.assert_allclose(ig, ig_ref, rtol=1e-5)
    assert uv.tolist() == uv_ref


def test_random_planner_avoids_visited_and_is_seeded_by_state():
    p = RandomPlanner(14, 3)
    st = State(np.full((32,) * 3, 0.5), tuple(range(13)), 2)
    assert p.select(st) == 13
    a = [RandomPlanner(14, s).select(State(None, (), 0)) for s in range(20)]
    assert len(set(a)) > 3


# ------------------------------------------------------------------ report

def fake_eval_dirs(root) -> list:
    """Evaluation folders of two objects under ``root/eval`` with hand-made episodes."""
    g = np.full((32, 32, 32), 127, np.uint8)
    dirs = []
    for obj, covs in (("006_mustard_bottle", (0.6, 0.8)), ("toy", (0.5, 0.5))):
        eps = []
        for e, c in enumerate(covs):
            eps.append(Episode("nbvnet", "paper", e, [-1, 3, 5], [0.3, c - 0.1, c], [0.5, 0.7, 0.9],
                               [False] * 3, [g] * 3, "repeat"))
            eps.append(Episode("nbvnet", "budget", e, [-1, 3, 5, 5], [0.3, c - 0.1, c, c],
                               [0.5, 0.7, 0.9], [False, False, False, True], [g] * 4, "budget"))
            eps.append(Episode("unknown_voxels", "paper", e, [-1, 2], [0.3, 0.9], [10.0, 10.0],
                               [False] * 2, [g] * 2, "no_gain"))
        d = root / "eval" / obj
        write_results(d, obj, eps, None, {"reference": "observable", "n_episodes": 2, "budget": 3,
                                          "reference_points": 100})
        dirs.append(d)
    return dirs


def test_report_on_a_tiny_fake_result_set(tmp_path):
    from nbv.report import build_report

    cfg = cfg_small()
    dirs = fake_eval_dirs(tmp_path)
    text = build_report(cfg, dirs, tmp_path / "REPORT.md")
    assert (tmp_path / "REPORT.md").read_text() == text
    assert "| 006_mustard_bottle | nbvnet | 70.00 | 14.14 | 2.0 | 30.00 | 70.00 |" in text
    assert "| toy | unknown_voxels | 90.00 | 0.00 | 1.0 |" in text
    assert "93.18 ± 3.44" in text and "70.00 ± 14.14" in text          # the paper's beside ours
    # nbvnet decisions 0.5, 0.7, 0.9 (x 8 episodes): median 0.7; unknown_voxels 10 -> 14x
    assert "| nbvnet | 0.700 | 14× vs unknown_voxels |" in text
    from nbv.tables import _ratio

    assert [_ratio(r) for r in (14.3, 10.0, 5.25, 0.388)] == ["14", "10", "5.2", "0.39"]
    for f in ("table1.csv", "table1.md", "paper_vs_ours.csv", "decision_time.csv",
              "fig6_coverage.png", "fig7_grids.png"):
        assert (tmp_path / "report" / f).stat().st_size > 0
    csv_rows = (tmp_path / "report" / "table1.csv").read_text().splitlines()
    assert csv_rows[0].startswith("object,planner,S_cov") and len(csv_rows) == 5


def test_networks_against_unknown_voxels_and_the_oracle_by_hand(tmp_path):
    # after 3 views: 70 vs 70.5 and 72 (met: -0.5, -2); after 5: 90 vs 95 and 96 (not met)
    from nbv.report import build_report
    from nbv.tables import target_cells

    g = np.full((32, 32, 32), 127, np.uint8)
    curves = {"nbvnet": [0.3, 0.5, 0.6, 0.7, 0.8, 0.9],
              "unknown_voxels": [0.3, 0.5, 0.6, 0.705, 0.8, 0.95],
              "oracle": [0.3, 0.6, 0.7, 0.72, 0.85, 0.96]}
    eps = [Episode(p, "budget", e, [-1, 0, 1, 2, 3, 4], c, [1.0] * 5, [False] * 6, [g] * 6,
                   "budget") for p, c in curves.items() for e in range(2)]
    d = tmp_path / "eval" / "006_mustard_bottle"
    summary = write_results(d, "006_mustard_bottle", eps, None,
                            {"reference": "observable", "n_episodes": 2, "budget": 5})
    cells = target_cells(summary["planners"], "nbvnet")
    assert [c["views"] for c in cells] == [3, 5] and [c["met"] for c in cells] == [True, False]
    assert cells[0]["from_unknown_voxels"] == pytest.approx(-0.5)
    assert cells[0]["from_oracle"] == pytest.approx(-2.0)
    assert cells[1]["from_unknown_voxels"] == pytest.approx(-5.0)
    assert cells[1]["from_oracle"] == pytest.approx(-6.0)
    # a wider margin meets both; a missing baseline gives no cells
    assert all(c["met"] for c in target_cells(summary["planners"], "nbvnet", near=6, of_oracle=7))
    assert target_cells({"nbvnet": summary["planners"]["nbvnet"]}, "nbvnet") == []
    text = build_report(cfg_small(), [d], tmp_path / "REPORT.md")
    assert ("| nbvnet | 006_mustard_bottle | 3 | 70.00 | 70.50 | 72.00 | -0.50 | -2.00 | yes |"
            in text)
    assert "| nbvnet | 006_mustard_bottle | 5 | 90.00 | 95.00 | 96.00 | -5.00 | -6.00 | no |" in text
    assert "- nbvnet: 1 of 2 cells met." in text
    assert (tmp_path / "report" / "targets.csv").read_text().count("\n") == 3
    # a training with DAgger rounds: the settings and the network's line say so
    m = tmp_path / "train" / "example" / "nbvnet"
    m.mkdir(parents=True)
    (m / "metrics.json").write_text(json.dumps({
        "epochs_run": 10, "best": {"test_acc": 0.5, "epoch": 7}, "selected_on": "validation objects",
        "split": {"kind": "example"}, "seconds_per_epoch": 100.0, "n_train_final": 90000,
        "dagger": [{"round": 1, "after_epoch": 3, "examples": 21000, "seconds": 310.4},
                   {"round": 2, "after_epoch": 6, "examples": 20500, "seconds": 299.6}]}))
    text = build_report(cfg_small("train.epochs=10", "train.dagger_at=[3,6]",
                                  "train.dagger_starts=88"), [d], tmp_path / "REPORT.md")
    assert ("DAgger rounds after epochs [3, 6] (the network's own fixed-budget rollouts on the "
            "training objects, 88 initial views per instance, budget 5, labelled by the oracle)"
            in text)
    assert ("DAgger: round 1 (after epoch 3) 21,000 examples in 310 s, round 2 (after epoch 6) "
            "20,500 examples in 300 s, 90,000 training examples at the end" in text)
    # early stopping (the paper preset's 25 epochs, 500 the cap) is named as such, not as an
    # `epochs=N` shortening; a run of fewer epochs that did not stop early still is
    (m / "metrics.json").write_text(json.dumps({
        "epochs_run": 42, "best": {"test_acc": 0.5, "epoch": 17}, "selected_on": "validation objects",
        "split": {"kind": "example"}, "seconds_per_epoch": 10.0, "stopped_early": True}))
    text = build_report(cfg_small("train.epochs=500", "train.early_stopping=25"), [d],
                        tmp_path / "REPORT.md")
    assert ("- **Early stopping** (`train.early_stopping=25`, at most 500 epochs): nbvnet stopped "
            "after epoch 42, 25 epochs without a better selection metric" in text)
    assert "Shortened training" not in text
    (m / "metrics.json").write_text(json.dumps({
        "epochs_run": 42, "best": {"test_acc": 0.5, "epoch": 17}, "selected_on": "validation objects",
        "split": {"kind": "example"}, "seconds_per_epoch": 10.0, "stopped_early": False}))
    text = build_report(cfg_small("train.epochs=500"), [d], tmp_path / "REPORT.md")
    assert "Shortened training" in text and "Early stopping" not in text



def test_report_names_an_ensemble_of_seeds_and_compare_names_each_seed(tmp_path):
    # train.dag_seeds: train/example/nbvnet/seed<S>/metrics.json, evaluated as one ensemble
    from nbv.report import build_report
    from nbv.stages import compare

    dirs = fake_eval_dirs(tmp_path)
    for seed, epoch, acc, spe in ((0, 4, 0.61, 130.0), (1, 7, 0.65, 140.0), (10, 9, 0.7, 120.0)):
        m = tmp_path / "train" / "example" / "nbvnet" / f"seed{seed}"
        m.mkdir(parents=True)
        (m / "metrics.json").write_text(json.dumps({
            "schema": "nbv-train-metrics/1", "model": "nbvnet", "n_params": 10, "seed": seed,
            "epochs_run": 10, "best": {"test_acc": acc, "epoch": epoch},
            "final": {"test_acc": acc, "test_top3": 0.9, "train_acc": 0.8},
            "selected_on": "validation objects", "split": {"kind": "example"},
            "seconds_per_epoch": spe, "history": {"epoch": [1, 2], "train_acc": [0.5, 0.8],
                                                   "test_acc": [0.4, acc]}}))
    text = build_report(cfg_small(), dirs, tmp_path / "REPORT.md")
    assert ("- nbvnet: **an ensemble of 3 trainings** (seeds 0, 1, 10; it plans by the mean of "
            "their log-softmax), each 10 epochs; chosen epochs 4, 7, 9 (chosen on the validation "
            "objects); their test accuracies 0.610–0.700 (mean 0.653) (example split); "
            "130.0 s/epoch (median)") in text
    runs = sorted((tmp_path / "train").glob("example/nbvnet/seed*/metrics.json"))
    out = tmp_path / "cmp"
    compare.run(cfg_small(f"io.out={out}", f"io.metrics=[{','.join(map(str, runs))}]"))
    csv = (out / "comparison.csv").read_text().splitlines()
    assert csv[0].startswith("model,split,seed,n_params,")
    assert sorted(r.split(",")[2] for r in csv[1:]) == ["0", "1", "10"]
    assert "| NBV-Net | example | 10 | 10 |" in (out / "comparison.md").read_text()
    # one training per network: no seed column
    compare.run(cfg_small(f"io.out={out}", f"io.metrics=[{runs[0]}]"))
    assert (out / "comparison.csv").read_text().startswith("model,split,n_params,")


# ------------------------------------------------------------------ end to end (one object)

def test_evaluate_app_end_to_end(tmp_path, box_world):
    from nbv.stages.evaluate import run_object
    from nbv.io import save_npz

    mesh = box_mesh()
    from nbv.geometry.mesh import sample_surface

    mp = tmp_path / "box.ply"
    import open3d as o3d

    o3d.io.write_triangle_mesh(str(mp), mesh.to_o3d())
    torch.manual_seed(0)
    ck = tmp_path / "nbvnet.pt"
    torch.save({"format": "nbv-train-ckpt/1", "model": build("nbvnet").state_dict(),
                "model_name": "nbvnet"}, ck)
    W = sample_surface(mesh, 0.004, seed=0)
    save_npz(tmp_path / "surface.npz", points=W)
    cfg = cfg_small(f"eval.models.nbvnet={ck}", "eval.planners=[nbvnet,oracle,random,unknown_voxels]",
                    "eval.n_episodes=2", "eval.budget=4")
    s = run_object(cfg, "box", mp, W, tmp_path / "out")
    assert set(s["planners"]) == {"nbvnet", "oracle", "random", "unknown_voxels"}
    rows = (tmp_path / "out" / "steps.csv").read_text().splitlines()
    bud = [r for r in rows[1:] if ",budget," in r]
    assert len(bud) == 4 * 2 * 5                       # planners x episodes x (1 + budget)
    for p in s["planners"].values():
        assert 0 < p["budget"]["coverage_mean"][-1] <= 100
        assert p["budget"]["coverage_mean"] == sorted(p["budget"]["coverage_mean"])
    assert s["planners"]["oracle"]["budget"]["coverage_mean"][-1] >= \
        s["planners"]["random"]["budget"]["coverage_mean"][-1] - 1e-9
    assert (tmp_path / "out" / "coverage.png").is_file()


def test_network_never_repeats_in_the_fixed_budget_protocol_while_views_remain(box_world):
    """A network that always prefers the same classes: in the fixed-budget protocol it takes its
    best-scoring unvisited class (no repeat until all 14 are visited); in the paper protocol its
    repeat ends the episode. The oracle's choices are recorded beside its own."""
    class Fixed(torch.nn.Module):
        def forward(self, x):
            return torch.arange(14, dtype=torch.float32).flip(0)[None].repeat(len(x), 1)

    w = box_world
    pl = NetworkPlanner(Fixed(), "fixed")
    ref = OraclePlanner(True, name="ref")
    e = run_episode(w, pl, 0, Protocol("budget", budget=10), reference=ref)
    assert e.views[1:] == list(range(10)) and not any(e.repeated)
    assert len(e.oracle_choices) == len(e.choices) == 10
    long = run_episode(w, pl, 0, Protocol("budget", budget=16))
    assert long.views[1:15] == list(range(14)) and long.repeated[15:] == [True, True]
    p = run_episode(w, pl, 0, Protocol("paper"))
    assert p.stop_reason in ("repeat", "no_gain") and p.views[1:2] == [0]
    if p.stop_reason == "repeat":
        assert p.choices[-1] in p.views[1:]
    s = summarise([e, run_episode(w, pl, 1, Protocol("budget", budget=10), reference=ref)])
    c = s["fixed"]["choices"]["budget"]
    assert c["decisions"] == 20 and 0 <= c["oracle_agreement"] <= 1
    assert c["top_class"] == 0 and c["top_class_share"] == 1.0      # its own pick never moves
