"""How often the quick preset's NBV-Net plans as well as ``random`` on the held-out objects,
over training seeds: the default run's two criteria measured on many networks instead of one.

    bash scripts/run.sh                                         # first: the default DAG
    .venv/bin/python benchmarks/quick_seeds.py --seeds 0 1 2 3
    .venv/bin/python benchmarks/quick_seeds.py --seeds 0 1 2 3 --tag pytorch_fc_init model.fc_init=default

For each seed: ``python -m nbv.stages.train experiment=quick model=nbvnet seed=S [overrides]`` on
the default run's dataset (``results/quick/dataset``), then ``python -m nbv.stages.evaluate`` with
NBV-Net alone on the three held-out objects, with the default run's episodes (same initial poses).
``random``'s coverage comes from the default run's own evaluation (``results/quick/eval``). A seed
passes when, on every held-out object, NBV-Net's mean coverage after 3 next-best views (fixed
budget) is at least random's and at most half of its first choices go to one class.

Two jobs run at a time with one thread each (``--jobs``). With the kernels on, NBV-Net trains
the same weights on one thread as on the DAG's two (every kernel of its step sums in a fixed
order: ``tests/test_kernels.py``), so seed 0 here is the DAG's network; other networks, or the
kernels off, sum in a thread-dependent order and seed 0 is then one more sample. Everything goes to ``--work`` (default ``results/quick_seeds/<tag>``);
a seed whose evaluation summaries exist is not run again. The table goes to
``benchmarks/results/quick_seeds_<tag>.md`` (:mod:`record`; ``--out``: another folder).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from record import REPO, Log, add_out, run_logged as run  # noqa: E402

OBJECTS = ("006_mustard_bottle", "035_power_drill", "038_padlock")


def one_seed(seed: int, work: Path, overrides: list[str], results: Path,
             model: str = "nbvnet") -> dict:
    out = work / f"seed{seed}"
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    t0 = time.perf_counter()
    if not all((out / "eval" / o / "summary.json").is_file() for o in OBJECTS):
        run([py, "-m", "nbv.stages.train", "experiment=quick", f"model={model}",
             f"io.index={results}/dataset/index.json", f"io.out={out}/train", "train.threads=1",
             "train.progress=false", "train.log_model=false", "tracking=false", f"seed={seed}",
             *overrides], out / "train.log")
        for o in OBJECTS:
            run([py, "-m", "nbv.stages.evaluate", "experiment=quick", f"object='{o}'",
                 f"io.mesh={results}/objects/{o}/mesh.ply",
                 f"io.surface={results}/objects/{o}/surface.npz", f"io.out={out}/eval/{o}",
                 f"++eval.models.{model}={out}/train/best.pt", f"eval.planners=[{model}]",
                 "eval.threads=1", "eval.save_grids=false", "eval.progress=false",
                 "tracking=false", *overrides], out / f"eval_{o}.log")
    m = json.loads((out / "train" / "metrics.json").read_text())
    row = {"seed": seed, "epoch": m["best"]["epoch"], "val_gain": m["best"].get("val_gain"),
           "seconds": round(time.perf_counter() - t0, 1), "objects": {}}
    for o in OBJECTS:
        s = json.loads((out / "eval" / o / "summary.json").read_text())["planners"][model]
        row["objects"][o] = {"coverage_at_3": s["budget"]["coverage_at_3"],
                             "top_class_share": s["choices"]["budget"]["top_class_share"]}
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--tag", default="default", help="names the work folder and the result file")
    ap.add_argument("--results", default="results/quick", help="the default DAG's results folder")
    ap.add_argument("--work", default=None)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--model", default="nbvnet", help="the network to train (conf/model/<name>)")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides for training and evaluation")
    add_out(ap)
    a = ap.parse_args()
    results = Path(a.results)
    random = {}
    for o in OBJECTS:
        f = REPO / results / "eval" / o / "summary.json"
        if not f.is_file():
            raise SystemExit(f"{f}: missing; run the default DAG first (bash scripts/run.sh)")
        random[o] = json.loads(f.read_text())["planners"]["random"]["budget"]["coverage_at_3"]
    work = Path(a.work or f"results/quick_seeds/{a.tag}")
    log = Log()
    log.say(f"quick preset, {a.model}, overrides: {' '.join(a.overrides) or '(none)'}; "
            f"seeds {a.seeds}, {a.jobs} jobs of one thread")
    with ThreadPoolExecutor(a.jobs) as ex:
        rows = list(ex.map(lambda s: one_seed(s, work, a.overrides, results, a.model),
                            a.seeds))
    head = "| seed | epoch | val gain | " + " | ".join(
        f"{o} after 3 (%) / top class (%)" for o in OBJECTS) + " | both criteria |"
    log.say(head)
    log.say("|" + "---|" * (4 + len(OBJECTS)))
    log.say("| random | | | " + " | ".join(f"{random[o]:.1f} / –" for o in OBJECTS) + " | |")
    passed = 0
    for r in rows:
        ok = all(r["objects"][o]["coverage_at_3"] >= random[o]
                 and r["objects"][o]["top_class_share"] <= 0.5 for o in OBJECTS)
        r["pass"] = ok
        passed += ok
        log.say(f"| {r['seed']} | {r['epoch']} | {r['val_gain']:.3f} | " + " | ".join(
            f"{r['objects'][o]['coverage_at_3']:.1f} / {100 * r['objects'][o]['top_class_share']:.0f}"
            for o in OBJECTS) + f" | {'yes' if ok else 'no'} |")
    log.say(f"{passed} of {len(rows)} seeds meet both criteria on all three objects")
    path = log.write(f"quick_seeds_{a.tag}", {"model": a.model, "overrides": a.overrides, "random": random,
                                              "rows": rows, "passed": passed}, a.out)
    print(path)


if __name__ == "__main__":
    main()
