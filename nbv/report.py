"""Write ``REPORT.md``: the paper's Table 1 for our objects and planners, the classification
table from training, Fig. 5-7 equivalents, and the settings that produced them.

Inputs: the per-object evaluation folders (``steps.csv``, ``episodes.csv``, ``summary.json``,
``grids.npz``), and, when present, ``<out>/train/comparison.md`` / ``curves.png`` /
``<split>/<model>/metrics.json``. Tables are written as CSV and Markdown under ``<out>/report/``,
figures as PNG next to them.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from .benchmark import SHIPPED, report_section
from .figures import plot_fig6, plot_fig7
from .io import NBVError, write_text
from .tables import (NETWORKS, _fmt, choice_rows, load_eval, table1_rows, target_rows,
                     timing_rows, write_table)

# The paper's Table 1 (NBV-Net and VoxNet, 10 reconstructions from random initial poses).
PAPER_TABLE1 = {
    "bottle": {"nbvnet": (93.18, 3.44, 4.1), "voxnet": (83.88, 11.05, 2.2)},
    "iron": {"nbvnet": (80.77, 1.41, 4.5), "voxnet": (77.64, 1.80, 2.6)},
    "telephone": {"nbvnet": (84.07, 3.12, 3.5), "voxnet": (79.52, 5.65, 1.8)},
}
# What REPORT.md (and the HTML page of Table 1) says under each table and over each figure;
# tests/test_captions.py checks each against the figure's own labels.
TABLE1_NOTE = ("S_cov, σ_s and I under the paper's protocol (stop when the coverage does not "
               "increase or the planner returns a visited pose; I = next-best views moved to). "
               "budget@n: mean coverage after n next-best views under the fixed-budget protocol "
               "(repeats gain nothing).")
FIG6_NOTE = ("Coverage against the next-best views taken, one column per held-out object, mean ± "
             "one standard deviation over the episodes; top row the fixed budget, bottom row the "
             "paper's protocol (the paper's Fig. 6):")
FIG7_NOTE = ("Grid snapshots along one reconstruction ({what}; blue occupied, orange unknown, "
             "free not drawn; the paper's Fig. 7):")
FIG5_NOTE = ("Training curves (the paper's Fig. 5): top-1 accuracy per epoch on the test set "
             "(solid) and the training set (dashed), one colour per training:")

# Our held-out YCB objects standing in for the paper's (which are not in YCB).
PAPER_ANALOGUE = {"006_mustard_bottle": "bottle", "035_power_drill": "iron",
                  "038_padlock": "telephone"}


def comparison_lines(t1: list[dict]) -> list[str]:
    """One generated sentence per paper object: our networks against the paper's and our bounds."""
    out = []
    for obj, ana in PAPER_ANALOGUE.items():
        ours = {r["planner"]: r for r in t1 if r["object"] == obj}
        parts = []
        for net in ("nbvnet", "voxnet"):
            o, ps = ours.get(net), PAPER_TABLE1[ana][net]
            if o and o["S_cov"] is not None:
                parts.append(f"{net} {o['S_cov']:.1f}% in {o['I']:.1f} it against the paper's "
                             f"{ps[0]:.1f}% in {ps[2]:.1f} ({o['S_cov'] - ps[0]:+.1f} points)")
        if not parts:
            continue
        bounds = [f"{b} {ours[b]['S_cov']:.1f}%" for b in ("oracle", "random", "unknown_voxels")
                  if b in ours and ours[b]["S_cov"] is not None]
        out.append(f"- {ana} / {obj}: " + "; ".join(parts)
                   + (f"; here the {', '.join(bounds)}." if bounds else "."))
    return out


def _run_info(p: Path) -> dict | None:
    """What the report says of one training (its metrics.json), or None when unreadable."""
    try:
        j = json.loads(p.read_text())
    except (json.JSONDecodeError, OSError):
        return None
    return {"epochs": j.get("epochs_run"), "best_test_acc": (j.get("best") or {}).get("test_acc"),
            "best_epoch": (j.get("best") or {}).get("epoch"), "seed": j.get("seed"),
            "selected_on": j.get("selected_on"), "split": (j.get("split") or {}).get("kind"),
            "seconds_per_epoch": j.get("seconds_per_epoch"),
            "dagger": j.get("dagger") or [], "n_train_final": j.get("n_train_final"),
            "stopped_early": bool(j.get("stopped_early"))}


