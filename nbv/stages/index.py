"""Step 4, the dataset index: the shards the training reads, with their checksums and example
counts, and the meshes a user's folder refused. A shard of 0 examples (an object whose oracle
labelled none) is left out and its object named under ``refused_meshes`` with the reason its
sidecar gives; every shard empty is an error naming each object.

``python -m nbv.stages.index io.shards=[a.npz,b.npz] io.out=results/<preset>/dataset``

Reads only the shards' JSON sidecars, so the training can start while :mod:`.summarize` draws
the dataset's tables and figures. Its run is journalled like the per-object jobs' (no MLflow
import; :func:`nbv.journal.flush_journal`).
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from .. import tracking
from ..app import clean_errors, hydra_app, need, to_dict
from ..io import NBVError
from ..shards import refused_meshes, write_index


@clean_errors
def run(cfg: DictConfig) -> dict:
    out = Path(need(cfg, "io.out"))
    shard_paths = [Path(p) for p in need(cfg, "io.shards")]
    if not shard_paths:
        raise NBVError("io.shards: no shards to index")
    with tracking.job_run("dataset_index", cfg.preset, to_dict(cfg), enabled=cfg.tracking,
                          journal=True) as run_:
        refused = refused_meshes(cfg.io.get("screen"))
        idx = write_index(out / "index.json", shard_paths, {
            "preset": cfg.preset, "reference": cfg.oracle.reference,
            **({"refused_meshes": refused} if refused is not None else {})})
        if run_:
            run_.metrics({"examples": idx["n_examples"], "objects": len(idx["shards"])})
            run_.artifact(out / "index.json", "dataset")
    return idx


@hydra_app
def main(cfg: DictConfig) -> None:
    idx = run(cfg)
    print(f"dataset index: {idx['n_examples']} examples in {len(idx['shards'])} shards")
    for name, why in (idx.get("refused_meshes") or {}).items():
        print(f"  left out {name}: {why}")


if __name__ == "__main__":
    main()
