"""What the MLflow UI shows, read back through a real ``mlflow server``'s REST API: the experiment
carries the saved training view, run names say stage, network, split and trial, logged and
registered models carry network, preset and split (and a description), a stage logs only the
config groups it reads, ``compare`` logs Fig. 5 and the tables, and the report run holds REPORT.md
with every file it links. And in headless Chromium (Playwright; ``bash scripts/setup.sh --ui``):
the address nbv prints opens the runs table on the training runs and their curves, not MLflow
3.18's GenAI page."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow   # a training and evaluation store built once (~25 s): docs/testing.md

from .dagutil import BIN, kill_group, wait_healthy
from .test_mlflow_server import free_port
from .test_train import make_cfg, make_dataset, run, train_cfg


def rest(url: str, endpoint: str, body: dict | None = None, **query) -> dict:
    full = url + "/api/2.0/mlflow/" + endpoint + ("?" + urllib.parse.urlencode(query) if query else "")
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(full, data=data, headers={"Content-Type": "application/json"},
                                 method="POST" if body is not None else "GET")
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A results folder whose embedded store holds: two training runs (example and object split)
    and a two-trial sweep's worth of names, the compare run, a label-stage run and a report run."""
    root = tmp_path_factory.mktemp("ui")
    res = root / "results"
    env = {"NBV_RESULTS": str(res)}
    old = {k: os.environ.get(k) for k in ("NBV_RESULTS", "MLFLOW_TRACKING_URI", "NBV_PARENT_RUN_ID",
                                          "NBV_TRACKING", "NBV_INVOCATION")}
    for k in old:
        os.environ.pop(k, None)
    os.environ.update(env)
    try:
        index = make_dataset(root / "data", n_obj=3, n=20)
        outs = []
        for split in ("example", "object"):
            out = root / "train" / split / "voxnet"
            run(train_cfg(index, out, "voxnet", 1, f"train.split={split}",
                          "train.test_objects=[obj2]" if split == "object" else "train.split_seed=0"))
            outs.append(out / "metrics.json")
        from nbv.stages import compare

        compare.run(make_cfg(["experiment=quick", "tracking=true", f"io.out={root / 'train'}",
                              f"io.metrics=[{','.join(map(str, outs))}]"]))
        from nbv import tracking
        from nbv.app import to_dict

        with tracking.job_run("label", "quick", to_dict(make_cfg(["experiment=quick"])),
                              {"object": "obj0"}):
            pass
        # the report, on a tiny fake result set, beside the comparison (REPORT.md links it)
        from .test_evaluate import cfg_small, fake_eval_dirs
        from nbv.stages.report import run as report_run

        dirs = fake_eval_dirs(root)
        cfg = cfg_small("preset=quick", f"io.out={root / 'REPORT.md'}",
                        "eval.inputs=[" + ",".join(map(str, dirs)) + "]", "tracking=true")
        report_run(cfg)
    finally:
        for k, v in old.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)

    port = free_port()
    cmd = [str(BIN / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{res / 'mlflow.db'}",
           "--default-artifact-root", str(res / "mlartifacts"), "--host", "127.0.0.1",
           "--port", str(port), "--workers", "1"]
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, proc, root / "server.log")
        yield url, root
    finally:
        kill_group(proc)
        log.close()


def runs_by_name(url: str) -> tuple[str, dict[str, dict]]:
    exp = rest(url, "experiments/get-by-name", experiment_name="nbv-quick")["experiment"]
    runs = rest(url, "runs/search", {"experiment_ids": [exp["experiment_id"]],
                                     "max_results": 1000})["runs"]
    named: dict[str, list] = {}
    for r in runs:
        named.setdefault(r["info"]["run_name"], []).append(r)
    return exp, named


def test_experiment_opens_on_its_runs_and_run_names_are_distinct(store):
    url, _ = store
    exp, named = runs_by_name(url)
    tags = {t["key"]: t["value"] for t in exp.get("tags", [])}
    assert tags["mlflow.experimentKind"] == "custom_model_development"   # MLflow 3 UIs before 3.18
    from nbv.mlflow_store import VIEW_TAG, training_view_state

    assert json.loads(json.loads(tags[VIEW_TAG])["state"]) == training_view_state()
    assert "nbv-<preset>-<network>" in tags["mlflow.note.content"]
    assert {"train/voxnet/example", "train/voxnet/object", "compare", "label/obj0",
            "report"} <= set(named)
    job_runs = {n: rs for n, rs in named.items() if not n.startswith("workflow")}
    assert all(len(rs) == 1 for rs in job_runs.values()), {n: len(r) for n, r in job_runs.items()}


