"""A slow, direct implementation of Algorithm 1 for the tests: real point clouds and KD-trees.

P_acu is the actual union of the visited perceptions' points, passed through the density filter
(points snapped to lattice-cell centres, one per cell) after every integration, exactly as the
paper's loop reads; coverage, overlap and the keypoints inside the overlap are answered by
scipy KD-tree queries on those clouds. Nothing here uses the bit masks of nbv.coverage.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from nbv.recon.grid import integrate
from nbv.recon.oracle import OracleParams, iss_keypoint_cells


def downsize(points: np.ndarray, leaf: float) -> np.ndarray:
    cells = np.unique(np.floor(points / leaf).astype(np.int64), axis=0)
    return (cells + 0.5) * leaf


def covered(reference: np.ndarray, cloud: np.ndarray, gap: float) -> np.ndarray:
    if len(cloud) == 0:
        return np.zeros(len(reference), dtype=bool)
    d, _ = cKDTree(cloud).query(reference, k=1, distance_upper_bound=gap + 1e-12)
    return d <= gap


def direct_oracle(view_points: list[np.ndarray], W: np.ndarray, codes: np.ndarray, spec,
                  n_classes: int, initial: list[int], p: OracleParams, reference: str = "observable",
                  sequences: list[list[int]] | None = None):
    """Labels and per-example values of Algorithm 1, computed the slow way; with ``sequences``
    (lists of view rows), instead the oracle's decision after each of them (None where no
    candidate qualifies)."""
    filtered = [downsize(z, p.leaf) for z in view_points]
    if reference == "observable":
        ref_mask = np.zeros(len(W), dtype=bool)
        for z in filtered:
            ref_mask |= covered(W, z, p.gap)
        ref = W[ref_mask]
    else:
        ref = W
    snapped = [(np.floor(z / p.leaf) + 0.5) * p.leaf for z in view_points[:n_classes]]
    kp = []
    for j in range(n_classes):
        cells = np.floor(filtered[j] / p.leaf).astype(np.int64)
        kp.append((iss_keypoint_cells(cells, p) + 0.5) * p.leaf)
    def cov_count(cloud):
        return int(covered(ref, cloud, p.gap).sum())

    def decide(P):
        """Algorithm 1's choice at P_acu = P: (class, overlap, keypoints, gain) or None."""
        c_now = cov_count(P)
        best, dmax = None, 0
        for j in range(n_classes):
            # overlap: every point of z' at its cell's centre (points) or one per cell (cells)
            z = snapped[j] if p.overlap == "points" else filtered[j]
            inside = covered(z, P, p.gap)
            overlap = inside.sum() / len(z) if len(z) else 0.0
            if overlap > p.thresh_overlap:
                n_kp = int(covered(kp[j], P, p.gap).sum()) if len(kp[j]) else 0
                if n_kp >= p.min_keypoints:
                    delta = cov_count(np.concatenate([P, z])) - c_now
                    if delta > dmax:
                        best, dmax = (j, overlap, n_kp), delta
        return c_now, best, dmax

    def example(seq, c_now, best, dmax, v0, it):
        grid = integrate(spec, [codes[s] for s in seq])
        return dict(label=best[0], initial=v0, iteration=it, before=c_now / len(ref),
                    after=(c_now + dmax) / len(ref), overlap=best[1], n_kp=best[2], logodds=grid)

    if sequences is not None:
        # the oracle's decision after visiting each given sequence of views (in that order)
        out = []
        for seq in sequences:
            P = np.zeros((0, 3))
            for v in seq:
                P = downsize(np.concatenate([P, view_points[v]]), p.leaf)
            c_now, best, dmax = decide(P)
            out.append(None if best is None else example(list(seq), c_now, best, dmax, seq[0],
                                                         len(seq) - 1))
        return out
    out = []
    for v0 in initial:
        P = np.zeros((0, 3))
        v, it, seq = v0, 0, []
        while cov_count(P) < p.s_cov * len(ref) and it < p.max_iter:
            P = downsize(np.concatenate([P, view_points[v]]), p.leaf)
            seq.append(v)
            c_now, best, dmax = decide(P)
            if best is None:
                break
            out.append(example(seq, c_now, best, dmax, v0, it))
            it += 1
            v = best[0]
    return out


def check_states(examples, r, W, p: OracleParams, reference: str, n: int = 12) -> list:
    """About ``n`` of ``examples`` (states after the views in each one's ``visited``) against
    the direct oracle after the same views: label, iteration, coverages, overlap and grid.
    Returns the examples checked."""
    import pytest

    from nbv.recon.grid import probabilities
    from nbv.shards import quantise

    pick = examples[:: max(1, len(examples) // n)]
    slow = direct_oracle([r.view_points(v) for v in range(r.n_views)], W, r.codes, r.spec,
                         r.n_classes, [], p, reference, sequences=[e.visited for e in pick])
    for e, s in zip(pick, slow):
        assert s is not None
        assert (e.label, e.iteration) == (s["label"], s["iteration"])
        assert e.coverage_before == pytest.approx(s["before"], abs=1e-12)
        assert e.coverage_after == pytest.approx(s["after"], abs=1e-12)
        assert e.overlap == pytest.approx(s["overlap"], abs=1e-12)
        np.testing.assert_array_equal(e.grid, quantise(probabilities(r.spec, s["logodds"])))
    return pick
