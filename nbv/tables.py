"""Result tables: the evaluation's per-step and per-episode CSV files and summary, and the
report's tables (CSV + Markdown, and HTML where the Snakemake report shows one)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from .app import model_names
from .networks import network_label
from .io import NBVError, read_json, save_npz, write_json, write_text
from .planning.utilities import CLASSIC

STEP_FIELDS = ["object", "planner", "protocol", "episode", "step", "view", "coverage", "gain",
               "decision_ms", "repeated", "grid_index"]
EPISODE_FIELDS = ["object", "planner", "protocol", "episode", "initial_x", "initial_y",
                  "initial_z", "initial_coverage", "final_coverage", "iterations", "stop_reason",
                  "repeats", "median_decision_ms"]
NETWORKS = model_names()


def summarise(episodes: list, checkpoints=(3, 5, 10)) -> dict:
    """Per planner: the paper protocol's mean / std final coverage (%) and mean iterations; the
    budget protocol's mean coverage (%) after each number of views; median decision time; for the
    networks, ``choices``: the share of decisions whose first choice (the network's argmax, before
    the fixed budget's unvisited rule) is the oracle's choice at the same state
    (``oracle_agreement``) and the share of first choices that go to the most frequent class
    (``top_class_share``; a collapse onto one class shows as a share near 1), per protocol."""
    out: dict[str, dict] = {}
    for name in dict.fromkeys(e.planner for e in episodes):
        eps = [e for e in episodes if e.planner == name]
        paper = [e for e in eps if e.protocol == "paper"]
        bud = [e for e in eps if e.protocol == "budget"]
        times = [t for e in eps for t in e.decision_ms]
        s: dict = {"median_decision_ms": float(np.median(times)) if times else None,
                   "decisions": len(times)}
        if paper:
            f = np.array([e.final_coverage for e in paper]) * 100
            s["paper"] = {"coverage_mean": float(f.mean()), "coverage_std": float(f.std(ddof=1)) if len(f) > 1 else 0.0,
                          "iterations_mean": float(np.mean([e.iterations for e in paper])),
                          "initial_coverage_mean": float(np.mean([e.coverage[0] for e in paper]) * 100),
                          "stop_reasons": {r: sum(e.stop_reason == r for e in paper)
                                           for r in ("repeat", "no_gain", "max_steps")}}
        if bud:
            curves = np.array([e.coverage for e in bud]) * 100
            s["budget"] = {"k": curves.shape[1] - 1, "coverage_mean": curves.mean(0).tolist(),
                           "coverage_std": curves.std(0, ddof=1).tolist() if len(bud) > 1 else [0.0] * curves.shape[1],
                           "repeats_mean": float(np.mean([sum(e.repeated) for e in bud])),
                           **{f"coverage_at_{k}": float(curves[:, k].mean()) for k in checkpoints
                              if k < curves.shape[1]}}
        ch = {}
        for proto, group in (("paper", paper), ("budget", bud)):
            c = np.array([x for e in group for x in e.choices], dtype=np.int64)
            o = np.array([x for e in group for x in e.oracle_choices], dtype=np.int64)
            if len(c) and len(o) == len(c):
                top = np.bincount(c)
                ch[proto] = {"decisions": int(len(c)),
                             "oracle_agreement": float((c == o).mean()),
                             "top_class": int(top.argmax()),
                             "top_class_share": float(top.max() / len(c))}
        if ch:
            s["choices"] = ch
        out[name] = s
    return out


def write_results(out: Path, name: str, episodes: list, world,
                  extra: dict) -> dict:
    """steps.csv, episodes.csv, grids.npz, summary.json (see the module doc)."""
    out.mkdir(parents=True, exist_ok=True)
    rows, erows, grids = [], [], []
    for e in episodes:
        for s, (v, c) in enumerate(zip(e.views, e.coverage)):
            gi = -1
            if e.grids:
                gi = len(grids)
                grids.append(e.grids[s])
            rows.append({"object": name, "planner": e.planner, "protocol": e.protocol,
                         "episode": e.episode, "step": s, "view": v, "coverage": round(c, 6),
                         "gain": round(c - (e.coverage[s - 1] if s else 0.0), 6),
                         "decision_ms": round(e.decision_ms[s - 1], 4) if s else "",
                         "repeated": int(e.repeated[s]), "grid_index": gi})
        pos = world.positions[world.initial_row(e.episode)] if world is not None else [np.nan] * 3
        erows.append({"object": name, "planner": e.planner, "protocol": e.protocol,
                      "episode": e.episode, "initial_x": round(float(pos[0]), 5),
                      "initial_y": round(float(pos[1]), 5), "initial_z": round(float(pos[2]), 5),
                      "initial_coverage": round(e.coverage[0], 6),
                      "final_coverage": round(e.final_coverage, 6), "iterations": e.iterations,
                      "stop_reason": e.stop_reason, "repeats": sum(e.repeated),
                      "median_decision_ms": round(float(np.median(e.decision_ms)), 4)
                      if e.decision_ms else ""})
    _write_csv(out / "steps.csv", STEP_FIELDS, rows)
    _write_csv(out / "episodes.csv", EPISODE_FIELDS, erows)
    if grids:
        save_npz(out / "grids.npz", compress=True, grids=np.stack(grids))
    summary = {"schema": "nbv-eval/1", "object": name, "planners": summarise(episodes), **extra}
    write_json(out / "summary.json", summary)
    return summary


def _write_csv(path: Path, fields: list[str], rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_text(path, buf.getvalue())


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def load_eval(d: Path) -> dict:
    d = Path(d)
    for f in ("steps.csv", "episodes.csv", "summary.json"):
        if not (d / f).is_file():
            raise NBVError(f"evaluation folder {d}: {f} missing (run nbv.stages.evaluate first)")
    return {"dir": d, "summary": read_json(d / "summary.json", "evaluation summary"),
            "steps": read_csv(d / "steps.csv"), "episodes": read_csv(d / "episodes.csv")}


def curves(steps: list[dict], planner: str, protocol: str, pad: int | None = None) -> np.ndarray:
    """(episodes, steps) coverage in %; paper-protocol episodes that stopped early are carried
    forward at their final coverage up to ``pad`` steps."""
    by_ep: dict[int, list[float]] = {}
    for r in steps:
        if r["planner"] == planner and r["protocol"] == protocol:
            by_ep.setdefault(int(r["episode"]), []).append((int(r["step"]), float(r["coverage"])))
    if not by_ep:
        return np.zeros((0, 0))
    seqs = [[c for _, c in sorted(v)] for _, v in sorted(by_ep.items())]
    n = max(pad or 0, max(len(s) for s in seqs))
    return np.array([s + [s[-1]] * (n - len(s)) for s in seqs]) * 100


def _fmt(v, nd=2):
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{nd}f}"


def table1_rows(evals: list[dict], planners: list[str]) -> list[dict]:
    rows = []
    for ev in evals:
        obj = ev["summary"]["object"]
        for p in planners:
            s = ev["summary"]["planners"].get(p)
            if not s:
                continue
            pa, bu = s.get("paper", {}), s.get("budget", {})
            rows.append({"object": obj, "planner": p, "S_cov": pa.get("coverage_mean"),
                         "sigma_s": pa.get("coverage_std"), "I": pa.get("iterations_mean"),
                         "initial": pa.get("initial_coverage_mean"),
                         "budget_3": bu.get("coverage_at_3"), "budget_5": bu.get("coverage_at_5"),
                         "budget_10": bu.get("coverage_at_10"),
                         "stops_repeat": (pa.get("stop_reasons") or {}).get("repeat"),
                         "stops_no_gain": (pa.get("stop_reasons") or {}).get("no_gain"),
                         "decision_ms": s.get("median_decision_ms")})
    return rows


def md_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


HTML_STYLE = ("body{font-family:sans-serif;font-size:13px;margin:12px}"
              "table{border-collapse:collapse}caption{caption-side:top;text-align:left;"
              "max-width:60em;padding-bottom:8px}th,td{border:1px solid #bbb;padding:3px 8px}"
              "th{background:#eee}td{text-align:right}"
              "td:first-child,td:nth-child(2){text-align:left}")


def html_table(header: list[str], rows: list[list], caption: str, title: str) -> str:
    """A table as one HTML page (``pandas.DataFrame.to_html``, every cell escaped, ``caption``
    above it): what ``snakemake --report`` shows inline, where a CSV file is only a download."""
    import html

    import pandas as pd

    df = pd.DataFrame([[str(c) for c in r] for r in rows], columns=[str(h) for h in header])
    table = df.to_html(index=False, border=0, escape=True)
    first, rest = table.split("\n", 1)
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{HTML_STYLE}</style>\n</head>\n<body>\n"
            f"{first}\n  <caption>{html.escape(caption)}</caption>\n{rest}\n</body>\n</html>\n")


def write_table(base: Path, header: list[str], rows: list[list],
                html_caption: str | None = None, html_title: str = "") -> str:
    """``base``.csv and ``base``.md (and with ``html_caption`` ``base``.html, :func:`html_table`);
    returns the Markdown."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    write_text(base.with_suffix(".csv"), buf.getvalue())
    md = md_table(header, rows)
    write_text(base.with_suffix(".md"), md)
    if html_caption is not None:
        write_text(base.with_suffix(".html"),
                   html_table(header, rows, html_caption, html_title or base.stem))
    return md


def _ratio(r: float) -> str:
    """A speed-up for the decision-time table: whole numbers from 10, else two significant
    digits (an ensemble slower than a utility shows 0.39×, not 0×)."""
    return f"{r:.0f}" if r >= 10 else f"{r:.2g}"


def timing_rows(evals: list[dict], planners: list[str]) -> tuple[list[list], dict]:
    """Median decision time per planner over every decision of every object (steps.csv)."""
    med = {}
    for p in planners:
        t = [float(r["decision_ms"]) for ev in evals for r in ev["steps"]
             if r["planner"] == p and r["decision_ms"] not in ("", None)]
        if t:
            med[p] = float(np.median(t))
    rows = []
    for p, m in med.items():
        sp = [f"{_ratio(med[c] / m)}× vs {c}" for c in CLASSIC if c in med and p in NETWORKS]
        rows.append([p, _fmt(m, 3), "; ".join(sp) or "–"])
    return rows, med


def choice_rows(evals: list[dict]) -> list[list]:
    """Report rows: object, network, protocol, decisions, oracle agreement, top class (share)."""
    rows = []
    for ev in evals:
        for p, sm in ev["summary"]["planners"].items():
            for proto, c in (sm.get("choices") or {}).items():
                rows.append([ev["summary"]["object"], p, proto, c["decisions"],
                             _fmt(100 * c["oracle_agreement"], 1),
                             f"{c['top_class']} ({_fmt(100 * c['top_class_share'], 1)} %)"])
    return rows


def target_cells(planners: dict[str, dict], network: str, views=(3, 5), near: float = 1.0,
                 of_oracle: float = 3.0) -> list[dict]:
    """One held-out object's test of a network against the planning baselines: for each number of
    next-best views ``n`` in ``views``, its fixed-budget coverage after ``n`` (%) against
    ``unknown_voxels`` (met within ``near`` points) and the oracle (within ``of_oracle`` points).
    ``planners`` is an evaluation summary's ``planners`` (name -> summary). Returns [] when the
    network or a baseline lacks that count."""
    def at(p, n):
        return ((planners.get(p) or {}).get("budget") or {}).get(f"coverage_at_{n}")

    cells = []
    for n in views:
        c, uv, orc = at(network, n), at("unknown_voxels", n), at("oracle", n)
        if c is None or uv is None or orc is None:
            return []
        cells.append({"views": int(n), "coverage": c, "unknown_voxels": uv, "oracle": orc,
                      "from_unknown_voxels": c - uv, "from_oracle": c - orc,
                      "met": bool(c - uv >= -near and c - orc >= -of_oracle)})
    return cells


def target_rows(evals: list[dict], networks: list[str], views=(3, 5), near: float = 1.0,
                of_oracle: float = 3.0) -> tuple[list[list], dict[str, tuple[int, int]]]:
    """Report rows of :func:`target_cells` (network, object, views, coverage, unknown_voxels,
    oracle, the two differences, met) and, per network, (cells met, cells)."""
    rows, tally = [], {}
    for p in networks:
        for ev in evals:
            for c in target_cells(ev["summary"]["planners"], p, views, near, of_oracle):
                rows.append([p, ev["summary"]["object"], c["views"], _fmt(c["coverage"]),
                             _fmt(c["unknown_voxels"]), _fmt(c["oracle"]),
                             f"{c['from_unknown_voxels']:+.2f}", f"{c['from_oracle']:+.2f}",
                             "yes" if c["met"] else "no"])
                met, n = tally.get(p, (0, 0))
                tally[p] = (met + c["met"], n + 1)
    return rows, tally


# ------------------------------------------------------------ the trained networks compared

COMPARISON_COLUMNS = ["model", "split", "n_params", "epochs_run", "final_test_acc", "best_test_acc",
           "best_epoch", "final_test_top3", "final_train_acc", "seconds_per_epoch", "selected_on",
           "val_acc", "test_gain", "val_gain", "max_test_acc"]


def load_training_metrics(paths: list[Path]) -> list[dict]:
    """The ``metrics.json`` of each training (schema ``nbv-train-metrics/1``), in order."""
    rows = []
    for p in paths:
        m = read_json(p, what="training metrics")
        if m.get("schema") != "nbv-train-metrics/1":
            raise NBVError(f"{p}: not a training metrics file (schema {m.get('schema')!r})")
        rows.append(m)
    if not rows:
        raise NBVError("io.metrics: no training metrics files given")
    return rows


def seeded(metrics: list[dict]) -> bool:
    """Whether a network was trained more than once on a split (``train.dag_seeds``): the rows,
    curves and MLflow keys then name each training's seed."""
    keys = [(m["model"], m["split"]["kind"]) for m in metrics]
    return len(set(keys)) < len(keys)


def run_key(m: dict, with_seed: bool) -> str:
    """``<network>.<split>``, with ``.seed<S>`` when the comparison holds several seeds."""
    return f"{m['model']}.{m['split']['kind']}" + (f".seed{m.get('seed')}" if with_seed else "")


def comparison_rows(metrics: list[dict]) -> list[dict]:
    """One row per training: its size, length, accuracies and gain shares (chosen and final)."""
    out = []
    for m in metrics:
        out.append({
            "model": m["model"], "split": m["split"]["kind"], "seed": m.get("seed"),
            "n_params": m["n_params"],
            "epochs_run": m["epochs_run"], "final_test_acc": m["final"]["test_acc"],
            "best_test_acc": m["best"]["test_acc"], "best_epoch": m["best"]["epoch"],
            "final_test_top3": m["final"]["test_top3"], "final_train_acc": m["final"]["train_acc"],
            "seconds_per_epoch": m["seconds_per_epoch"],
            "selected_on": "val" if m.get("selected_on") == "validation objects" else "test",
            "val_acc": m["best"].get("val_acc"),
            "test_gain": m["best"].get("test_gain"), "val_gain": m["best"].get("val_gain"),
            "max_test_acc": (m.get("best_on_test") or m["best"])["test_acc"],
        })
    return out


def _cmp_fmt(k: str, v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.2f}" if k == "seconds_per_epoch" else f"{v:.4f}"
    return str(v)


def write_comparison(rows: list[dict], out: Path, with_seed: bool = False) -> None:
    """comparison.csv and comparison.md; ``with_seed``: a ``seed`` column after ``split``."""
    cols = COMPARISON_COLUMNS[:2] + ["seed"] * with_seed + COMPARISON_COLUMNS[2:]
    csv = [",".join(cols)] + [",".join(_cmp_fmt(k, r[k]) for k in cols) for r in rows]
    write_text(out / "comparison.csv", "\n".join(csv) + "\n")
    head = ["network", "split", *["seed"] * with_seed, "parameters", "epochs", "final test acc",
            "test acc (chosen)", "chosen epoch", "final test top-3", "final train acc", "s/epoch", "chosen on",
            "val acc (chosen)", "test gain share (chosen)", "val gain share (chosen)",
            "best test acc (any epoch)"]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [network_label(r["model"]), r["split"],
                 *[_cmp_fmt("seed", r["seed"])] * with_seed, f"{r['n_params']:,}",
                 str(r["epochs_run"]), *(_cmp_fmt(k, r[k]) for k in COMPARISON_COLUMNS[4:])]
        md.append("| " + " | ".join(cells) + " |")
    write_text(out / "comparison.md", "\n".join(md) + "\n")
