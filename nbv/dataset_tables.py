"""The dataset's tables (step 4, :mod:`nbv.stages.summarize`): examples per object, the class
histogram, coverage per iteration, reconstruction lengths, the labelling settings compared, and
the summary page that holds them. Pure functions of the shards (:class:`nbv.shards.Shard`) to
pandas frames and Markdown."""

from __future__ import annotations

import numpy as np
import pandas as pd

from . import NUM_CLASSES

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