def _train_info(train_dir: Path) -> dict:
    """{network: its example-split training}; a network trained once per seed
    (``train.dag_seeds``: ``<network>/seed<S>/``) gets ``members``, one entry per seed."""
    info = {}
    for m in NETWORKS:
        p = train_dir / "example" / m / "metrics.json"
        if p.is_file():
            if (i := _run_info(p)) is not None:
                info[m] = i
            continue
        seeds = sorted(train_dir.glob(f"example/{m}/seed*/metrics.json"),
                       key=lambda q: (len(q.parent.name), q.parent.name))
        members = [i for q in seeds if (i := _run_info(q)) is not None]
        if members:
            info[m] = {"members": members, "epochs": members[0]["epochs"],
                       "split": members[0]["split"], "selected_on": members[0]["selected_on"]}
    return info


ENSEMBLE_WORDS = {"mean": "the mean of their log-softmax",
                  "vote": "a vote: the class most of them rank first, ties by their mean log-softmax"}


def _train_line(m: str, i: dict, rule: str = "mean") -> str:
    """The report's settings line of network ``m``'s training (one, or an ensemble of seeds
    combined by ``rule``, ``eval.ensemble``)."""
    if "members" in i:
        ms = i["members"]
        accs = [x["best_test_acc"] for x in ms if x["best_test_acc"] is not None]
        spe = [x["seconds_per_epoch"] for x in ms if x["seconds_per_epoch"] is not None]
        return (f"- {m}: **an ensemble of {len(ms)} trainings** (seeds "
                f"{', '.join(str(x['seed']) for x in ms)}; it plans by "
                f"{ENSEMBLE_WORDS.get(rule, rule)}), each {i['epochs']} epochs; chosen epochs "
                f"{', '.join(str(x['best_epoch']) for x in ms)} (chosen on the "
                f"{i.get('selected_on') or 'test set'}); their test accuracies "
                + (f"{min(accs):.3f}–{max(accs):.3f} (mean {statistics.fmean(accs):.3f})" if accs else "–")
                + f" ({i['split']} split); "
                + (f"{statistics.median(spe):.1f} s/epoch (median)" if spe else "– s/epoch"))
    return (f"- {m}: {i['epochs']} epochs; the checkpoint of epoch {i.get('best_epoch')} "
            f"(chosen on the {i.get('selected_on') or 'test set'}) has test accuracy "
            f"{_fmt(i['best_test_acc'], 3)} ({i['split']} split); "
            f"{_fmt(i['seconds_per_epoch'], 1)} s/epoch"
            + ("; DAgger: " + ", ".join(f"round {d['round']} (after epoch "
                                        f"{d['after_epoch']}) {d['examples']:,} examples "
                                        f"in {d['seconds']:.0f} s" for d in i["dagger"])
               + f", {i['n_train_final']:,} training examples at the end"
               if i.get("dagger") else ""))


def build_report(cfg, eval_dirs: list[Path], out: Path) -> str:
    """Write the report (Markdown) at ``out`` and its tables/figures in ``out.parent/report``."""
    out = Path(out)
    evals = [load_eval(Path(d)) for d in eval_dirs]
    if not evals:
        raise NBVError("report: no evaluation folder given (eval.inputs) or found")
    root = out.parent
    rdir = root / "report"
    rdir.mkdir(parents=True, exist_ok=True)
    listed = list(cfg.eval.planners) if cfg is not None else []
    seen = list(dict.fromkeys(p for ev in evals for p in ev["summary"]["planners"]))
    planners = [p for p in listed if p in seen] + [p for p in seen if p not in listed]
    preset = cfg.preset if cfg is not None else evals[0]["summary"].get("preset", "?")
    tabs = _report_tables(evals, planners, rdir, preset)
    plot_fig6(evals, planners, rdir / "fig6_coverage.png", preset=preset)
    f7 = _fig7(cfg, evals, planners, rdir, preset)
    train_dir = root / "train"
    lines = [f"# NBV reconstruction report: preset `{preset}`", ""]
    lines += ["Generated by `python -m nbv.report` from the evaluation folders "
              + ", ".join(f"`{ev['dir']}`" for ev in evals) + ".", ""]
    lines += _settings_lines(cfg, preset, evals, _train_info(train_dir))
    lines += _result_lines(tabs)
    lines += report_section(root)      # `snakemake benchmark` (nbv.benchmark), when it ran
    comp = train_dir / "comparison.md"
    lines += ["## Classification (training)", ""]
    if comp.is_file():
        lines += [comp.read_text().strip(), ""]
    elif _shipped_only(evals, _train_info(train_dir)):
        lines += ["(No training: the shipped network's is in `nbv/data/MODEL_CARD.md`.)", ""]
    else:
        lines += ["(`train/comparison.md` not present.)", ""]
    lines += ["## Figures", "", FIG6_NOTE, "", "![coverage](report/fig6_coverage.png)", ""]
    if f7:
        lines += [FIG7_NOTE.format(what=f7), "", "![grids](report/fig7_grids.png)", ""]
    if (train_dir / "curves.png").is_file():
        lines += [FIG5_NOTE, "", "![training](train/curves.png)", ""]
    text = "\n".join(lines) + "\n"
    write_text(out, text)
    return text


