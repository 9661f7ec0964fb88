"""One setting of ``paper_targets.py`` over its seeds: how many of the six §6 coverage cells each
seed meets, each cell's range and mean over the seeds, and whether the mean meets it.

    .venv/bin/python benchmarks/paper_seeds.py --name poses5f_covsel \\
        --tag 'poses5f_nbvnet_soft_all_ema_covsel_seed{seed}' --seeds 0 1 2 3

Reads ``benchmarks/results/paper_targets_<tag>.md`` (and ``..._e<N>.md`` with ``--episodes N``)
for every seed, trains and evaluates nothing, and writes
``benchmarks/results/paper_seeds_<name>[_e<N>].md`` (``--out``: another folder, for both). A cell is met within 1 point of
``unknown_voxels`` and 3 of the oracle (:func:`nbv.tables.target_cells`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import record  # noqa: E402
from record import Log, add_out  # noqa: E402

from nbv.tables import target_cells  # noqa: E402

OBJECTS = ("006_mustard_bottle", "035_power_drill", "038_padlock")
STEPS = (3, 5)


def figures_of(path: Path) -> dict:
    """The JSON figures block of a ``record.write`` result file."""
    if not path.is_file():
        raise SystemExit(f"{path}: missing; run benchmarks/paper_targets.py for that tag first")
    return record.read(path)


def planners_of(fig: dict, obj: str) -> dict:
    """The coverage figures of one object in the form of an evaluation summary's planners."""
    return {p: {"budget": {f"coverage_at_{n}": per[obj][str(n)] for n in STEPS}}
            for p, per in fig["coverage"].items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--name", required=True, help="names the result file")
    ap.add_argument("--tag", required=True, help="paper_targets tag with {seed} in it")
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--episodes", type=int, default=None, help="read the --episodes N results")
    add_out(ap)
    a = ap.parse_args()
    if "{seed}" not in a.tag:
        raise SystemExit(f"--tag {a.tag!r}: needs {{seed}} where the seed goes")
    sfx = f"_e{a.episodes}" if a.episodes else ""
    log = Log()
    figs = {s: figures_of(a.out / f"paper_targets_{a.tag.format(seed=s)}{sfx}.md") for s in a.seeds}
    model = {f["model"] for f in figs.values()}
    if len(model) != 1:
        raise SystemExit(f"the seeds' results are of different networks: {sorted(model)}")
    model = model.pop()
    log.say(f"{a.tag} over seeds {a.seeds}, {model}, "
            f"{a.episodes or 10} episodes per held-out object (coverage %, fixed budget)")
    per_seed, cells = {}, {}
    for s, f in figs.items():
        met = 0
        for o in OBJECTS:
            for c in target_cells(planners_of(f, o), model, STEPS):
                met += c["met"]
                cells.setdefault((o, c["views"]), []).append(c)
        per_seed[s] = {"cells_met": met, "chosen_epoch": f.get("chosen_epoch"),
                       "top_class_share": max(f["top_class_share"].values())}
        log.say(f"seed {s}: {met} of 6 cells met (chosen epoch {f.get('chosen_epoch')}; largest "
                f"top-class share {100 * per_seed[s]['top_class_share']:.0f} %)")
    log.say("| object | views | range over seeds | mean | unknown_voxels | oracle | seeds met | "
            "mean met |")
    log.say("|---|---|---|---|---|---|---|---|")
    summary, mean_met = [], 0
    for (o, n), cs in cells.items():
        v = np.array([c["coverage"] for c in cs])
        uv, orc = cs[0]["unknown_voxels"], cs[0]["oracle"]
        if any(c["unknown_voxels"] != uv or c["oracle"] != orc for c in cs):
            raise SystemExit(f"{o} after {n}: the seeds were compared with different baselines")
        at = {"budget": {f"coverage_at_{n}": float(v.mean())}}
        ok = target_cells({model: at, "unknown_voxels": {"budget": {f"coverage_at_{n}": uv}},
                           "oracle": {"budget": {f"coverage_at_{n}": orc}}}, model, (n,))[0]["met"]
        mean_met += ok
        summary.append({"object": o, "views": n, "min": float(v.min()), "max": float(v.max()),
                        "mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                        "unknown_voxels": uv, "oracle": orc,
                        "seeds_met": int(sum(c["met"] for c in cs)), "mean_met": ok})
        log.say(f"| {o} | {n} | {v.min():.2f}–{v.max():.2f} | {v.mean():.2f} | {uv:.2f} | "
                f"{orc:.2f} | {summary[-1]['seeds_met']} of {len(cs)} | {'yes' if ok else 'no'} |")
    all6 = sum(p["cells_met"] == 6 for p in per_seed.values())
    log.say(f"{all6} of {len(per_seed)} seeds meet all six cells; the seeds' mean meets "
            f"{mean_met} of 6")
    out = log.write(f"paper_seeds_{a.name}{sfx}",
                    {"tag": a.tag, "seeds": a.seeds, "model": model, "episodes": a.episodes or 10,
                     "per_seed": {str(k): v for k, v in per_seed.items()}, "cells": summary,
                     "seeds_all_six": all6, "mean_cells_met": mean_met}, a.out)
    print(out)


if __name__ == "__main__":
    main()
