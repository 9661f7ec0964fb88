"""Labelling one object: Algorithm 1 over every initial view of its render cache
(:mod:`.renders`), on its ground truth (:mod:`.truth`), and the result as shard arrays."""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from ..app import Timer
from .coverage import popcount
from .oracle import OracleParams, OracleResult, run_oracle
from .renders import Renders
from .truth import build_truth, view_cells


def label_object(r: Renders, W: np.ndarray, cfg, timer: Timer | None = None,
                 progress: bool = True) -> tuple[OracleResult, dict]:
    """Algorithm 1 over every initial view of a render cache; (result, dataset statistics)."""
    t = timer or Timer()
    p = OracleParams.from_cfg(cfg.oracle)
    with t("snap"):
        cells = view_cells(r.view_points, r.n_views, p.leaf)
    gt = build_truth(cells, W, r.n_classes, p, str(cfg.oracle.reference), timer=t)
    initial = list(range(r.n_classes, r.n_views))
    with t("oracle"):
        bar = tqdm(total=len(initial), desc="oracle", unit="recon", disable=not progress, mininterval=2.0)
        res = run_oracle(gt.masks, gt.ref, r.codes, r.spec, gt.candidates, initial, p, progress=bar)
        bar.close()
    extra = {"observable_fraction": gt.observable_fraction,
             "union_cells": int(len(gt.masks.union_cells)), "reference_points": gt.n_ref,
             "surface_points": int(gt.masks.n_ref),
             "keypoints_per_class_view": popcount(gt.candidates.kp, axis=1).tolist()}
    return res, extra


def shard_arrays(res: OracleResult, n_classes: int, initial_ids: np.ndarray, max_iter: int):
    ex = res.examples
    grids = np.stack([e.grid for e in ex]) if ex else np.zeros((0, 32, 32, 32), np.uint8)
    visited = np.full((len(ex), max_iter), -1, dtype=np.int16)
    for i, e in enumerate(ex):
        # view ids: class c -> c; initial row n_classes + k -> 14 + initial_ids[k]
        ids = [v if v < n_classes else n_classes + int(initial_ids[v - n_classes]) for v in e.visited]
        visited[i, :len(ids)] = ids
    fields = {
        "labels": [e.label for e in ex],
        "initial_view": [int(initial_ids[e.initial_view - n_classes]) for e in ex],
        "iteration": [e.iteration for e in ex],
        "coverage_before": [e.coverage_before for e in ex],
        "coverage_after": [e.coverage_after for e in ex],
        "gain": [e.gain for e in ex], "overlap": [e.overlap for e in ex],
        "n_keypoints": [e.n_keypoints for e in ex],
    }
    return grids, fields, visited
