"""DAgger (train.dagger_at): the states a planner's own choices reach, labelled by the oracle,
checked against the direct KD-tree oracle after the same views, and the rounds inside training."""

import numpy as np
import pytest
import torch

from nbv.geometry.mesh import load_mesh, resolve_object, sample_surface
from nbv.io import NBVError, save_npz
from nbv.planning.base import best_unvisited
from nbv.recon.label import shard_arrays
from nbv.recon.oracle import policy_rollouts
from nbv.recon.renders import load_renders, render_object
from nbv.recon.truth import build_truth, view_cells
from nbv.specs import plain

from .conftest import make_cfg
from .direct_oracle import check_states
from .test_oracle import SMALL, mug, oracle_of, render_spec  # noqa: F401 (mug: a fixture)

@pytest.fixture(scope="module")
def mug_truth(mug):
    """The mug of the oracle's tests (SMALL renders) with its ground truth."""
    _, r, W, _ = mug
    cfg = make_cfg(*SMALL)
    p = oracle_of(cfg)
    gt = build_truth(view_cells(r.view_points, r.n_views, p.leaf), W, r.n_classes, p)
    return cfg, r, W, p, gt


def scrambled_policy(seen: list):
    """A planner that depends on the state (scores drawn from the grid's bytes) and keeps the
    fixed-budget rule; it records what it was shown."""
    def policy(grids, visited):
        out = []
        for g, v in zip(grids, visited):
            seen.append((g.copy(), list(v)))
            s = np.random.default_rng(int(g.astype(np.int64).sum())).random(14)
            out.append(best_unvisited(s, v))
        return out
    return policy


def test_policy_rollouts_label_the_planners_own_states_as_the_direct_oracle(mug_truth):
    cfg, r, W, p, gt = mug_truth
    initial = list(range(r.n_classes, r.n_views))
    shown: list = []
    res = policy_rollouts(gt.inputs(r.codes, r.spec), initial, p, scrambled_policy(shown),
                          budget=5, tag=-1)
    ex = res.examples
    assert ex and {e.rollout for e in ex} == {-1}
    assert res.stats["examples"] == len(ex)
    # the state before the first choice (Algorithm 1's first state) is not saved again; the
    # others are the states after the planner's 1..budget-1 views, one per step at most
    assert {e.iteration for e in ex} <= {1, 2, 3, 4} and 4 in {e.iteration for e in ex}
    for v0 in initial:
        its = [e.iteration for e in ex if e.initial_view == v0]
        assert its == list(range(1, len(its) + 1))
    for e in ex:
        assert e.visited[0] == e.initial_view and len(e.visited) == e.iteration + 1
        assert len(set(e.visited[1:])) == e.iteration      # the planner never repeats a view
    # a saved state is the grid the planner was shown there (the saved states are the ones it
    # decides in, except the last)
    shown_grids = {(tuple(v), g.tobytes()) for g, v in shown}
    for e in ex:
        if e.iteration < 4:
            assert (tuple(e.visited[1:]), e.grid.tobytes()) in shown_grids
    # every state's label, coverage and grid as the direct oracle gives them after those views
    for e in check_states(ex, r, W, p, cfg.oracle.reference):
        assert e.class_valid[e.label] and e.class_gain[e.label] == e.class_gain[e.class_valid].max()
    # shard arrays: view ids of the initial views, the tag in `rollout`
    grids, fields, visited = shard_arrays(res, r.n_classes, r.initial_ids, 10)
    assert (fields["rollout"] == np.array([-1] * len(ex))).all()
    assert (visited[:, 0] >= r.n_classes).all()
    # the same planner gives the same states
    again = policy_rollouts(gt.inputs(r.codes, r.spec), initial, p, scrambled_policy([]),
                            budget=5, tag=-1)
    assert [e.visited for e in again.examples] == [e.visited for e in ex]
    with pytest.raises(NBVError, match="budget=1"):
        policy_rollouts(gt.inputs(r.codes, r.spec), initial, p, scrambled_policy([]), budget=1)


