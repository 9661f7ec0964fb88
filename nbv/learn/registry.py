"""The description of a registered model (MLflow's *Models* page and the model version's page):
the network, the results folder, the data and split, the training and its chosen checkpoint's
test figures, and the benchmark's coverage figures of that network once ``snakemake benchmark``
has written them (``results/<folder>/benchmark/summary.json``).

A training registers its model with the figures it knows (:func:`describe_version`); the
workflow's end (:func:`refresh_descriptions`, ``onsuccess``) rewrites the descriptions whose
benchmark figures have appeared since. The version's tag ``nbv.metrics`` names the training's
``metrics.json`` the description is made from.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .. import mlflow_store

METRICS_TAG = "nbv.metrics"


def benchmark_figures(summary: dict, planner: str, views: tuple[int, ...] = (3, 5)) -> str | None:
    """``planner``'s coverage after ``views`` views in a benchmark summary
    (``nbv-benchmark/1``), with its difference to the baseline and wins/ties/losses; None when the
    benchmark did not run that planner."""
    cov = summary.get("coverage", {})
    if planner not in cov:
        return None
    parts = []
    for v in views:
        rows = [r for r in cov[planner] if r.get("views") == v]
        if rows:
            r = rows[0]
            parts.append(f"after {v} views {r['mean']:.2f} % (Δ {summary.get('baseline', 'baseline')} "
                         f"{r['diff']:+.2f} [{r['diff_low']:+.2f}, {r['diff_high']:+.2f}], "
                         f"W/T/L {r['wins']}/{r['ties']}/{r['losses']})")
    if not parts:
        return None
    return (f"Benchmark ({summary.get('n_objects', '?')} test objects, "
            f"{summary.get('n_episodes', '?')} episodes each): " + "; ".join(parts) + ".")


def model_description(m: dict, results: Path | None = None) -> str:
    """The description of the model a training's ``metrics.json`` (``m``) registered; with the
    benchmark's figures of its network when ``results/<folder>/benchmark/summary.json`` has them
    (``results``: the results root, :func:`nbv.mlflow_store.results_root` by default)."""
    results = mlflow_store.results_root() if results is None else Path(results)
    sp = m.get("split") or {}
    best = m.get("best") or {}
    n_params = m.get("n_params")
    lines = [f"{m['model']} ({f'{n_params:,} parameters, ' if n_params else ''}"
             f"conf/model/{m['model']}.yaml) trained in results folder `{m['preset']}`."]
    data = f"Data: {sp.get('kind', '?')} split, {sp.get('n_train', '?')} train / {sp.get('n_test', '?')} test examples"
    if sp.get("n_val"):
        data += f", {sp['n_val']} validation examples"
    if sp.get("val_objects"):
        data += f" (validation objects {', '.join(map(str, sp['val_objects']))})"
    if sp.get("test_objects"):
        data += f" (test objects {', '.join(map(str, sp['test_objects']))})"
    lines.append(data + ".")
    if best:
        chosen = (f"Checkpoint: epoch {best.get('epoch')} of {m.get('epochs_run', '?')}, chosen by "
                  f"{m.get('selected_by', '?')} on the {m.get('selected_on', '?')}; test top-1 "
                  f"{best['test_acc']:.3f}")
        if best.get("test_top3") is not None:
            chosen += f", top-3 {best['test_top3']:.3f}"
        if best.get("test_gain") is not None:
            chosen += f", gain share {best['test_gain']:.3f}"
        lines.append(chosen + ".")
    bench = results / str(m["preset"]) / "benchmark" / "summary.json"
    fig = None
    if sp.get("kind", "example") == "example" and bench.is_file():
        try:
            fig = benchmark_figures(json.loads(bench.read_text()), str(m["model"]))
        except (ValueError, KeyError, TypeError):
            fig = None
    lines.append(fig + f" (`{bench}`)" if fig else
                 "Benchmark: not run yet for this folder (`snakemake benchmark`).")
    if m.get("mlflow_run_id"):
        lines.append(f"Training run: {m['mlflow_run_id']}.")
    return "\n\n".join(lines)


def describe_version(name: str, version: str | int, m: dict, metrics_path: Path) -> str:
    """Set the description of registered model ``name`` and of its ``version`` from the
    training's metrics ``m`` (its file ``metrics_path``, kept as the version's tag
    :data:`METRICS_TAG`); returns the description."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    text = model_description(m)
    retry = mlflow_store.retry
    retry(lambda: client.set_model_version_tag(name, str(version), METRICS_TAG,
                                               str(Path(metrics_path).resolve())))
    retry(lambda: client.update_model_version(name, str(version), description=text))
    retry(lambda: client.update_registered_model(name, description=text))
    return text


def refresh_descriptions() -> list[str]:
    """Rewrite the description of each ``nbv-*`` registered model whose latest version's
    ``metrics.json`` (tag :data:`METRICS_TAG`) now gives another one (the benchmark has run since);
    returns the names rewritten."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    retry = mlflow_store.retry
    done = []
    for rm in retry(lambda: client.search_registered_models(filter_string="name LIKE 'nbv-%'",
                                                            max_results=1000)):
        versions = retry(lambda: client.search_model_versions(f"name = '{rm.name}'"))
        if not versions:
            continue
        v = max(versions, key=lambda x: int(x.version))
        path = Path(v.tags.get(METRICS_TAG, ""))
        if not v.tags.get(METRICS_TAG) or not path.is_file():
            continue
        try:
            m: dict[str, Any] = json.loads(path.read_text())
            text = model_description(m)
        except (ValueError, KeyError, TypeError):
            continue
        if text != (rm.description or "") or text != (v.description or ""):
            describe_version(rm.name, v.version, m, path)
            done.append(rm.name)
    return done
