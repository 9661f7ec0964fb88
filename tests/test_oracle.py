"""The fast oracle (bit masks) picks the same labels as a direct KD-tree implementation."""

import numpy as np
import pytest

from nbv.recon.label import label_object, shard_arrays
from nbv.geometry.mesh import load_mesh, resolve_object
from nbv.recon.oracle import OracleParams
from nbv.recon.renders import RenderSpec, load_renders, render_object
from nbv.io import save_npz
from nbv.specs import plain

from .conftest import make_cfg
from .direct_oracle import check_states, direct_oracle

SMALL = ["sensor.width=160", "sensor.height=120", "sensor.fx=131.25", "sensor.fy=131.25",
         "viewsphere.n_initial=8"]


def oracle_of(cfg) -> OracleParams:
    return OracleParams.from_config(plain(cfg.oracle))


def render_spec(cfg) -> RenderSpec:
    return RenderSpec.from_config(plain(cfg))


@pytest.fixture(scope="module")
def mug(tmp_path_factory):
    cfg = make_cfg(*SMALL)
    mesh = load_mesh(resolve_object("025_mug", "ycb", None))
    arrays, dropped = render_object(mesh, render_spec(cfg), "025_mug", progress=False)
    path = tmp_path_factory.mktemp("r") / "mug.npz"
    save_npz(path, **arrays)
    from nbv.geometry.mesh import sample_surface

    return mesh, load_renders(path), sample_surface(mesh, 0.0025), dropped


@pytest.mark.parametrize("overrides", [
    [],
    pytest.param(["oracle.reference=whole"], marks=pytest.mark.slow),       # (for their time)
    ["oracle.min_keypoints=8", "oracle.thresh_overlap=0.6"],   # constraints that bind
    pytest.param(["oracle.s_cov=0.95", "oracle.max_iter=4"], marks=pytest.mark.slow),
    pytest.param(["oracle.overlap=cells"], marks=pytest.mark.slow),
    pytest.param(["oracle.overlap=cells", "oracle.min_keypoints=8", "oracle.thresh_overlap=0.6"],
                 marks=pytest.mark.slow),
])
def test_fast_oracle_equals_direct(mug, overrides):
    mesh, r, W, _ = mug
    cfg = make_cfg(*SMALL, *overrides)
    p = oracle_of(cfg)
    res, extra = label_object(r, W, p, progress=False)
    slow = direct_oracle([r.view_points(v) for v in range(r.n_views)], W, r.codes, r.spec,
                         r.n_classes, list(range(r.n_classes, r.n_views)), p, cfg.oracle.reference)
    assert len(res.examples) == len(slow) > 0
    for e, s in zip(res.examples, slow):
        assert (e.label, e.initial_view, e.iteration) == (s["label"], s["initial"], s["iteration"])
        assert e.coverage_before == pytest.approx(s["before"], abs=1e-12)
        assert e.coverage_after == pytest.approx(s["after"], abs=1e-12)
        assert e.overlap == pytest.approx(s["overlap"], abs=1e-12)
        assert e.n_keypoints == s["n_kp"]
        from nbv.recon.grid import probabilities
        from nbv.shards import quantise

        np.testing.assert_array_equal(e.grid, quantise(probabilities(r.spec, s["logodds"])))


@pytest.fixture(scope="module")
def mug_fine(tmp_path_factory):
    """The mug at the Kinect's 640x480: several pixels fall in one 2 mm cell."""
    cfg = make_cfg("viewsphere.n_initial=2")
    mesh = load_mesh(resolve_object("025_mug", "ycb", None))
    arrays, _ = render_object(mesh, render_spec(cfg), "025_mug", progress=False)
    path = tmp_path_factory.mktemp("r") / "mug640.npz"
    save_npz(path, **arrays)
    from nbv.geometry.mesh import sample_surface

    return load_renders(path), sample_surface(mesh, 0.0025)


def test_points_and_cells_overlap_decide_differently_where_the_definitions_differ(mug_fine):
    """The two overlap definitions on one state: by points a cell weighs its pixels, so views
    whose overlap holds dense cells score higher; at a threshold between the two values the
    definitions accept different candidates, and each agrees with the direct reference."""
    from nbv.recon.label import view_cells
    from nbv.recon.truth import build_truth

    r, W = mug_fine
    out = {}
    for kind in ("points", "cells"):
        p = oracle_of(make_cfg(f"oracle.overlap={kind}", "oracle.reference=observable"))
        gt = build_truth(view_cells(r.view_points, r.n_views, p.leaf), W, r.n_classes, p)
        v0 = r.n_classes                                 # the first initial view as P_acu
        out[kind] = gt.candidates.overlap(gt.masks.near[v0])
        # the direct form: points of z' (snapped, with multiplicity) within gap of P_acu's cells
        from .direct_oracle import covered, downsize

        P = downsize(r.view_points(v0), p.leaf)
        for j in range(r.n_classes):
            z = r.view_points(j)
            z = (np.floor(z / p.leaf) + 0.5) * p.leaf if kind == "points" else downsize(z, p.leaf)
            want = covered(z, P, p.gap).mean() if len(z) else 0.0
            assert out[kind][j] == pytest.approx(want, abs=1e-12), (kind, j)
    assert not np.allclose(out["points"], out["cells"])
    j = int(np.argmax(np.abs(out["points"] - out["cells"])))
    thresh = (out["points"][j] + out["cells"][j]) / 2
    assert (out["points"][j] > thresh) != (out["cells"][j] > thresh)