def test_network_policy_takes_what_the_network_planner_takes(mug_truth):
    """The batched policy of a network is the fixed-budget network planner's choice."""
    from nbv import kernels
    from nbv.learn.dagger import network_policy
    from nbv.models import build
    from nbv.planning.base import State
    from nbv.planning.network import NetworkPlanner

    cfg, r, W, p, gt = mug_truth
    torch.manual_seed(0)
    net = build("nbvnet")
    pol = network_policy(net)
    with kernels.switched(False):                 # the plain module's choices
        planner = NetworkPlanner(net, "n")
    initial = list(range(r.n_classes, r.n_views))
    shown: list = []

    def both(grids, visited):
        out = pol(grids, visited)
        shown.extend(zip(grids, visited, out))
        return out

    res = policy_rollouts(gt.inputs(r.codes, r.spec), initial, p, both, 4)
    assert res.examples and shown
    for g, v, a in shown:
        st = State(probabilities_of(g), tuple(v), 0, None, True)
        assert planner.select(st) == a and a not in v


def probabilities_of(g):
    from nbv.shards import dequantise

    return dequantise(g).astype(np.float64)


# ------------------------------------------------------------------------ rounds in training

@pytest.fixture(scope="module")
def preset(tmp_path_factory):
    """A preset folder as the DAG leaves it: renders/, objects/<o>/surface.npz, shards/ and
    dataset/index.json, for two real objects rendered small."""
    from nbv.geometry.mesh import CleanMesh
    from nbv.recon.label import label_object
    from nbv.shards import write_index, write_shard

    from .conftest import box_mesh

    root = tmp_path_factory.mktemp("preset")
    cfg = make_cfg(*SMALL, "oracle.s_cov=0.95")
    meshes = {"025_mug": load_mesh(resolve_object("025_mug", "ycb", None)),
              "box": box_mesh((0.12, 0.06, 0.04))}
    shards = []
    for name, mesh in meshes.items():
        arrays, _ = render_object(mesh, render_spec(cfg), name, progress=False)
        (root / "renders").mkdir(exist_ok=True)
        save_npz(root / "renders" / f"{name}.npz", **arrays)
        W = sample_surface(mesh, 0.003, seed=0)
        (root / "objects" / name).mkdir(parents=True)
        save_npz(root / "objects" / name / "surface.npz", points=W)
        r = load_renders(root / "renders" / f"{name}.npz")
        res, _ = label_object(r, W, oracle_of(cfg), progress=False)
        g, f, v = shard_arrays(res, r.n_classes, r.initial_ids, 10)
        p = root / "shards" / f"{name}.npz"
        p.parent.mkdir(exist_ok=True)
        write_shard(p, g, f, v, {"object": name, "reference": "observable"})
        shards.append(p)
    (root / "dataset").mkdir()
    write_index(root / "dataset" / "index.json", shards)
    return root