def _report_tables(evals: list[dict], planners: list[str], rdir: Path, preset: str = "?") -> dict:
    """The report's tables, written as CSV + Markdown into ``rdir``: Table 1 (also as HTML, the
    Snakemake report's view of it), the paper's numbers beside ours, the networks' choices, the
    targets and the decision times."""
    # Table 1
    t1 = table1_rows(evals, planners)
    hdr = ["object", "planner", "S_cov (%)", "σ_s", "I", "initial (%)", "budget@3 (%)",
           "budget@5 (%)", "budget@10 (%)", "stops: repeat / no gain"]
    rows = [[r["object"], r["planner"], _fmt(r["S_cov"]), _fmt(r["sigma_s"]), _fmt(r["I"], 1),
             _fmt(r["initial"]), _fmt(r["budget_3"]), _fmt(r["budget_5"]), _fmt(r["budget_10"]),
             f"{r['stops_repeat']} / {r['stops_no_gain']}" if r["stops_repeat"] is not None else "–"]
            for r in t1]
    md1 = write_table(rdir / "table1", hdr, rows,
                      html_caption=f"Table 1 ({preset} preset): reconstruction of the held-out "
                      f"objects, coverage in percent of the observable surface. {TABLE1_NOTE}",
                      html_title=f"Table 1 ({preset} preset)")

    # the paper's numbers beside ours
    prow = []
    for obj, ana in PAPER_ANALOGUE.items():
        ours = {r["planner"]: r for r in t1 if r["object"] == obj}
        if not ours:
            continue
        for net in ("nbvnet", "voxnet"):
            ps = PAPER_TABLE1[ana][net]
            o = ours.get(net)
            prow.append([f"{ana} / {obj}", net, f"{ps[0]:.2f} ± {ps[1]:.2f}", f"{ps[2]:.1f}",
                         f"{_fmt(o['S_cov'])} ± {_fmt(o['sigma_s'])}" if o else "–",
                         _fmt(o["I"], 1) if o else "–"])
    if not prow:   # none of our stand-ins for the paper's objects was evaluated
        prow = [[f"{ana} / –", net, f"{PAPER_TABLE1[ana][net][0]:.2f} ± {PAPER_TABLE1[ana][net][1]:.2f}",
                 f"{PAPER_TABLE1[ana][net][2]:.1f}", "–", "–"]
                for ana in PAPER_TABLE1 for net in ("nbvnet", "voxnet")]
    mdp = write_table(rdir / "paper_vs_ours", ["paper object / ours", "network",
                                                "paper S_cov ± σ", "paper I", "ours S_cov ± σ",
                                                "ours I"], prow)

    # how the networks choose: agreement with the oracle, collapse onto one class
    mdc = write_table(rdir / "choices", ["object", "network", "protocol", "decisions",
                                         "oracle's choice (%)", "most frequent class (share)"],
                      choice_rows(evals))

    # the networks against the planning baselines (within 1 point of unknown_voxels and 3 of the
    # oracle after 3 and 5 next-best views, fixed budget)
    grows, tally = target_rows(evals, [p for p in planners if p in NETWORKS])
    mdg = write_table(rdir / "targets", ["network", "object", "next-best views", "coverage (%)",
                                         "unknown_voxels (%)", "oracle (%)",
                                         "from unknown_voxels", "from the oracle", "met"], grows)

    # decision times
    trows, med = timing_rows(evals, planners)
    mdt = write_table(rdir / "decision_time", ["planner", "median decision (ms)",
                                               "network speed-up over classic utilities"], trows)
    return {"t1": t1, "md1": md1, "mdp": mdp, "mdc": mdc, "mdg": mdg, "grows": grows,
            "tally": tally, "mdt": mdt}


