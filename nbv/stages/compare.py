"""Compare trained networks: a table (CSV + Markdown) and the accuracy curves of the paper's Fig. 5.

    python -m nbv.stages.compare --preset quick --out results/quick/train \
        results/quick/train/*/*/metrics.json

Writes ``comparison.csv``, ``comparison.md`` and ``curves.png`` (test accuracy solid, training
accuracy dashed, one colour per network; per training when a network was trained with several
seeds, ``train.dag_seeds``, whose rows then name their seed) into ``--out``. With ``--preset``
the job logs an MLflow run ``compare`` in ``nbv-<preset>`` with the three files as artifacts,
each network's accuracy curves as step metrics (``<network>.<split>.test_acc`` ...) and its
chosen figures as metrics.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .. import tracking
from ..app import watch_driver
from ..io import NBVError, atomic_path, read_json, write_text

COLUMNS = ["model", "split", "n_params", "epochs_run", "final_test_acc", "best_test_acc",
           "best_epoch", "final_test_top3", "final_train_acc", "seconds_per_epoch", "selected_on",
           "val_acc", "test_gain", "val_gain", "max_test_acc"]
LABELS = {"nbvnet": "NBV-Net", "nbvnet_stride2": "NBV-Net (stride 2)", "voxnet": "VoxNet",
          "fc": "FC", "viewnet": "ViewNet"}


def load(paths: list[Path]) -> list[dict]:
    rows = []
    for p in paths:
        m = read_json(p, what="training metrics")
        if m.get("schema") != "nbv-train-metrics/1":
            raise NBVError(f"{p}: not a training metrics file (schema {m.get('schema')!r})")
        rows.append(m)
    if not rows:
        raise NBVError("nbv.compare: no metrics files given")
    return rows


def seeded(metrics: list[dict]) -> bool:
    """Whether a network was trained more than once on a split (``train.dag_seeds``): the rows,
    curves and MLflow keys then name each training's seed."""
    keys = [(m["model"], m["split"]["kind"]) for m in metrics]
    return len(set(keys)) < len(keys)


def run_key(m: dict, with_seed: bool) -> str:
    """``<network>.<split>``, with ``.seed<S>`` when the comparison holds several seeds."""
    return f"{m['model']}.{m['split']['kind']}" + (f".seed{m.get('seed')}" if with_seed else "")


def table(metrics: list[dict]) -> list[dict]:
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


def _fmt(k: str, v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.2f}" if k == "seconds_per_epoch" else f"{v:.4f}"
    return str(v)


def write_tables(rows: list[dict], out: Path, with_seed: bool = False) -> None:
    """comparison.csv and comparison.md; ``with_seed``: a ``seed`` column after ``split``."""
    cols = COLUMNS[:2] + ["seed"] * with_seed + COLUMNS[2:]
    csv = [",".join(cols)] + [",".join(_fmt(k, r[k]) for k in cols) for r in rows]
    write_text(out / "comparison.csv", "\n".join(csv) + "\n")
    head = ["network", "split", *["seed"] * with_seed, "parameters", "epochs", "final test acc",
            "test acc (chosen)", "chosen epoch", "final test top-3", "final train acc", "s/epoch", "chosen on",
            "val acc (chosen)", "test gain share (chosen)", "val gain share (chosen)",
            "best test acc (any epoch)"]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [LABELS.get(r["model"], r["model"]), r["split"],
                 *[_fmt("seed", r["seed"])] * with_seed, f"{r['n_params']:,}",
                 str(r["epochs_run"]), *(_fmt(k, r[k]) for k in COLUMNS[4:])]
        md.append("| " + " | ".join(cells) + " |")
    write_text(out / "comparison.md", "\n".join(md) + "\n")


def plot_curves(metrics: list[dict], out: Path, preset: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    with_seed = seeded(metrics)
    for i, m in enumerate(metrics):
        h, c = m["history"], f"C{i % 10}"
        label = LABELS.get(m["model"], m["model"]) + (f" seed {m.get('seed')}" if with_seed else "")
        ax.plot(h["epoch"], h["test_acc"], color=c, lw=1.6, label=f"{label} test")
        ax.plot(h["epoch"], h["train_acc"], color=c, lw=1.0, ls="--", label=f"{label} train")
    splits = sorted({m["split"]["kind"] for m in metrics})
    where = f"{preset} preset, " if preset else ""
    ax.set(xlabel="epoch", ylabel="accuracy (top-1)", ylim=(0, 1),
           title=f"Training and test accuracy ({where}{'/'.join(splits)} split)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    with atomic_path(out / "curves.png") as tmp:
        fig.savefig(tmp, dpi=130, format="png")
    plt.close(fig)


def log_comparison(run, metrics: list[dict], rows: list[dict], out: Path) -> None:
    """The compare job's MLflow run: the tables and Fig. 5 as artifacts, every network's curves as
    step metrics and its chosen figures as metrics, keyed ``<network>.<split>.<metric>``."""
    for f in ("comparison.csv", "comparison.md", "curves.png"):
        run.artifact(out / f)
    with_seed = seeded(metrics)
    for m in metrics:
        key = run_key(m, with_seed)
        h = m["history"]
        for i, ep in enumerate(h["epoch"]):
            run.metrics({f"{key}.{k}": h[k][i] for k in ("train_acc", "test_acc", "val_gain")
                         if k in h and i < len(h[k])}, step=int(ep))
    run.metrics({f"{run_key(m, with_seed)}.{k}": r[k] for m, r in zip(metrics, rows)
                 for k in ("best_test_acc", "max_test_acc", "test_gain", "val_gain")
                 if r.get(k) is not None})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nbv.stages.compare",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="folder for comparison.* and curves.png")
    ap.add_argument("--preset", default=None,
                    help="results folder: log the comparison as an MLflow run of nbv-<preset>")
    ap.add_argument("metrics", nargs="+", type=Path, help="metrics.json of each trained network")
    a = ap.parse_args(argv)
    watch_driver()
    try:
        metrics = load(a.metrics)
        a.out.mkdir(parents=True, exist_ok=True)
        rows = table(metrics)
        write_tables(rows, a.out, with_seed=seeded(metrics))
        # Fig. 5 shows one curve per network: the example split where there is one
        ex = [m for m in metrics if m["split"]["kind"] == "example"] or metrics
        plot_curves(ex, a.out, preset=a.preset)
        with tracking.job_run("compare", a.preset or "", enabled=a.preset is not None,
                              journal=True) as run:
            if run is not None:
                log_comparison(run, metrics, rows, a.out)
    except NBVError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print((a.out / "comparison.md").read_text(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
