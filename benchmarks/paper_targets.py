"""A network trained on the paper data against the coverage targets of issue §6: within 1 point of
``unknown_voxels`` and 3 of the oracle after 3 and after 5 next-best views (fixed budget) on every
held-out object.

    bash scripts/run.sh results/paper/dataset/index.json      # first: the paper data stages
    .venv/bin/python benchmarks/paper_targets.py --tag nbvnet_soft_all --model nbvnet \\
        train.epochs=20 train.target=soft train.soft_candidates=all train.lr_schedule=cosine

    # 72 objects (objects=ycb_large_paper): their data stages, then train on them
    .venv/bin/snakemake --cores all --config preset=paper name=paper_large \\
        'hydra=["objects=ycb_large_paper"]' -- results/paper_large/dataset/index.json
    .venv/bin/python benchmarks/paper_targets.py --tag large --index \\
        results/paper_large/dataset/index.json objects=ycb_large_paper train.epochs=8 ...

    # no training: the ensemble of trained tags (mean log-softmax) as one planner
    .venv/bin/python benchmarks/paper_targets.py --tag ens --model nbvnet \\
        --ensemble nbvnet_soft_all nbvnet_soft_all_seed1

    # no training: a DAG run's own networks (train.dag_seeds), e.g. on 30 other episodes
    .venv/bin/python benchmarks/paper_targets.py --tag dag_large72_e4 --model nbvnet \\
        --results results/paper_large72_e4 --episodes 30 \\
        --checkpoints results/paper_large72_e4/train/example/nbvnet/seed*/best.pt

Trains ``python -m nbv.stages.train model=M [overrides]`` on ``results/paper/dataset`` (the
paper preset's 14 objects; the checkpoint chosen on its validation objects), then evaluates the
chosen checkpoint (``--checkpoint last``: the last epoch's weights, their moving average under
``train.ema``) with the paper preset's episodes on the three held-out objects. The baselines
(``unknown_voxels``, the oracle, ``oracle_free``, ``random``) are evaluated once into
``<work>/baselines`` and shared by every tag.
A step whose outputs exist is not run again. The table goes to
``benchmarks/results/paper_targets_<tag>.md`` (:mod:`record`; ``--out``: another folder).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from record import REPO, Log, add_out, run_logged as run  # noqa: E402

from nbv.tables import target_cells  # noqa: E402

OBJECTS = ("006_mustard_bottle", "035_power_drill", "038_padlock")
BASELINES = ("oracle", "oracle_free", "random", "unknown_voxels")
STEPS = (3, 5)


def evaluate(out: Path, results: Path, planners: list[str], extra: list[str]) -> dict:
    """Per object, the summary of ``planners`` (evaluated once into ``out/<object>``)."""
    py = sys.executable
    got = {}
    for o in OBJECTS:
        if not (out / o / "summary.json").is_file():
            out.mkdir(parents=True, exist_ok=True)
            run([py, "-m", "nbv.stages.evaluate", f"object='{o}'",
                 f"io.mesh={results}/objects/{o}/mesh.ply",
                 f"io.surface={results}/objects/{o}/surface.npz", f"io.out={out}/{o}",
                 f"eval.planners=[{','.join(planners)}]", "eval.threads=1",
                 "eval.save_grids=false", "eval.progress=false", "tracking=false", *extra],
                out / f"eval_{o}.log", 1)
        got[o] = json.loads((out / o / "summary.json").read_text())["planners"]
    return got


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tag", required=True, help="names the work folder and the result file")
    ap.add_argument("--model", default="nbvnet", help="the network to train (conf/model/<name>)")
    ap.add_argument("--checkpoint", choices=("best", "last"), default="best")
    ap.add_argument("--results", default="results/paper", help="the paper preset's results folder")
    ap.add_argument("--index", default=None, help="the training data (default: "
                    "<results>/dataset/index.json; e.g. results/paper_large/dataset/index.json "
                    "for objects=ycb_large_paper)")
    ap.add_argument("--work", default="results/paper_targets")
    ap.add_argument("--threads", type=int, default=2, help="training threads")
    ap.add_argument("--ensemble", nargs="+", default=None, metavar="TAG",
                    help="train nothing: evaluate the mean log-softmax of these tags' networks "
                         "(their --checkpoint) as one planner named after --model")
    ap.add_argument("--checkpoints", nargs="+", default=None, metavar="PT",
                    help="train nothing: evaluate these checkpoint files (one, or the mean "
                         "log-softmax of several) as one planner named after --model, e.g. the "
                         "best.pt of a DAG run's train.dag_seeds")
    ap.add_argument("--episodes", type=int, default=None, help="initial views per held-out object "
                    "(eval.n_episodes; default: the preset's 10): other episodes, for every "
                    "planner, in folders and a result file of their own (<tag>_e<N>)")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides for training")
    add_out(ap)
    a = ap.parse_args()
    results, work = Path(a.results), Path(a.work)
    index = REPO / (a.index or results / "dataset" / "index.json")
    if not index.is_file():
        raise SystemExit(f"{index}: missing; run the paper data stages first "
                         "(bash scripts/run.sh results/paper/dataset/index.json)")
    held = [results / "objects" / o / f for o in OBJECTS for f in ("mesh.ply", "surface.npz")]
    if any(not f.is_file() for f in held):
        # the dataset target builds the training objects only
        raise SystemExit(f"{results}: the held-out objects are not prepared; build them with the "
                         "same --config as the data stages: bash scripts/run.sh <that --config> "
                         + " ".join(str(f) for f in held if f.suffix == ".npz"))
    log = Log()
    shown = index.relative_to(REPO) if index.is_relative_to(REPO) else index
    log.say(f"{shown}, {a.model} ({a.checkpoint} checkpoint), overrides: "
            f"{' '.join(a.overrides) or '(none)'}")
    t0 = time.perf_counter()
    ep = [f"eval.n_episodes={a.episodes}"] if a.episodes else []
    sfx = f"_e{a.episodes}" if a.episodes else ""
    a.result = f"paper_targets_{a.tag}{sfx}"
    base = evaluate(work / "baselines" / f"eval{sfx}", results, list(BASELINES), ep)
    tag = work / a.tag
    train = tag / "train"
    if a.checkpoints:
        return checkpoints(a, tag, results, base, log, t0, ep, sfx)
    if a.ensemble:
        return ensemble(a, work, tag, results, base, log, t0, ep, sfx)
    if not (train / "metrics.json").is_file():
        train.mkdir(parents=True, exist_ok=True)
        run([sys.executable, "-m", "nbv.stages.train", f"model={a.model}", f"io.index={index}",
             f"io.out={train}", f"train.threads={a.threads}", "train.progress=false",
             "train.log_model=false", "tracking=false", *a.overrides], tag / "train.log", a.threads)
    ckpt = train / f"{a.checkpoint}.pt"
    net = evaluate(tag / f"eval_{a.checkpoint}{sfx}", results, [a.model],
                   [f"++eval.models.{a.model}={ckpt}", *ep])
    m = json.loads((train / "metrics.json").read_text())
    cov = m["best"].get("val_coverage")
    log.say(f"chosen epoch {m['best']['epoch']} of {m['epochs_run']} by {m.get('selected_by')} "
            f"(validation gain share {m['best'].get('val_gain', float('nan')):.3f}"
            + (f", validation coverage {100 * cov:.2f} %" if cov is not None else "") + "); "
            f"{m['seconds_per_epoch']:.0f} s per epoch on {m.get('threads')} threads")
    figures = {"model": a.model, "checkpoint": a.checkpoint, "overrides": a.overrides,
               "chosen_epoch": m["best"]["epoch"], "epochs_run": m["epochs_run"]}
    report(a, base, net, figures, log, t0)


def ensemble(a, work: Path, tag: Path, results: Path, base: dict, log, t0: float,
             ep: list[str], sfx: str) -> None:
    """Evaluate the ensemble of ``a.ensemble``'s trained networks as the planner ``a.model``."""
    cks = [work / t / "train" / f"{a.checkpoint}.pt" for t in a.ensemble]
    net, epochs = members(a, dict(zip(a.ensemble, cks)), tag / f"eval_{a.checkpoint}{sfx}",
                          results, ep, log, "train that tag first")
    report(a, base, net, {"model": a.model, "checkpoint": a.checkpoint,
                          "ensemble": list(a.ensemble), "chosen_epochs": epochs}, log, t0)