def _fig7(cfg, evals: list[dict], planners: list[str], rdir: Path, preset: str):
    """The paper's Fig. 7 (``eval.snapshot``: a planner's grids along one reconstruction of the
    first object); returns its description, or a false value where there is none."""
    snap = cfg.eval.snapshot if cfg is not None else {"planner": "nbvnet", "episode": 0,
                                                      "protocol": "paper"}
    proto7 = str(snap["protocol"])
    eps_all = [r for r in evals[0]["episodes"] if r["protocol"] == proto7]
    snap_pl = snap.get("planner")
    if snap_pl not in planners:   # null: the network (else any planner) with the longest run
        nets = [p for p in planners if p in NETWORKS] or planners
        snap_pl = max(nets, key=lambda p: (max((int(r["iterations"]) for r in eps_all
                                                 if r["planner"] == p), default=-1),
                                           -nets.index(p)))
    ep7 = snap.get("episode")
    if ep7 is None:     # the snapshot planner's longest reconstruction on the first object
        eps7 = [r for r in eps_all if r["planner"] == snap_pl]
        ep7 = int(max(eps7, key=lambda r: (int(r["iterations"]), -int(r["episode"])))["episode"]) \
            if eps7 else 0
    return plot_fig7(evals[0], snap_pl, proto7, int(ep7), rdir / "fig7_grids.png", preset=preset)


def _shipped_only(evals: list[dict], tinfo: dict) -> bool:
    """Whether the report's network is the shipped one alone (no training in its folder)."""
    return not tinfo and any(SHIPPED in ev["summary"]["planners"] for ev in evals)


def _settings_lines(cfg, preset: str, evals: list[dict], tinfo: dict) -> list[str]:
    """The report's Settings section: the protocol, sensor, data and training settings, each
    network's training, and each object's reference."""
    s0 = evals[0]["summary"]
    lines = ["## Settings", "",
              f"- preset `{preset}`; {s0.get('n_episodes')} random initial poses per object (the "
              f"same for every planner), fixed budget k = {s0.get('budget')} next-best views; "
              f"coverage reference: `{s0.get('reference')}` surface sample."]
    if cfg is not None:
        lines += [f"- sensor {cfg.sensor.width}×{cfg.sensor.height}, fx = {cfg.sensor.fx}; view "
                  f"sphere radius {cfg.viewsphere.radius} m, {cfg.viewsphere.n_classes} classes "
                  f"({cfg.viewsphere.classes}); grid {cfg.grid.resolution}³; oracle gap "
                  f"{cfg.oracle.gap} m, overlap > {cfg.oracle.thresh_overlap}, ≥ "
                  f"{cfg.oracle.min_keypoints} ISS keypoints; eval seed {cfg.eval.seed}.",
                  f"- dataset: S_cov {cfg.oracle.s_cov}, overlap by {cfg.oracle.overlap}, "
                  f"{int(cfg.oracle.get('explore', 0))} exploration rollout(s) per initial view"
                  + (f", every training object in {int(cfg.objects.poses)} seeded poses"
                     + (" (resting on random faces)" if cfg.objects.get("pose_faces") else "")
                     if int(cfg.objects.get("poses") or 1) > 1 else "") + "; "
                  f"training: {cfg.train.target} targets"
                  + (f" (over {cfg.train.get('soft_candidates', 'valid')} candidates)"
                     if str(cfg.train.target) == "soft" else "")
                  + f", checkpoint selection `{cfg.train.get('select_metric', 'gain')}`"
                  f", batch {cfg.train.batch_size}, lr "
                  f"{cfg.train.lr} ({cfg.train.get('lr_schedule', 'constant')}), "
                  + (f"weight average (EMA {cfg.train.ema}) scored and kept, "
                     if cfg.train.get("ema") is not None else "")
                  + f"seed {cfg.seed}"
                  + (f", training seed {cfg.train.seed}" if cfg.train.get("seed") is not None
                     else "")
                  + (f"; DAgger rounds after epochs {list(cfg.train.dagger_at)} (the network's "
                     f"own fixed-budget rollouts on the training objects, "
                     f"{cfg.train.get('dagger_starts') or 'every'} initial views per instance, "
                     f"budget {cfg.train.get('dagger_budget', 5)}, labelled by the oracle)"
                     if cfg.train.get("dagger_at") else "") + "."]
        if _shipped_only(evals, tinfo):    # evaluate=shipped: no dataset, no training here
            lines[-1] = (f"- network: the shipped NBV-Net as `{SHIPPED}` (`nbv/data/nbvnet.pt`; "
                         "its data, teacher, training and benchmark figures: "
                         "`nbv/data/MODEL_CARD.md`); no network was trained for this report.")
    for m, i in tinfo.items():
        lines.append(_train_line(m, i, str(cfg.eval.get("ensemble", "mean"))
                                 if cfg is not None else "mean"))
    if cfg is not None and tinfo:
        early = {m: i["epochs"] for m, i in tinfo.items() if i.get("stopped_early")}
        if early:
            lines.append(f"- **Early stopping** (`train.early_stopping={cfg.train.early_stopping}`, "
                         f"at most {int(cfg.train.epochs)} epochs): "
                         + ", ".join(f"{m} stopped after epoch {e}" for m, e in early.items())
                         + f", {cfg.train.early_stopping} epochs without a better selection metric "
                         "on the validation objects.")
        short = {m: i["epochs"] for m, i in tinfo.items()
                 if i["epochs"] != int(cfg.train.epochs) and not i.get("stopped_early")}
        if short:
            lines.append(f"- **Shortened training**: the preset `{preset}` trains for "
                         f"{int(cfg.train.epochs)} epochs; these networks were trained for "
                         + ", ".join(f"{m} {e}" for m, e in short.items())
                         + " epochs (`snakemake ... --config epochs=N`). The data settings are the "
                         "preset's; accuracies and coverages are those of the shortened training.")
    for ev in evals:
        s = ev["summary"]
        fb = {k: v.get("fallbacks") for k, v in (s.get("planner_info") or {}).items()
              if v.get("fallbacks") is not None}
        lines.append(f"- {s['object']}: {s.get('reference_points')} reference points "
                     f"(observable fraction {_fmt(s.get('observable_fraction'), 3)}); oracle "
                     f"fallbacks (no candidate met the constraints): {fb or '–'}")
    return lines


