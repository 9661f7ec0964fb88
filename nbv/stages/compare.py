"""Compare trained networks: a table (CSV + Markdown) and the accuracy curves of the paper's Fig. 5.

``python -m nbv.stages.compare 'io.metrics=[results/quick/train/example/nbvnet/metrics.json]'
io.out=results/quick/train`` (the workflow adds the folder's overrides; ``preset=`` names the
MLflow experiment)

Writes ``comparison.csv``, ``comparison.md`` and ``curves.png`` (test accuracy solid, training
accuracy dashed, one colour per network; per training when a network was trained with several
seeds, ``train.dag_seeds``, whose rows then name their seed) into ``io.out``, and logs an MLflow
run ``compare`` in ``nbv-<preset>`` (``tracking=false``: none) with the three files as artifacts,
each network's accuracy curves as step metrics (``<network>.<split>.test_acc`` ...) and its
chosen figures as metrics. The table logic is :mod:`nbv.tables`', the figure :mod:`nbv.figures`'.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from .. import tracking
from ..app import clean_errors, hydra_app, need
from ..figures import plot_training_curves
from ..tables import comparison_rows, load_training_metrics, run_key, seeded, write_comparison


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


@clean_errors
def run(cfg: DictConfig) -> Path:
    out = Path(need(cfg, "io.out"))
    metrics = load_training_metrics([Path(p) for p in need(cfg, "io.metrics")])
    out.mkdir(parents=True, exist_ok=True)
    rows = comparison_rows(metrics)
    write_comparison(rows, out, with_seed=seeded(metrics))
    # Fig. 5 shows one curve per network: the example split where there is one
    ex = [m for m in metrics if m["split"]["kind"] == "example"] or metrics
    plot_training_curves(ex, out, preset=str(cfg.preset))
    with tracking.job_run("compare", str(cfg.preset), enabled=bool(cfg.tracking),
                          journal=True) as run_:
        if run_ is not None:
            log_comparison(run_, metrics, rows, out)
    return out


@hydra_app
def main(cfg: DictConfig) -> None:
    print((run(cfg) / "comparison.md").read_text(), end="")


if __name__ == "__main__":
    main()
