"""Step 4, the dataset summary: examples per object, class histogram, coverage per iteration,
iterations per reconstruction (CSV and Markdown), and figures. The index the training reads is
:mod:`.index`'s (a job of its own, so that the training need not wait for these figures).

``python -m nbv.stages.summarize io.shards=[a.npz,b.npz] io.out=results/<preset>/dataset``

Shards of 0 examples are no data here: their objects are named under "Refused meshes" with the
reason of their sidecar, as the index names them.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from .. import tracking
from ..app import clean_errors, hydra_app, need, to_dict
from ..dataset_tables import markdown, tables
from ..figures import dataset_figures
from ..io import NBVError, write_text
from ..shards import no_dataset_error, no_example_objects, read_shard, refused_meshes

@clean_errors
def run(cfg: DictConfig) -> dict:
    out = Path(need(cfg, "io.out"))
    shard_paths = [Path(p) for p in need(cfg, "io.shards")]
    if not shard_paths:
        raise NBVError("io.shards: no shards to summarise")
    with tracking.job_run("dataset_summary", cfg.preset, to_dict(cfg), enabled=cfg.tracking,
                          journal=True) as run_:
        read = [read_shard(p, resolution=int(cfg.grid.resolution)) for p in shard_paths]
        # a shard of 0 examples is no data: its object is named with the refused meshes
        shards = [s for s in read if s.n]
        empty = no_example_objects([s.meta for s in read])
        if not shards:
            raise no_dataset_error(empty)
        tabs = tables(shards)
        n_total = sum(s.n for s in shards)
        for name, df in tabs.items():
            write_text(out / f"{name}.csv", df.to_csv(index=False))
            write_text(out / f"{name}.md", df.to_markdown(index=False) + "\n")
        figs = dataset_figures(shards, tabs, out, preset=str(cfg.preset))
        screened = refused_meshes(cfg.io.get("screen"))
        refused = {**(screened or {}), **empty}
        text = markdown(tabs, n_total, len(shards), cfg.oracle.reference)
        if refused:
            whose = "meshes of the folder" if screened is not None else "objects"
            text += f"\n## Refused meshes\n\nThese {whose} are not in the dataset:\n\n" + \
                "\n".join(f"- `{n}`: {why}" for n, why in sorted(refused.items())) + "\n"
        write_text(out / "summary.md", text)
        if run_:
            run_.metrics({"examples": n_total, "objects": len(shards)})
            for f in [*(out / f"{n}.csv" for n in tabs), out / "summary.md", *figs]:
                run_.artifact(f, "dataset")
    return {"n_examples": n_total, "objects": len(shards)}


@hydra_app
def main(cfg: DictConfig) -> None:
    s = run(cfg)
    print(f"dataset summary: {s['n_examples']} examples from {s['objects']} objects")


if __name__ == "__main__":
    main()