def _result_lines(tabs: dict) -> list[str]:
    """The report's result sections around the tables of :func:`_report_tables`."""
    return ["", "## Table 1: reconstruction of the held-out objects", "",
              f"{TABLE1_NOTE} Tables: `report/table1.csv|md|html`.", "", tabs["md1"],
              "## How the networks choose", "",
              "Per decision, whether the network's first choice (its argmax, before the fixed "
              "budget's unvisited rule) is what the oracle (under the paper's constraints) "
              "chooses at the same state, and the share of its first choices that go to its most "
              "frequent class (near 100 %: the network has collapsed onto one view). In "
              "the fixed-budget protocol every planner takes its best unvisited class; in the "
              "paper protocol a network's repeat ends the episode. Tables: `report/choices.csv|md`.",
              "", tabs["mdc"],
              "## The networks against unknown_voxels and the oracle", "",
              "Fixed budget: a network's coverage after 3 and after 5 next-best views, less that "
              "of the classic `unknown_voxels` utility and of the oracle, on every held-out "
              "object. A cell is met within 1 point of `unknown_voxels` and 3 of the oracle. "
              "Table: `report/targets.csv|md`.", "",
              *([tabs["mdg"]] + [f"- {p}: {m} of {n} cells met."
                                 for p, (m, n) in tabs["tally"].items()] + [""]
                if tabs["grows"] else ["(no network, or no `unknown_voxels` and `oracle` run, "
                                       "was evaluated)", ""]),
              "## The paper's Table 1 beside ours", "", tabs["mdp"],
              "The paper's objects (a bottle, an iron, a telephone from its own set) are not in "
              "YCB; ours are the YCB mustard bottle, power drill and padlock, chosen as the "
              "closest shapes (a bottle; a handled tool; a compact object with a handle). Only the "
              "bottle is a like-for-like shape. The protocol, 14 classes, grid and stop rule are "
              "the paper's, but the sensor simulation, surface reference (our `observable` "
              "sample), coverage gap and the training set (our YCB objects and oracle labels) "
              "differ, so the numbers are comparable in kind (how close each network gets to full "
              "coverage and in how many views), not digit for digit; the oracle and the classic "
              "utilities, which the paper did not report, show where those numbers sit between "
              "a random choice and the resolution-optimal upper bound.", "",
              *comparison_lines(tabs["t1"]), "",
              "## Decision time", "",
              "Median time of one `select` (grid in, class out) over every decision of the "
              "evaluation, this machine's CPU, one thread. The classic utilities ray-cast all "
              "candidates through the grid; the networks do one forward pass. Measured inside the "
              "evaluation jobs, which may run in parallel with other jobs on a loaded machine; "
              "`benchmarks/evaluate.py` measures all planners interleaved in one process.", "",
              tabs["mdt"]]