def test_only_the_runs_experiment_exists(store):
    """The jobs of the quick preset create ``nbv-quick`` and nothing else (MLflow's own
    ``Default`` aside): no empty ``nbv-paper``."""
    url, _ = store
    exps = rest(url, "experiments/search", {"max_results": 100})["experiments"]
    assert {e["name"] for e in exps} == {"Default", "nbv-quick"}


def test_models_are_named_after_network_preset_and_split(store):
    url, _ = store
    reg = rest(url, "registered-models/search", max_results=100)["registered_models"]
    assert {m["name"] for m in reg} == {"nbv-quick-voxnet", "nbv-quick-voxnet-object"}
    exp, named = runs_by_name(url)
    found = rest(url, "logged-models/search",
                 {"experiment_ids": [exp["experiment_id"]]}).get("models", [])
    assert {m["info"]["name"] for m in found} == {"voxnet-quick-example", "voxnet-quick-object"}


def test_a_stage_logs_only_the_config_groups_it_reads(store):
    url, _ = store
    _, named = runs_by_name(url)
    keys = {p["key"] for p in named["label/obj0"][0]["data"].get("params", [])}
    assert {k.split(".")[0] for k in keys} <= {"seed", "object", "sensor", "viewsphere", "grid",
                                               "oracle"}
    assert "oracle.s_cov" in keys and "sensor.width" in keys
    assert not any(k.startswith(("train.", "model.", "eval.", "paths.", "hydra.")) for k in keys)


def _artifacts(url: str, run_id: str, path: str = "") -> set[str]:
    out = set()
    files = rest(url, "artifacts/list", run_id=run_id, path=path).get("files", [])
    for f in files:
        out |= _artifacts(url, run_id, f["path"]) if f["is_dir"] else {f["path"]}
    return out


def test_compare_and_report_runs_carry_their_figures(store):
    url, root = store
    _, named = runs_by_name(url)
    comp = named["compare"][0]
    assert {"comparison.csv", "comparison.md", "curves.png"} <= _artifacts(url, comp["info"]["run_id"])
    metrics = {m["key"]: m["value"] for m in comp["data"]["metrics"]}
    m = json.loads((root / "train" / "example" / "voxnet" / "metrics.json").read_text())
    assert metrics["voxnet.example.best_test_acc"] == pytest.approx(m["best"]["test_acc"])
    hist = rest(url, "metrics/get-history", run_id=comp["info"]["run_id"],
                metric_key="voxnet.object.test_acc")["metrics"]
    assert [h["step"] for h in hist] == [1]

    rep = named["report"][0]
    arts = _artifacts(url, rep["info"]["run_id"])
    from nbv.stages.report import linked_files

    linked = {str(p) for p in linked_files(root / "REPORT.md")}
    assert {"report/fig6_coverage.png", "report/fig7_grids.png", "train/curves.png"} <= linked
    assert {"REPORT.md", *linked} <= arts
    assert "report/table1.csv" in arts
    assert np.isfinite(rep["data"]["metrics"][0]["value"])