def dagger_cfg(root, out, *extra):
    from .test_train import train_cfg

    return train_cfg(root / "dataset" / "index.json", out, "nbvnet", 3, *SMALL,
                     "oracle.s_cov=0.95", "tracking=false", "train.log_model=false",
                     "train.dagger_at=[1]", "train.dagger_budget=4", *extra)


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_dagger_round_joins_training_and_resumes_exactly(preset, tmp_path, monkeypatch):
    from nbv.learn.dagger import DaggerSpec, label_instance, network_policy
    from nbv.stages.train import run_training
    from nbv.learn.checkpoints import load_checkpoint
    from nbv.models import build
    from nbv.shards import read_shard

    monkeypatch.setenv("NBV_RESULTS", str(tmp_path / "results"))
    a, c = tmp_path / "a", tmp_path / "c"
    run_training(dagger_cfg(preset, a))
    m = __import__("json").loads((a / "metrics.json").read_text())
    (info,) = m["dagger"]
    rd = a / "dagger" / "round1"
    shards = sorted(rd.glob("*.npz"))
    assert [s.stem for s in shards] == ["025_mug", "box"]
    n_new = sum(read_shard(s).n for s in shards)
    assert info["examples"] == n_new > 0 and info["after_epoch"] == 1
    assert m["n_train_final"] == m["split"]["n_train"] + n_new
    for s in shards:
        sh = read_shard(s)
        assert (sh.fields["rollout"] == -1).all() and (sh.fields["iteration"] >= 1).all()
    # interrupted after epoch 1 (before the round): the resumed run labels the same states
    # with the same weights and trains the same curves
    run_training(dagger_cfg(preset, c, "train.stop_after=1"))
    assert not (c / "dagger").exists()
    ck = load_checkpoint(c / "last.pt")
    net = build("nbvnet", **{k: v for k, v in dagger_cfg(preset, c).model.items()
                             if k not in ("_target_", "name")})
    net.load_state_dict(ck["model"])
    cc = dagger_cfg(preset, c)
    spec = DaggerSpec.from_config(plain(cc.train), plain(cc.oracle), preset / "dataset" / "index.json")
    g, f, v, st, _ = label_instance(spec, network_policy(net), preset / "renders" / "box.npz",
                                    preset / "objects" / "box" / "surface.npz", -1)
    box = read_shard(rd / "box.npz")
    np.testing.assert_array_equal(g, box.grids)
    np.testing.assert_array_equal(f["labels"], box.labels)
    (c / "best.pt").unlink()
    run_training(dagger_cfg(preset, c))
    mc = __import__("json").loads((c / "metrics.json").read_text())
    for k in ("train_loss", "test_loss", "test_acc"):
        assert m["history"][k] == pytest.approx(mc["history"][k], rel=1e-6, abs=1e-7), k
    for s in shards:
        assert read_shard(c / "dagger" / "round1" / s.name).meta["sha256"] == \
            read_shard(s).meta["sha256"]
    # resumed after the round: it is read back, not labelled again
    d = tmp_path / "d"
    run_training(dagger_cfg(preset, d, "train.stop_after=2"))
    stamp = {s.name: s.stat().st_mtime_ns for s in (d / "dagger" / "round1").glob("*.npz")}
    (d / "best.pt").unlink()
    run_training(dagger_cfg(preset, d))
    assert {s.name: s.stat().st_mtime_ns for s in (d / "dagger" / "round1").glob("*.npz")} == stamp
    md = __import__("json").loads((d / "metrics.json").read_text())
    assert md["history"]["test_loss"] == pytest.approx(m["history"]["test_loss"], rel=1e-6)
    # ... and a missing round that cannot be relabelled is named
    e = tmp_path / "e"
    run_training(dagger_cfg(preset, e, "train.stop_after=2"))
    import shutil

    shutil.rmtree(e / "dagger")
    with pytest.raises(NBVError, match="DAgger round 1"):
        run_training(dagger_cfg(preset, e))


def test_dagger_options_are_checked_by_name(preset, tmp_path, monkeypatch):
    from nbv.stages.train import run_training

    monkeypatch.setenv("NBV_RESULTS", str(tmp_path / "results"))
    with pytest.raises(NBVError, match=r"train.dagger_at=\[3\]"):
        run_training(dagger_cfg(preset, tmp_path / "a", "train.dagger_at=[3]"))
    with pytest.raises(NBVError, match="train.dagger_budget=1"):
        run_training(dagger_cfg(preset, tmp_path / "b", "train.dagger_budget=1"))
    with pytest.raises(NBVError, match="train.dagger_data"):
        run_training(dagger_cfg(preset, tmp_path / "c", f"train.dagger_data={tmp_path}"))
    assert not any((tmp_path / x).exists() for x in ("a", "b", "c"))


def test_dagger_starts_spread_along_the_spiral(preset, tmp_path, monkeypatch):
    from nbv.learn.dagger import start_rows
    from nbv.stages.train import run_training

    assert start_rows(14, 14 + 263, None) == list(range(14, 277))
    rows = start_rows(14, 14 + 263, 4)
    assert rows == [14, 14 + 87, 14 + 175, 276]      # both ends and evenly between
    assert start_rows(14, 20, 10) == list(range(14, 20))
    monkeypatch.setenv("NBV_RESULTS", str(tmp_path / "results"))
    with pytest.raises(NBVError, match="train.dagger_starts=0"):
        run_training(dagger_cfg(preset, tmp_path / "a", "train.dagger_starts=0"))
    run_training(dagger_cfg(preset, tmp_path / "b", "train.dagger_starts=3", "train.epochs=2"))
    from nbv.shards import read_shard

    for s in (tmp_path / "b" / "dagger" / "round1").glob("*.npz"):
        assert len(set(read_shard(s).fields["initial_view"].tolist())) <= 3