def test_oracle_examples_follow_algorithm_1(mug):
    _, r, W, dropped = mug
    cfg = make_cfg(*SMALL)
    res, extra = label_object(r, W, oracle_of(cfg), progress=False)
    assert dropped == 0 and r.n_views == 14 + 8
    st = res.stats
    assert st["reconstructions"] == 8
    assert st["reached_s_cov"] + st["reached_max_iter"] + st["ended_no_candidate"] == 8
    by_start = {}
    for e in res.examples:
        by_start.setdefault(e.initial_view, []).append(e)
        assert e.gain > 0 and e.overlap > 0.5 and e.n_keypoints >= 3
        assert e.coverage_after == pytest.approx(e.coverage_before + e.gain)
        assert e.label not in e.visited       # a visited view gains nothing
    for seq in by_start.values():
        its = [e.iteration for e in seq]
        assert its == list(range(len(seq)))
        # the loop runs while the coverage before integrating v* is below S_cov
        assert all(e.coverage_before < float(cfg.oracle.s_cov) for e in seq[:-1])
        for a, b in zip(seq, seq[1:]):
            assert b.visited == a.visited + [a.label]
            assert b.coverage_before == pytest.approx(a.coverage_after)
    grids, fields, visited = shard_arrays(res, r.n_classes, r.initial_ids, 10)
    assert grids.dtype == np.uint8 and grids.shape[1:] == (32, 32, 32)
    assert set(np.unique(fields["initial_view"])) <= set(range(8))
    assert (visited[:, 0] >= 14).all()      # every sequence starts at an initial view (id 14 + k)


def test_no_candidate_ends_the_reconstruction(mug):
    _, r, W, _ = mug
    cfg = make_cfg(*SMALL, "oracle.min_keypoints=100000")
    res, _ = label_object(r, W, oracle_of(cfg), progress=False)
    assert res.examples == []
    assert res.stats["ended_no_candidate"] == 8
    assert res.stats["rejected_keypoints"] > 0


def test_exploration_rollouts_are_labelled_as_the_direct_oracle_decides(mug):
    """oracle.explore: Algorithm 1's own examples are unchanged, and every state of an
    exploration rollout carries the label the direct (KD-tree) oracle gives after the same
    views; the rollouts leave the oracle's path, run past S_cov and repeat with the seed."""
    _, r, W, _ = mug
    base, _ = label_object(r, W, oracle_of(make_cfg(*SMALL)), progress=False)
    cfg = make_cfg(*SMALL, "oracle.explore=2", "oracle.explore_follow=0.3")
    p = oracle_of(cfg)
    res, extra = label_object(r, W, p, progress=False)
    own = [e for e in res.examples if e.rollout == 0]
    assert [(e.label, e.initial_view, e.iteration) for e in own] == \
        [(e.label, e.initial_view, e.iteration) for e in base.examples]
    assert extra["variants"][extra["setting"]]["examples"] == len(own)
    ex = [e for e in res.examples if e.rollout > 0]
    assert {e.rollout for e in ex} == {1, 2} and res.stats["explore_examples"] == len(ex)
    # off the path: some state follows a view that is not the previous state's label
    prev = {(e.initial_view, e.rollout, e.iteration): e for e in ex}
    off = [e for e in ex if e.iteration > 0 and
           e.visited[-1] != prev[(e.initial_view, e.rollout, e.iteration - 1)].label]
    assert off and all(e.visited[-1] not in e.visited[:-1] for e in off)
    # past S_cov (explore_s_cov 1.0): states the paper's loop would not have reached
    assert max(e.coverage_before for e in ex) >= float(cfg.oracle.s_cov)
    check_states(ex, r, W, p, cfg.oracle.reference)
    again, _ = label_object(r, W, p, progress=False)
    assert [e.visited for e in again.examples] == [e.visited for e in res.examples]
    grids, fields, visited = shard_arrays(res, r.n_classes, r.initial_ids, 10)
    np.testing.assert_array_equal(fields["rollout"], [e.rollout for e in res.examples])