def test_a_registered_model_describes_itself_and_gains_the_benchmarks_figures(store, monkeypatch):
    """The registry entry (and its version) says network, folder, split and the checkpoint's test
    figures from metrics.json; once a benchmark summary exists, the workflow's end
    (nbv.learn.registry.refresh_descriptions) adds that network's coverage figures."""
    url, root = store
    m = json.loads((root / "train" / "example" / "voxnet" / "metrics.json").read_text())
    got = rest(url, "registered-models/get", name="nbv-quick-voxnet")["registered_model"]
    desc = got["description"]
    assert desc.startswith("voxnet (") and "results folder `quick`" in desc
    assert f"test top-1 {m['best']['test_acc']:.3f}" in desc
    assert f"example split, {m['split']['n_train']} train / {m['split']['n_test']} test" in desc
    assert "Benchmark: not run yet" in desc
    ver = rest(url, "model-versions/get", name="nbv-quick-voxnet", version="1")["model_version"]
    assert ver["description"] == desc
    obj = rest(url, "registered-models/get", name="nbv-quick-voxnet-object")["registered_model"]
    assert "object split" in obj["description"]

    bench = root / "results" / "quick" / "benchmark"
    bench.mkdir(parents=True)
    rows = [{"views": v, "mean": 80.0 + v, "diff": 0.25, "diff_low": -0.5, "diff_high": 1.0,
             "wins": 5, "ties": 1, "losses": 2} for v in range(1, 11)]
    (bench / "summary.json").write_text(json.dumps({"baseline": "unknown_voxels", "n_objects": 8,
                                                    "n_episodes": 2, "coverage": {"voxnet": rows}}))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
    monkeypatch.setenv("NBV_RESULTS", str(root / "results"))
    from nbv.learn.registry import refresh_descriptions

    assert refresh_descriptions() == ["nbv-quick-voxnet"]       # the object split: no benchmark
    desc = rest(url, "registered-models/get", name="nbv-quick-voxnet")["registered_model"]["description"]
    assert "after 3 views 83.00 % (Δ unknown_voxels +0.25 [-0.50, +1.00], W/T/L 5/1/2)" in desc
    assert refresh_descriptions() == []                         # nothing new: nothing rewritten


UI_SETUP = "bash scripts/setup.sh --ui"


def chromium() -> tuple[object, str]:
    """Playwright's sync API and the system Chromium it drives; fails (does not skip) naming the
    set-up step when either is missing: the screenshot test is part of the slow suite."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail(f"the UI test needs Playwright (the `ui` extra): run `{UI_SETUP}`")
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if not exe:
        pytest.fail(f"the UI test needs a Chromium binary (Debian package `chromium`): run `{UI_SETUP}`")
    return sync_playwright, exe


# the browser's first visit: MLflow's assistant panel would open over a third of the page
QUIET_UI = ("localStorage.setItem('mlflow.assistant.fab.autoOpenedOnFirstLoad_v1', 'true');"
            "localStorage.setItem('mlflow.assistant.panelOpen_v1', 'false');")


def test_the_printed_address_opens_the_runs_table_with_the_training_curves(store, monkeypatch, tmp_path):
    """The address nbv.workflow.finished_message prints, opened in headless Chromium on a fresh
    profile: MLflow 3.18's model-training view (not the GenAI "Send your first trace" page), the
    training runs as rows of the runs table (not folded under their invocation's run), the
    per-epoch curves' section before the single-value charts; the page is saved as a PNG."""
    sync_playwright, exe = chromium()
    url, root = store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
    monkeypatch.setenv("NBV_TRACKING", "on")
    monkeypatch.setenv("NBV_RESULTS", str(root / "results"))
    from nbv.workflow import finished_message

    msg = finished_message("quick", {"preset": "quick", "meshes": None, "hydra": []},
                           results=root / "results")
    found = re.search(r"open (http://\S+)", msg)
    assert found, msg
    page_url = found.group(1)
    exp = rest(url, "experiments/get-by-name", experiment_name="nbv-quick")["experiment"]
    assert page_url.startswith(f"{url}/#/experiments/{exp['experiment_id']}/runs?")
    png = tmp_path / "mlflow_ui.png"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.add_init_script(QUIET_UI)
            page.goto(page_url)
            rows = page.locator("a", has_text=re.compile(r"^train/voxnet/(example|object)$"))
            rows.first.wait_for(timeout=90_000)
            page.get_by_text("Training curves (per epoch)").wait_for(timeout=60_000)
            page.get_by_text("test_acc", exact=True).first.wait_for(timeout=60_000)
            page.screenshot(path=str(png))
            body = page.inner_text("body")
            final = page.url
        finally:
            browser.close()
    assert "Send your first trace" not in body
    assert "workflowType=machine_learning" in final
    assert "Model registry" in body                  # the model-training sidebar
    names = set(re.findall(r"^(train/voxnet/\w+)$", body, re.M))
    assert names == {"train/voxnet/example", "train/voxnet/object"}, body[:3000]
    assert not re.search(r"^workflow ", body, re.M)   # no invocation run folding them
    assert "2 matching runs" in body
    charts = body[body.index("Training curves (per epoch)"):]   # the first chart section ...
    assert charts.index("\ntest_acc\n") < charts.index("Model metrics")  # ... holds the curves
    assert png.stat().st_size > 20_000
