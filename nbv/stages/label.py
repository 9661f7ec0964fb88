"""Stage ``label_oracle``: label an object with the oracle (Algorithm 1) and write its shard.

``python -m nbv.stages.label object=NAME io.renders=... io.surface=... io.out=results/<preset>/shards/NAME.npz``
"""

from __future__ import annotations

from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig
from tqdm import tqdm

from .. import tracking
from ..app import Timer, clean_errors, need, to_dict
from ..io import load_npz
from ..recon.coverage import popcount
from ..recon.oracle import OracleParams, OracleResult, run_oracle
from ..recon.renders import Renders, load_renders
from ..recon.truth import build_truth, view_cells
from ..shards import write_shard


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


@clean_errors
def run(cfg: DictConfig) -> dict:
    name = need(cfg, "object")
    out = Path(need(cfg, "io.out"))
    t = Timer()
    with tracking.job_run("label", cfg.preset, to_dict(cfg), {"object": name},
                          enabled=cfg.tracking) as run_:
        with t("load"):
            r = load_renders(need(cfg, "io.renders"))
            W = load_npz(need(cfg, "io.surface"), what="surface sample")["points"]
        res, extra = label_object(r, W, cfg, timer=t)
        grids, fields, visited = shard_arrays(res, r.n_classes, r.initial_ids, int(cfg.oracle.max_iter))
        cov_it = {str(k): float(np.mean(v)) for k, v in sorted(res.coverage_by_iteration.items())}
        meta = {"object": name, "reference": cfg.oracle.reference, "grid_origin": list(r.spec.origin),
                "voxel_size": r.spec.voxel_size, "n_initial_views": int(len(r.initial_ids)),
                "stats": {**res.stats, **extra, "coverage_by_iteration": cov_it,
                          "seconds": {k: round(v, 4) for k, v in t.seconds.items()}}}
        with t("write"):
            side = write_shard(out, grids, fields, visited, meta)
        if run_:
            run_.metrics({"examples": side["n_examples"], **{k: v for k, v in res.stats.items()},
                          "observable_fraction": extra["observable_fraction"],
                          **{f"seconds_{k}": v for k, v in t.seconds.items()}})
            run_.file_ref("shard", out)
            run_.artifact(out.with_suffix(".json"))
    return side


@hydra.main(version_base="1.3", config_path="../../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    side = run(cfg)
    st = side["stats"]
    print(f"labelled {side['object']}: {side['n_examples']} examples from {st['reconstructions']} "
          f"reconstructions ({st['ended_no_candidate']} ended with no valid candidate)")


if __name__ == "__main__":
    main()
