"""Labelling one object: Algorithm 1 over every initial view of its render cache
(:mod:`.renders`), on its ground truth (:mod:`.truth`), and the result as shard arrays."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from tqdm import tqdm

from ..runtime import Timer
from .coverage import popcount
from .oracle import OracleParams, OracleResult, run_oracle
from .renders import Renders
from .truth import build_truth, view_cells, with_reference


def label_object(r: Renders, W: np.ndarray, p: OracleParams, timer: Timer | None = None,
                 progress: bool = True) -> tuple[OracleResult, dict]:
    """Algorithm 1 under ``p`` over every initial view of a render cache; (result, dataset
    statistics, with the labels under the other overlap definition and the other reference)."""
    t = timer or Timer()
    with t("snap"):
        cells = view_cells(r.view_points, r.n_views, p.leaf)
    reference = p.reference
    gt = build_truth(cells, W, r.n_classes, p, timer=t)
    other = replace(p, overlap="cells" if p.overlap == "points" else "points")
    alt = build_truth(cells, W, r.n_classes, other, reuse=gt)
    initial = list(range(r.n_classes, r.n_views))
    with t("oracle"):
        bar = tqdm(total=len(initial), desc="oracle", unit="recon", disable=not progress, mininterval=2.0)
        res = run_oracle(gt.inputs(r.codes, r.spec), initial, p, progress=bar, alt=alt.candidates)
        bar.close()
    with t("variants"):
        # the same object labelled under the other overlap definition and the other reference
        whole = "whole" if reference == "observable" else "observable"
        gt_w = with_reference(gt, whole)
        # the variants are compared on Algorithm 1's path alone (sequence_lengths counts rollout
        # 0), so their exploration rollouts, which the path does not depend on, are not run
        path_only, other = replace(p, explore=0), replace(other, explore=0)
        setting = f"overlap={p.overlap}, reference={reference}"
        variants = {
            setting: res,
            f"overlap={other.overlap}, reference={reference}": run_oracle(
                alt.inputs(r.codes, r.spec), initial, other),
            f"overlap={p.overlap}, reference={whole}": run_oracle(
                gt_w.inputs(r.codes, r.spec), initial, path_only)}
    extra = {"observable_fraction": gt.observable_fraction,
             "union_cells": int(len(gt.masks.union_cells)), "reference_points": gt.n_ref,
             "surface_points": int(gt.masks.n_ref),
             "keypoints_per_class_view": popcount(gt.candidates.kp, axis=1).tolist(),
             "labels_differ_under_other_overlap": res.stats["alt_disagree"], "setting": setting,
             "variants": {k: sequence_lengths(v) for k, v in variants.items()}}
    return res, extra


def sequence_lengths(res: OracleResult) -> dict:
    """Examples and the histogram of examples per reconstruction (its number of NBVs)."""
    per = {}
    for e in res.examples:
        if e.rollout == 0:
            per[e.initial_view] = per.get(e.initial_view, 0) + 1
    n = list(per.values()) + [0] * (res.stats["reconstructions"] - len(per))
    hist = np.bincount(np.asarray(n, dtype=np.int64), minlength=1).tolist() if n else [0]
    return {"examples": sum(e.rollout == 0 for e in res.examples), "reconstructions": res.stats["reconstructions"],
            "length_histogram": hist}


def shard_arrays(res: OracleResult, n_classes: int, initial_ids: np.ndarray, max_iter: int,
                 resolution: int = 32):
    """The shard arrays (grids, fields, visited) of an oracle result; with no example, arrays of
    length 0 (grids (0, R, R, R) of ``resolution``, the object's grid.resolution)."""
    ex = res.examples
    grids = np.stack([e.grid for e in ex]) if ex else np.zeros((0,) + (int(resolution),) * 3, np.uint8)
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
        "rollout": [e.rollout for e in ex],
        **{k: np.stack([getattr(e, k) for e in ex]) if ex else np.zeros((0, n_classes))
           for k in ("class_gain", "class_overlap", "class_keypoints", "class_valid")},
    }
    if ex and ex[0].class_value is not None:      # oracle.teacher: the teacher's values
        fields["class_value"] = np.stack([e.class_value for e in ex])
    return grids, fields, visited
