"""The out-of-distribution benchmark's summary: from the per-object evaluation folders of the test
objects (``results/<folder>/benchmark/eval/<object>/summary.json``, written by
``nbv.stages.evaluate`` under the fixed-budget protocol) to its tables, figure and report section
in ``results/<folder>/benchmark/``.

The numbers: for each planner and each number of next-best views k = 1 .. budget, the per-object
coverage (percent of the object's observable surface after k next-best views, mean over that
object's episodes, the same initial views for every planner); over the objects, its mean with a
95 % Student-t interval (:func:`nbv.stats.mean_ci`); the paired difference to
:data:`BASELINE` (the planner's per-object coverage less the baseline's, percentage points) with a
95 % paired bootstrap interval (:func:`nbv.stats.paired_bootstrap`, :data:`nbv.stats.RESAMPLES`
resamples of the objects, seed :data:`nbv.stats.SEED`); and wins / ties / losses against it
(:func:`nbv.stats.win_tie_loss`: a tie is a per-object difference within
:data:`nbv.stats.TIE_POINTS` points).

Files (``<out>/``): ``table.csv|md`` (the headline: after :data:`HEADLINE_VIEWS` views),
``coverage.csv|md`` (every k), ``paired.csv|md`` (every k), ``objects.csv|md`` (each object's
coverage after :data:`TIE_VIEWS` views per planner, and its win / tie / loss), ``benchmark.png``,
``summary.json`` (every number, the settings and the objects) and ``summary.md`` (the section
that ``REPORT.md`` includes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import stats
from .io import NBVError, read_json, write_json, write_text
from .tables import write_table

BASELINE = "unknown_voxels"      # the classic utility every planner is compared with
HEADLINE_VIEWS = (3, 5)          # next-best views of the headline table
TIE_VIEWS = 3                    # the per-object table's views
SHIPPED = "nbvnet_shipped"       # the shipped network's planner name (nbv/data/nbvnet.pt)


def load_summaries(eval_dirs) -> list[dict]:
    """The ``summary.json`` of every evaluation folder, in the order given."""
    out = []
    for d in eval_dirs:
        p = Path(d) / "summary.json"
        if not p.is_file():
            raise NBVError(f"benchmark: {p} missing (evaluate the object first)")
        out.append(read_json(p, what="evaluation summary"))
    if not out:
        raise NBVError("benchmark: no evaluation folder given")
    return out


def coverage_matrix(summaries: list[dict], order=None) -> tuple[list[str], list[str], np.ndarray]:
    """(objects, planners, C) with C[planner, object, k] the object's mean coverage (%) after k
    next-best views (k = 0: the initial view) under the fixed-budget protocol. Planners in the
    order of ``order`` (the jobs' ``eval.planners``), then any other in the first object's order;
    every object must have every planner and one budget."""
    objects = [str(s["object"]) for s in summaries]
    if len(set(objects)) != len(objects):
        raise NBVError(f"benchmark: an object is evaluated twice ({objects})")
    seen = list(summaries[0]["planners"])
    planners = [p for p in (order or []) if p in seen] + [p for p in seen if p not in (order or [])]
    budgets = {int(s.get("budget") or 0) for s in summaries}
    if len(budgets) != 1:
        raise NBVError(f"benchmark: the objects were evaluated with different budgets {sorted(budgets)}")
    k = budgets.pop()
    C = np.full((len(planners), len(objects), k + 1), np.nan)
    for j, s in enumerate(summaries):
        have = s["planners"]
        missing = [p for p in planners if p not in have or "budget" not in have[p]]
        extra = [p for p in have if p not in planners]
        if missing or extra:
            raise NBVError(f"benchmark: {s['object']}: planners differ from {objects[0]}'s "
                           f"(missing {missing or '–'}, extra {extra or '–'}): every object needs "
                           "the same planners under the fixed budget")
        for i, p in enumerate(planners):
            curve = np.asarray(have[p]["budget"]["coverage_mean"], dtype=np.float64)
            if curve.shape != (k + 1,):
                raise NBVError(f"benchmark: {s['object']} / {p}: {curve.size} coverage values, "
                               f"expected {k + 1} (budget {k})")
            C[i, j] = curve
    return objects, planners, C


def compute(summaries: list[dict], baseline: str = BASELINE, resamples: int = stats.RESAMPLES,
            seed: int = stats.SEED, tie: float = stats.TIE_POINTS,
            level: float = stats.LEVEL, order=None) -> dict:
    """Every number of the benchmark (see the module docstring) as one JSON-able dict; ``order``:
    the planners' order in the tables (:func:`coverage_matrix`). Beyond the summaries, the
    parameters are the statistics' settings (:mod:`nbv.stats`), each with its default, named at
    every call."""
    objects, planners, C = coverage_matrix(summaries, order)
    if baseline not in planners:
        raise NBVError(f"benchmark: the baseline {baseline} was not evaluated (planners: "
                       f"{', '.join(planners)})")
    b = planners.index(baseline)
    k = C.shape[2] - 1
    per = {}
    for i, p in enumerate(planners):
        rows = []
        for v in range(1, k + 1):
            m, lo, hi = stats.mean_ci(C[i, :, v], level)
            row = {"views": v, "mean": m, "ci_low": lo, "ci_high": hi}
            if i != b:
                d, dlo, dhi = stats.paired_bootstrap(C[i, :, v], C[b, :, v], resamples, seed, level)
                w, t, l_ = stats.win_tie_loss(C[i, :, v], C[b, :, v], tie)
                within = int(np.sum(np.asarray(C[i, :, v]) - np.asarray(C[b, :, v])
                                    >= -stats.WITHIN_POINTS))
                row.update({"diff": d, "diff_low": dlo, "diff_high": dhi,
                            "wins": w, "ties": t, "losses": l_, "within": within})
            rows.append(row)
        per[p] = rows
    return {"schema": "nbv-benchmark/1", "objects": objects, "n_objects": len(objects),
            "planners": planners, "baseline": baseline, "budget": k,
            "n_episodes": sorted({int(s.get("n_episodes") or 0) for s in summaries}),
            "protocol": "budget", "level": level, "resamples": int(resamples), "seed": int(seed),
            "tie_points": float(tie), "coverage": per,
            "per_object": {p: {o: [round(float(x), 6) for x in C[i, j]]
                               for j, o in enumerate(objects)} for i, p in enumerate(planners)}}


def _ci(m, lo, hi, nd=2) -> str:
    return f"{m:.{nd}f} [{lo:.{nd}f}, {hi:.{nd}f}]"


def _diff(m, lo, hi, nd=2) -> str:
    return f"{m:+.{nd}f} [{lo:+.{nd}f}, {hi:+.{nd}f}]"


def _row(res: dict, p: str, v: int) -> dict:
    return res["coverage"][p][v - 1]


def headline_rows(res: dict, views=HEADLINE_VIEWS) -> tuple[list[str], list[list]]:
    """The headline table: per planner, coverage after each of ``views`` with its interval, the
    paired difference to the baseline with its bootstrap interval, and W/T/L."""
    base = res["baseline"]
    hdr = (["planner"] + [f"after {v} (%)" for v in views]
           + [f"Δ {base} after {v} (points)" for v in views]
           + [f"W / T / L after {v}" for v in views]
           + [f"within {stats.WITHIN_POINTS:g} point after {v}" for v in views])
    rows = []
    for p in res["planners"]:
        r = [p] + [_ci(_row(res, p, v)["mean"], _row(res, p, v)["ci_low"],
                       _row(res, p, v)["ci_high"]) for v in views]
        if p == base:
            r += ["–"] * (3 * len(views))
        else:
            r += [_diff(_row(res, p, v)["diff"], _row(res, p, v)["diff_low"],
                        _row(res, p, v)["diff_high"]) for v in views]
            r += [f"{_row(res, p, v)['wins']} / {_row(res, p, v)['ties']} / "
                  f"{_row(res, p, v)['losses']}" for v in views]
            r += [f"{_row(res, p, v).get('within', '?')} / {res['n_objects']}" for v in views]
        rows.append(r)
    return hdr, rows


def write_outputs(res: dict, out: Path) -> str:
    """Write the tables, the figure, ``summary.json`` and ``summary.md`` into ``out``; returns the
    section's Markdown."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    k, base, views = res["budget"], res["baseline"], HEADLINE_VIEWS
    views = tuple(v for v in views if v <= k) or (k,)
    hdr, rows = headline_rows(res, views)
    md_head = write_table(out / "table", hdr, rows)

    cov_rows = [[p, r["views"], res["n_objects"], f"{r['mean']:.4f}", f"{r['ci_low']:.4f}",
                 f"{r['ci_high']:.4f}"] for p in res["planners"] for r in res["coverage"][p]]
    write_table(out / "coverage", ["planner", "views", "objects", "mean coverage (%)",
                                   "95% CI low", "95% CI high"], cov_rows)
    pair_rows = [[p, r["views"], f"{r['diff']:.4f}", f"{r['diff_low']:.4f}",
                  f"{r['diff_high']:.4f}", r["wins"], r["ties"], r["losses"]]
                 for p in res["planners"] if p != base for r in res["coverage"][p]]
    write_table(out / "paired", ["planner", "views", f"mean difference to {base} (points)",
                                 "95% bootstrap low", "95% bootstrap high", "wins", "ties",
                                 "losses"], pair_rows)
    tv = min(TIE_VIEWS, k)
    po = res["per_object"]
    obj_rows = []
    for o in res["objects"]:
        b = po[base][o][tv]
        cells = []
        for p in res["planners"]:
            c = po[p][o][tv]
            mark = "" if p == base else (" W" if c - b > res["tie_points"] + 1e-9 else
                                         " L" if c - b < -res["tie_points"] - 1e-9 else " T")
            cells.append(f"{c:.2f}{mark}")
        obj_rows.append([o] + cells)
    md_obj = write_table(out / "objects", ["object"] + res["planners"], obj_rows)

    plot_benchmark(res, out / "benchmark.png")
    write_json(out / "summary.json", res)

    ci_pct = int(round(100 * res["level"]))
    lines = [
        f"{res['n_objects']} test objects from pybullet_data (not YCB; `nbv.geometry.sources`, "
        "docs/evaluation.md), normalised to a 0.166 m largest extent; fixed budget of "
        f"{k} next-best views, {', '.join(map(str, res['n_episodes']))} episodes per object from "
        "the same random initial views for every planner. Coverage: percent of the object's "
        "observable surface, each object's mean over its episodes; the means are over objects "
        f"with a {ci_pct} % Student-t interval. Δ: a planner's coverage less that of `{base}` on the "
        f"same object, mean over objects, with a {ci_pct} % paired bootstrap interval "
        f"({res['resamples']:,} resamples of the objects, seed {res['seed']}). W / T / L: objects "
        f"where the planner is more than {res['tie_points']:g} point above `{base}` / within "
        f"{res['tie_points']:g} point of it (a tie) / more than {res['tie_points']:g} point below.",
        "", md_head,
        "Every number of views (1 to "
        f"{k}): `benchmark/coverage.csv|md` and `benchmark/paired.csv|md`; per object: "
        "`benchmark/objects.csv|md`; all of it: `benchmark/summary.json`.", "",
        f"![benchmark](benchmark/benchmark.png)", "",
        f"<details><summary>Coverage after {tv} views per object (W / T / L against "
        f"`{base}`)</summary>", "", md_obj, "</details>", ""]
    text = "\n".join(lines) + "\n"
    write_text(out / "summary.md", text)
    return text


def plot_benchmark(res: dict, path: Path) -> None:
    """Two panels: mean coverage (%) over the test objects against next-best views with its 95 %
    interval (band), and the paired difference to the baseline (points) with its bootstrap
    interval."""
    from .figures import COLORS, MARKERS, plt, save

    k, base = res["budget"], res["baseline"]
    x = np.arange(1, k + 1)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.6))
    for p in res["planners"]:
        rows = res["coverage"][p]
        col = COLORS.get(p, COLORS.get(p.rsplit("_", 1)[0]))
        net = p in MARKERS or p.startswith("nbvnet")
        ls = ":" if p.endswith("_shipped") else ("--" if p.startswith("oracle") else "-")
        kw = dict(color=col, lw=2.0 if net else 1.4, marker=MARKERS.get(p, "o" if net else None),
                  ms=4, markerfacecolor="white" if net else None)
        m = np.array([r["mean"] for r in rows])
        a1.plot(x, m, ls, label=p, **kw)
        a1.fill_between(x, [r["ci_low"] for r in rows], [r["ci_high"] for r in rows],
                        color=a1.lines[-1].get_color(), alpha=0.12)
        if p != base:
            d = np.array([r["diff"] for r in rows])
            a2.plot(x, d, ls, label=p, **kw)
            a2.fill_between(x, [r["diff_low"] for r in rows], [r["diff_high"] for r in rows],
                            color=a2.lines[-1].get_color(), alpha=0.12)
    a2.axhline(0, color=COLORS.get(base, "k"), lw=1.2, label=f"{base} (0)")
    n = res["n_objects"]
    a1.set(title=f"coverage on {n} test objects (mean, {int(100 * res['level'])} % interval)",
           xlabel="next-best views after the initial view", ylabel="coverage (%)")
    a2.set(title=f"paired difference to {base} (mean, bootstrap {int(100 * res['level'])} %)",
           xlabel="next-best views after the initial view",
           ylabel="difference (percentage points)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.set_xticks(x)
    a1.legend(fontsize=8, loc="lower right")
    save(fig, path)


def summarize(eval_dirs, out: Path, **kw) -> dict:
    """Load the evaluation folders, compute and write everything (:func:`compute`,
    :func:`write_outputs`)."""
    res = compute(load_summaries(eval_dirs), **kw)
    write_outputs(res, out)
    return res


def report_section(root: Path) -> list[str]:
    """REPORT.md's lines for the section "Out-of-distribution benchmark": ``<root>/benchmark/
    summary.md`` when the benchmark ran, else how to run it."""
    p = Path(root) / "benchmark" / "summary.md"
    lines = ["## Out-of-distribution benchmark", ""]
    if p.is_file():
        return lines + [p.read_text().strip(), ""]
    return lines + ["Not run for this folder: `snakemake benchmark` evaluates every planner on the "
                    "test objects of another source (docs/evaluation.md).", ""]