def checkpoints(a, tag: Path, results: Path, base: dict, log, t0: float, ep: list[str],
                sfx: str) -> None:
    """Evaluate the checkpoint files ``a.checkpoints`` (their mean log-softmax) as ``a.model``."""
    cks = {str(Path(c)): Path(c).resolve() for c in a.checkpoints}
    net, epochs = members(a, cks, tag / f"eval{sfx}", results, ep, log, "no such file")
    report(a, base, net, {"model": a.model, "checkpoints": list(cks), "chosen_epochs": epochs},
           log, t0)


def members(a, cks: dict[str, Path], out: Path, results: Path, ep: list[str], log,
            missing: str) -> tuple[dict, dict]:
    """Evaluate the checkpoints ``cks`` (name -> file) as one planner; each one's chosen epoch."""
    for c in cks.values():
        if not c.is_file():
            raise SystemExit(f"{c}: missing; {missing}")
    net = evaluate(out, results, [a.model],
                   [f"++eval.models.{a.model}=[{','.join(str(c) for c in cks.values())}]", *ep])
    epochs = {}
    for name, c in cks.items():
        if (c.parent / "metrics.json").is_file():
            best = json.loads((c.parent / "metrics.json").read_text())
            epochs[name] = best["best"]["epoch"]
            log.say(f"member {name}: chosen epoch {best['best']['epoch']} of "
                    f"{best['epochs_run']} (validation gain share "
                    f"{best['best'].get('val_gain', float('nan')):.3f}, test top-1 "
                    f"{best['best'].get('test_acc', float('nan')):.3f})")
    return net, epochs


