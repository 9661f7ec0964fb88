"""Stage ``label_oracle``: label an object with the oracle (Algorithm 1) and write its shard.

An object whose every reconstruction ends before a next-best view gets a shard of 0 examples
whose sidecar says why (``reason``); the job succeeds, and the dataset index and summary leave
the object out and name it with the refused meshes.

``python -m nbv.stages.label object=NAME io.renders=... io.surface=... io.out=results/<preset>/shards/NAME.npz``
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from .. import tracking
from ..app import Timer, clean_errors, hydra_app, need, to_dict
from ..io import load_npz
from ..recon.label import label_object, shard_arrays
from ..recon.oracle import OracleParams
from ..recon.renders import load_renders
from ..shards import write_shard
from ..checks import check_data_config
from ..specs import plain


@clean_errors
def run(cfg: DictConfig) -> dict:
    name = need(cfg, "object")
    out = Path(need(cfg, "io.out"))
    check_data_config(cfg)
    t = Timer()
    with tracking.job_run("label", cfg.preset, to_dict(cfg), {"object": name},
                          enabled=cfg.tracking, journal=True) as run_:
        with t("load"):
            r = load_renders(need(cfg, "io.renders"))
            W = load_npz(need(cfg, "io.surface"), what="surface sample")["points"]
        p = OracleParams.from_config(plain(cfg.oracle))
        res, extra = label_object(r, W, p, timer=t)
        grids, fields, visited = shard_arrays(res, r.n_classes, r.initial_ids, p.max_iter,
                                              resolution=int(r.spec.resolution))
        reason = no_example_reason(res.stats, len(r.initial_ids), cfg) if len(grids) == 0 else None
        cov_it = {str(k): float(np.mean(v)) for k, v in sorted(res.coverage_by_iteration.items())}
        meta = {"object": name, "reference": cfg.oracle.reference, "grid_origin": list(r.spec.origin),
                "voxel_size": r.spec.voxel_size, "n_initial_views": int(len(r.initial_ids)),
                "stats": {**res.stats, **extra, "coverage_by_iteration": cov_it,
                          "seconds": {k: round(v, 4) for k, v in t.seconds.items()}}}
        if reason:
            # a shard of 0 examples that says why: the index and the summary leave the object out
            # of the dataset and name it with the refused meshes (the other objects go on)
            meta["reason"] = reason
            print(f"nbv warning: object {name}: {reason}; its shard holds 0 examples and the "
                  "dataset leaves it out", file=sys.stderr, flush=True)
        with t("write"):
            side = write_shard(out, grids, fields, visited, meta)
        if run_:
            run_.metrics({"examples": side["n_examples"], **{k: v for k, v in res.stats.items()},
                          "observable_fraction": extra["observable_fraction"],
                          **{f"seconds_{k}": v for k, v in t.seconds.items()}})
            run_.file_ref("shard", out)
            run_.artifact(out.with_suffix(".json"))
    return side


def no_example_reason(stats: dict, n_initial: int, cfg: DictConfig) -> str:
    """Why an object gave no example: what ended its reconstructions, under which options."""
    o = cfg.oracle
    return (f"the oracle labelled no example: every one of its {n_initial} reconstructions ended "
            f"before a next-best view ({stats.get('ended_no_candidate', 0)} with no valid "
            f"candidate: of {stats.get('candidates_evaluated', 0)} candidates, "
            f"{stats.get('rejected_overlap', 0)} failed thresh_overlap, "
            f"{stats.get('rejected_keypoints', 0)} min_keypoints, {stats.get('rejected_no_gain', 0)} "
            f"gained nothing; {stats.get('reached_s_cov', 0)} covered s_cov at once) under "
            f"oracle.max_iter={o.max_iter}, s_cov={o.s_cov}, thresh_overlap={o.thresh_overlap}, "
            f"min_keypoints={o.min_keypoints}; relax these options or leave the object out")


@hydra_app
def main(cfg: DictConfig) -> None:
    side = run(cfg)
    st = side["stats"]
    print(f"labelled {side['object']}: {side['n_examples']} examples from {st['reconstructions']} "
          f"reconstructions ({st['ended_no_candidate']} ended with no valid candidate)")


if __name__ == "__main__":
    main()
