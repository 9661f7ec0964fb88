"""Step 4, the dataset summary: examples per object, class histogram, coverage per iteration,
iterations per reconstruction (CSV and Markdown), and figures. The index the training reads is
:mod:`.index`'s (a job of its own, so that the training need not wait for these figures).

``python -m nbv.stages.summarize io.shards=[a.npz,b.npz] io.out=results/<preset>/dataset``

Shards of 0 examples are no data here: their objects are named under "Refused meshes" with the
reason of their sidecar, as the index names them.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from omegaconf import DictConfig

from .. import NUM_CLASSES, tracking
from ..app import clean_errors, hydra_app, need, to_dict
from ..figures import grid_panel, save
from ..io import NBVError, write_text
from ..shards import dequantise, no_dataset_error, no_example_objects, read_shard, refused_meshes

PAPER = {"examples": 15364, "objects": 14, "initial_views": 263,
         "iterations": "3 to 9 per reconstruction, mostly 3 to 5"}


def tables(shards) -> dict[str, pd.DataFrame]:
    per_obj, classes, cov_rows, iters = [], [], [], []
    for s in shards:
        st = s.meta["stats"]
        obj = s.meta["object"]
        path = s.fields["rollout"] == 0          # Algorithm 1's own path (no exploration)
        n_per_recon = np.bincount(s.fields["initial_view"][path], minlength=1)
        recon_lengths = n_per_recon[n_per_recon > 0]
        per_obj.append({"object": obj, "examples": s.n,
                        "exploration_examples": int((~path).sum()),
                        "reconstructions": st["reconstructions"],
                        "mean_iterations": round(float(recon_lengths.mean()) if len(recon_lengths) else 0, 3),
                        "ended_no_candidate": st["ended_no_candidate"],
                        "reached_s_cov": st["reached_s_cov"], "reached_max_iter": st["reached_max_iter"],
                        "rejected_overlap": st["rejected_overlap"],
                        "rejected_keypoints": st["rejected_keypoints"],
                        "observable_fraction": round(st["observable_fraction"], 4)})
        classes.append(pd.Series(np.bincount(s.labels, minlength=NUM_CLASSES), name=obj))
        for k, v in st["coverage_by_iteration"].items():
            cov_rows.append({"object": obj, "iteration": int(k), "mean_coverage": round(v, 4)})
        for L in recon_lengths:
            iters.append({"object": obj, "iterations": int(L)})
    per_object = pd.DataFrame(per_obj)
    total = per_object.drop(columns=["object"]).sum(numeric_only=True)
    total["mean_iterations"] = round((per_object["examples"] - per_object["exploration_examples"]).sum()
                                     / max(1, (pd.DataFrame(iters).shape[0])), 3)
    total["observable_fraction"] = round(per_object["observable_fraction"].mean(), 4)
    per_object = pd.concat([per_object, pd.DataFrame([{"object": "TOTAL", **total.to_dict()}])],
                           ignore_index=True)
    hist = pd.DataFrame(classes)
    hist.loc["TOTAL"] = hist.sum()
    hist.columns = [f"c{c}" for c in range(NUM_CLASSES)]
    hist.index.name = "object"
    cov = pd.DataFrame(cov_rows).pivot(index="object", columns="iteration", values="mean_coverage")
    cov.columns = [f"iter{c}" for c in cov.columns]
    it = pd.DataFrame(iters)
    it_hist = it.groupby("iterations").size().rename("reconstructions").reset_index()
    return {"examples_per_object": per_object, "class_histogram": hist.reset_index(),
            "coverage_per_iteration": cov.reset_index(), "iterations_histogram": it_hist,
            "labelling_settings": settings_table(shards)}


def settings_table(shards) -> pd.DataFrame:
    """The dataset under each overlap definition and reference (every shard labels its object
    under all three settings): examples, NBVs per reconstruction, and the share of
    reconstructions in the paper's 3-9 range; the labels the other overlap definition would give
    differently at the same states."""
    agg: dict[str, np.ndarray] = {}
    main = next((s.meta["stats"].get("setting") for s in shards), None)
    if main:
        agg[main] = np.zeros(0, np.int64)          # this dataset's own setting first
    for s in shards:
        for name, v in (s.meta["stats"].get("variants") or {}).items():
            h = np.asarray(v["length_histogram"], dtype=np.int64)
            a = agg.get(name, np.zeros(0, np.int64))
            n = max(len(a), len(h))
            agg[name] = np.pad(a, (0, n - len(a))) + np.pad(h, (0, n - len(h)))
    differ = sum(int(s.meta["stats"].get("labels_differ_under_other_overlap", 0)) for s in shards)
    rows = []
    for name, h in agg.items():
        lengths = np.arange(len(h))
        n_rec, n_ex = int(h.sum()), int((h * lengths).sum())
        rows.append({"setting": name + (" (this dataset)" if name == main else ""), "examples": n_ex,
                     "reconstructions": n_rec,
                     "mean_NBVs": round(n_ex / max(n_rec, 1), 3),
                     "share_3_to_9": round(float(h[3:10].sum()) / max(n_rec, 1), 3),
                     "lengths (count of reconstructions by NBVs)": ", ".join(
                         f"{L}: {int(c)}" for L, c in enumerate(h) if c),
                     "labels differing at the same states": differ if name == main else ""})
    return pd.DataFrame(rows)


def figures(shards, tabs, out: Path, n_grids: int = 4, preset: str = "") -> list[Path]:
    paths = []
    hist = tabs["class_histogram"].set_index("object").drop(index="TOTAL")
    fig, ax = plt.subplots(figsize=(8, 3.5))
    bottom = np.zeros(NUM_CLASSES)
    cmap = plt.get_cmap("tab20" if len(hist) > 10 else "tab10")
    for k, (obj, row) in enumerate(hist.iterrows()):
        ax.bar(range(NUM_CLASSES), row.values, bottom=bottom, label=obj, color=cmap(k % cmap.N))
        bottom += row.values
    ax.set_xlabel("NBV class (oracle label)")
    ax.set_ylabel("examples")
    ax.set_xticks(range(NUM_CLASSES))
    ax.set_title(f"Oracle labels per class, stacked by object ({preset} preset)")
    ax.legend(fontsize=6, ncol=2, title="object", title_fontsize=7, loc="upper left",
              bbox_to_anchor=(1.01, 1.0))
    save(fig, out / "class_histogram.png")
    paths.append(out / "class_histogram.png")
    it = tabs["iterations_histogram"]
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.bar(it["iterations"], it["reconstructions"])
    ax.set_xlabel("next-best views per reconstruction (examples it gives)")
    ax.set_ylabel("reconstructions")
    ax.set_title(f"Oracle reconstruction lengths ({preset} preset)", fontsize=9)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    save(fig, out / "iterations_histogram.png")
    paths.append(out / "iterations_histogram.png")
    grids, titles = [], []
    for s in shards:
        if len(grids) >= n_grids:
            break
        for i in range(min(1, s.n)):
            grids.append(dequantise(s.grids[i]))
            titles.append(f"{s.meta['object']} it{s.fields['iteration'][i]} -> v*={s.labels[i]}")
    if grids:
        grid_panel(grids[:n_grids], titles[:n_grids], out / "grids.png",
                   suptitle=f"First example of {min(n_grids, len(grids))} objects ({preset} "
                   "preset): the grid after the initial view, v* the oracle's label")
        paths.append(out / "grids.png")
    return paths


def markdown(tabs, n_total: int, n_objects: int, reference: str) -> str:
    lines = ["# Dataset summary", "",
             f"{n_total} examples from {n_objects} objects; coverage measured against the "
             f"**{reference}** surface W_obj. The paper: {PAPER['examples']} examples from "
             f"{PAPER['objects']} objects x {PAPER['initial_views']} initial views, "
             f"{PAPER['iterations']}.", ""]
    for name, df in tabs.items():
        lines += [f"## {name.replace('_', ' ').capitalize()}", "", df.to_markdown(index=False), ""]
        if name == "labelling_settings" and len(df):
            best = df.loc[df["share_3_to_9"].idxmax()]
            lines += [f"Closest to the paper's 3-9 NBVs per reconstruction: {best['setting']} "
                      f"({100 * best['share_3_to_9']:.0f} % of its reconstructions, mean "
                      f"{best['mean_NBVs']:.2f} NBVs). The first row's last column counts the "
                      "saved states at which the other overlap definition would choose another "
                      "view (docs/method.md explains the settings).", ""]
    lines += ["![class histogram](class_histogram.png)", "",
              "![iterations](iterations_histogram.png)", "", "![grids](grids.png)", ""]
    return "\n".join(lines)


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
        figs = figures(shards, tabs, out, preset=str(cfg.preset))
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