def report(a, base: dict, net: dict, figures: dict, log, t0: float) -> None:
    """The coverage table against the baselines and each §6 cell's verdict."""
    head = "| planner | " + " | ".join(f"{o} after {n}" for n in STEPS for o in OBJECTS) + " |"
    log.say(head)
    log.say("|" + "---|" * (1 + len(STEPS) * len(OBJECTS)))
    rows = {p: {o: base[o][p] for o in OBJECTS} for p in BASELINES}
    rows[a.model] = {o: net[o][a.model] for o in OBJECTS}
    for p, per in rows.items():
        log.say(f"| {p} | " + " | ".join(f"{per[o]['budget'][f'coverage_at_{n}']:.2f}"
                                         for n in STEPS for o in OBJECTS) + " |")
    figures |= {"coverage": {p: {o: {n: per[o]["budget"][f"coverage_at_{n}"] for n in STEPS}
                                for o in OBJECTS} for p, per in rows.items()},
               "top_class_share": {o: net[o][a.model]["choices"]["budget"]["top_class_share"]
                                   for o in OBJECTS}}
    met = True
    for o in OBJECTS:
        for c in target_cells({p: per[o] for p, per in rows.items()}, a.model, STEPS):
            met &= c["met"]
            log.say(f"after {c['views']}, {o}: {c['from_unknown_voxels']:+.2f} from unknown_voxels, "
                    f"{c['from_oracle']:+.2f} from the oracle: {'met' if c['met'] else 'not met'}")
    log.say(f"top-class share of first choices: " + ", ".join(
        f"{o} {100 * figures['top_class_share'][o]:.0f} %" for o in OBJECTS))
    log.say(f"all targets {'met' if met else 'not met'}; {time.perf_counter() - t0:.0f} s")
    figures["met"] = met
    figures["episodes"] = a.episodes or 10
    print(log.write(a.result, figures, a.out))


if __name__ == "__main__":
    main()
