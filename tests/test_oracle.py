"""The fast oracle (bit masks) picks the same labels as a direct KD-tree implementation."""

import numpy as np
import pytest

from nbv.recon.label import label_object, shard_arrays
from nbv.geometry.mesh import load_mesh, resolve_object
from nbv.recon.oracle import OracleParams
from nbv.recon.renders import load_renders, render_object
from nbv.io import save_npz

from .conftest import make_cfg
from .direct_oracle import direct_oracle

SMALL = ["sensor.width=160", "sensor.height=120", "sensor.fx=131.25", "sensor.fy=131.25",
         "viewsphere.n_initial=8"]


@pytest.fixture(scope="module")
def mug(tmp_path_factory):
    cfg = make_cfg(*SMALL)
    mesh = load_mesh(resolve_object("025_mug", "ycb", None))
    arrays, dropped = render_object(mesh, cfg, "025_mug", progress=False)
    path = tmp_path_factory.mktemp("r") / "mug.npz"
    save_npz(path, **arrays)
    from nbv.geometry.mesh import sample_surface

    return mesh, load_renders(path), sample_surface(mesh, 0.0025), dropped


@pytest.mark.parametrize("overrides", [
    [],
    ["oracle.reference=whole"],
    ["oracle.min_keypoints=8", "oracle.thresh_overlap=0.6"],   # constraints that bind
    ["oracle.s_cov=0.95", "oracle.max_iter=4"],
])
def test_fast_oracle_equals_direct(mug, overrides):
    mesh, r, W, _ = mug
    cfg = make_cfg(*SMALL, *overrides)
    res, extra = label_object(r, W, cfg, progress=False)
    p = OracleParams.from_cfg(cfg.oracle)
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


def test_oracle_examples_follow_algorithm_1(mug):
    _, r, W, dropped = mug
    cfg = make_cfg(*SMALL)
    res, extra = label_object(r, W, cfg, progress=False)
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
        assert all(e.coverage_before < 0.8 for e in seq[:-1])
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
    res, _ = label_object(r, W, cfg, progress=False)
    assert res.examples == []
    assert res.stats["ended_no_candidate"] == 8
    assert res.stats["rejected_keypoints"] > 0
