"""The tracking journal: per-object jobs of a workflow write their runs as JSON records without
importing MLflow, and a flush logs them as ordinary runs (times, params, metrics, tags, artifacts,
parent) or, for a job that was killed, as KILLED runs; a job that still runs waits."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from .dagutil import REPO

ENV_KEYS = ("NBV_RESULTS", "MLFLOW_TRACKING_URI", "NBV_PARENT_RUN_ID", "NBV_TRACKING",
            "NBV_INVOCATION", "NBV_TRACKING_JOURNAL")


@pytest.fixture
def results(tmp_path, monkeypatch):
    for k in ENV_KEYS:
        monkeypatch.delenv(k, raising=False)
    res = tmp_path / "results"
    monkeypatch.setenv("NBV_RESULTS", str(res))
    monkeypatch.setenv("NBV_INVOCATION", "inv-test")
    return res


JOB = textwrap.dedent("""
    import sys, time
    from nbv import tracking
    art = sys.argv[1]
    with tracking.job_run("label", "quick", {"seed": 3, "oracle": {"gap": 0.005}, "io": {"out": "x"}},
                          {"object": "box"}, journal=True) as r:
        r.metrics({"examples": 7.0})
        r.metrics({"loss": 0.5}, step=2)
        r.file_ref("shard", art)
        r.artifact(art)
        if sys.argv[2] == "hang":
            print("started", flush=True)
            time.sleep(600)
    print("mlflow" in sys.modules, flush=True)
""")


def job(res: Path, art: Path, mode: str = "ok", invocation: str = "inv-test", driver=None):
    env = {**os.environ, "NBV_RESULTS": str(res), "NBV_TRACKING_JOURNAL": "1",
           "NBV_INVOCATION": invocation}
    if driver is not None:                 # the workflow (Snakemake) process the job belongs to
        from nbv.app import process_start

        env.update(NBV_DRIVER_PID=str(driver.pid), NBV_DRIVER_START=process_start(driver.pid),
                   NBV_DRIVER_HOST=__import__("socket").gethostname())
    cmd = [sys.executable, "-c", JOB, str(art), mode]
    if mode == "hang":
        return subprocess.Popen(cmd, cwd=REPO, env=env, text=True, stdout=subprocess.PIPE)
    return subprocess.run(cmd, cwd=REPO, env=env, text=True, capture_output=True, timeout=120)


def runs(res: Path):
    from mlflow.tracking import MlflowClient

    c = MlflowClient(f"sqlite:///{res / 'mlflow.db'}")
    return c, c.search_runs([e.experiment_id for e in c.search_experiments()])


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_a_journalled_job_skips_mlflow_and_its_flush_logs_the_run(results, tmp_path):
    from nbv import journal

    art = tmp_path / "box.json"
    art.write_text('{"n": 7}')
    p = job(results, art)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "False"                  # the job never imported MLflow
    recs = sorted(journal.journal_dir().glob("*.json"))
    assert len(recs) == 1
    rec = json.loads(recs[0].read_text())
    assert rec["status"] == "FINISHED" and rec["end_ms"] >= rec["start_ms"]
    assert not (results / "mlflow.db").exists()

    assert journal.flush_journal() == 1
    assert not list(journal.journal_dir().glob("*.json"))
    client, found = runs(results)
    by_rule = {r.data.tags["nbv.rule"]: r for r in found}
    assert set(by_rule) == {"label", "workflow"}        # the run and its invocation's parent
    r = by_rule["label"]
    assert r.info.status == "FINISHED" and r.info.run_name == "label/box"
    assert r.info.start_time == rec["start_ms"] and r.info.end_time == rec["end_ms"]
    assert r.data.tags["mlflow.parentRunId"] == by_rule["workflow"].info.run_id
    assert r.data.tags["nbv.wildcard.object"] == "box" and r.data.tags["nbv.invocation"] == "inv-test"
    assert r.data.params == {"seed": "3", "oracle.gap": "0.005"}     # stage_params, as live
    assert r.data.metrics["examples"] == 7.0 and r.data.metrics["job_seconds"] >= 0
    assert [m.step for m in client.get_metric_history(r.info.run_id, "loss")] == [2]
    assert r.data.tags["output.shard.bytes"] == "8" and len(r.data.tags["output.shard.sha256"]) == 64
    assert [a.path for a in client.list_artifacts(r.info.run_id)] == ["box.json"]
    assert journal.flush_journal() == 0                # nothing twice


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_a_killed_job_is_logged_killed_and_a_running_one_waits(results, tmp_path):
    from nbv import journal

    art = tmp_path / "box.json"
    art.write_text("{}")
    procs = [job(results, art, "hang") for _ in range(2)]
    try:
        for p in procs:
            assert p.stdout.readline().strip() == "started"
        procs[0].kill()
        procs[0].wait(timeout=30)
        assert journal.flush_journal() == 1            # the killed one; the other still runs
        assert len(list(journal.journal_dir().glob("*.json"))) == 1
        _, found = runs(results)
        killed = [r for r in found if r.data.tags["nbv.rule"] == "label"]
        assert [r.info.status for r in killed] == ["KILLED"]
        assert killed[0].data.tags["nbv.pid"] == str(procs[0].pid)
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=30)
    assert journal.flush_journal() == 1
    _, found = runs(results)
    assert sorted(r.info.status for r in found if r.data.tags["nbv.rule"] == "label") == ["KILLED"] * 2


def test_a_flush_interrupted_after_creating_the_run_does_not_log_it_twice(results, tmp_path):
    from nbv import journal, mlflow_store

    art = tmp_path / "box.json"
    art.write_text("{}")
    assert job(results, art).returncode == 0
    rec_path = next(journal.journal_dir().glob("*.json"))
    rec = json.loads(rec_path.read_text())
    # the state a flush leaves when killed right after create_run: the record names the run
    mlflow_store.open_store()
    from mlflow.tracking import MlflowClient

    exp = mlflow_store.ensure_experiment("nbv-quick")
    rec["run_id"] = MlflowClient().create_run(exp, start_time=rec["start_ms"]).info.run_id
    rec_path.write_text(json.dumps(rec))
    assert journal.flush_journal() == 1
    _, found = runs(results)
    labels = [r for r in found if r.data.tags.get("nbv.rule") == "label"]
    assert len(labels) == 1 and labels[0].info.run_id == rec["run_id"]
    assert labels[0].info.status == "FINISHED" and labels[0].data.metrics["examples"] == 7.0


def test_without_the_journal_a_job_logs_at_once(results, tmp_path):
    from nbv import journal, tracking

    with tracking.job_run("prepare", "quick", {"seed": 0}, {"object": "box"}, journal=True) as r:
        assert isinstance(r, tracking.Run)
    assert not journal.journal_dir().exists()
    _, found = runs(results)
    assert [r.info.status for r in found if r.data.tags["nbv.rule"] == "prepare"] == ["FINISHED"]


def test_a_killed_invocations_parent_is_ended_killed_by_the_next_invocations_flush(results, tmp_path):
    """A Snakemake killed before any flush leaves only records; the next invocation's flush
    creates the killed invocation's parent run. It carries that invocation's driver (not the
    flushing one's) and is KILLED at once; the parent of an invocation that still runs stays
    RUNNING with its own driver's pid, for that invocation to end."""
    from nbv import journal, tracking

    art = tmp_path / "box.json"
    art.write_text("{}")
    dead, live = (subprocess.Popen(["sleep", "600"]) for _ in range(2))
    try:
        assert job(results, art, invocation="inv-killed", driver=dead).returncode == 0
        assert job(results, art, invocation="inv-live", driver=live).returncode == 0
        dead.kill()
        dead.wait(timeout=30)
        me = subprocess.Popen(["sleep", "600"])       # the flushing invocation's own driver
        try:
            from nbv.app import process_start

            os.environ.update(NBV_DRIVER_PID=str(me.pid), NBV_DRIVER_START=process_start(me.pid),
                              NBV_DRIVER_HOST=__import__("socket").gethostname())
            assert journal.flush_journal() == 2
        finally:
            for k in ("NBV_DRIVER_PID", "NBV_DRIVER_START", "NBV_DRIVER_HOST"):
                os.environ.pop(k, None)
            me.kill()
            me.wait(timeout=30)
        _, found = runs(results)
        parents = {r.data.tags["nbv.invocation"]: r for r in found if r.data.tags["nbv.rule"] == "workflow"}
        assert set(parents) == {"inv-killed", "inv-live"}
        assert parents["inv-killed"].info.status == "KILLED"
        assert parents["inv-killed"].data.tags["nbv.pid"] == str(dead.pid)
        assert parents["inv-live"].info.status == "RUNNING"
        assert parents["inv-live"].data.tags["nbv.pid"] == str(live.pid)
        assert all("nbv.targets" not in r.data.tags for r in parents.values())
        children = [r for r in found if r.data.tags["nbv.rule"] == "label"]
        assert sorted(r.data.tags["mlflow.parentRunId"] for r in children) == \
            sorted(r.info.run_id for r in parents.values())
    finally:
        for p in (dead, live):
            p.kill()
            p.wait(timeout=30)
    # once the live invocation's driver is gone, the next start marks its parent KILLED too
    assert parents["inv-live"].info.run_id in tracking.mark_killed_runs()


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_the_training_logs_the_journal_in_a_child_process_beside_its_work(results, tmp_path,
                                                                           monkeypatch):
    """``flush="background"`` (the training's run): the records other jobs left are logged by a
    ``python -m nbv.tracking flush`` child while the job's body runs, and the job waits for it;
    the job's own run is logged at once. A journalled job after it (an evaluation) leaves its
    record for the workflow's end, which ``python -m nbv.tracking flush`` also logs."""
    from nbv import journal, tracking

    art = tmp_path / "box.json"
    art.write_text("{}")
    assert job(results, art).returncode == 0
    assert len(list(journal.journal_dir().glob("*.json"))) == 1
    monkeypatch.setenv("NBV_TRACKING_JOURNAL", "1")
    started = []
    real = tracking.flush_journal_in_background

    def spy():
        p = real()
        started.append(p)
        return p

    monkeypatch.setattr(tracking, "flush_journal_in_background", spy)
    with tracking.job_run("train", "quick", {"seed": 0}, {"model": "m"}, flush="background") as r:
        assert isinstance(r, tracking.Run)
        assert len(started) == 1 and started[0] is not None
    assert started[0].returncode == 0                   # waited for before the job ended
    assert not list(journal.journal_dir().glob("*.json"))
    _, found = runs(results)
    assert sorted(r.data.tags["nbv.rule"] for r in found) == ["label", "train", "workflow"]

    with tracking.job_run("evaluate", "quick", {"seed": 0}, {"object": "box"}, journal=True) as r:
        assert isinstance(r, journal.JournalRun)
        r.metrics({"coverage": 0.9})
    p = subprocess.run([sys.executable, "-m", "nbv.tracking", "flush"], cwd=REPO, text=True,
                       capture_output=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "logged 1 journalled run", p.stderr
    _, found = runs(results)
    ev = [r for r in found if r.data.tags["nbv.rule"] == "evaluate"]
    assert len(ev) == 1 and ev[0].data.metrics["coverage"] == 0.9
    assert tracking.flush_journal_in_background() is None      # nothing left to log


def test_the_workflow_start_creates_only_its_folders_experiments_with_the_training_view(results):
    """onstart (nbv.tracking.workflow_start) on a new store: the experiment of the folder the
    invocation writes and MLflow's own ``Default``, no empty ``nbv-paper``; the experiment carries
    the saved view MLflow 3.18's UI opens (nbv.mlflow_store.VIEW_TAG: the training runs' filter,
    a sort that shows them flat, the per-epoch curves' section first)."""
    from nbv import mlflow_store, tracking

    assert tracking.workflow_start("all", ["quick"]) == "inv-test"
    c, _ = runs(results)
    exps = {e.name: e for e in c.search_experiments()}
    assert set(exps) == {"Default", "nbv-quick"}
    view = json.loads(exps["nbv-quick"].tags[mlflow_store.VIEW_TAG])
    assert view["name"] == "nbv: training curves" and isinstance(view["createdAt"], int)
    state = json.loads(view["state"])
    assert state["searchFilter"] == "tags.nbv.rule = 'train'"
    assert state["orderByKey"] == "metrics.`best_test_acc`"      # not start_time: flat rows
    first = state["compareRunSections"][0]
    assert first["name"] == "Training curves (per epoch)" and state["isAccordionReordered"]
    in_first = [ch["metricKey"] for ch in state["compareRunCharts"]
                if ch["metricSectionId"] == first["uuid"]]
    assert in_first[:3] == ["test_acc", "val_gain", "train_acc"]
    assert {ch["type"] for ch in state["compareRunCharts"] if ch["metricKey"] in in_first} == {"LINE"}
    assert "best_test_acc" not in in_first
    # an experiment whose view is stale (or missing) gets it back; a current one is left alone
    eid = exps["nbv-quick"].experiment_id
    c.set_experiment_tag(eid, mlflow_store.VIEW_TAG, "{}")
    mlflow_store.ensure_experiment("nbv-quick")
    again = c.get_experiment(eid).tags[mlflow_store.VIEW_TAG]
    assert json.loads(json.loads(again)["state"]) == state
    mlflow_store.ensure_experiment("nbv-quick")
    assert c.get_experiment(eid).tags[mlflow_store.VIEW_TAG] == again


def test_a_registered_models_description_names_network_data_and_figures(tmp_path):
    """nbv.learn.registry.model_description: network, folder, split sizes, the chosen checkpoint's
    test figures; the benchmark's coverage of that network once its summary.json exists."""
    from nbv.learn.registry import model_description

    m = {"model": "nbvnet", "preset": "quick", "n_params": 1581996, "epochs_run": 12,
         "selected_by": "val_gain", "selected_on": "validation objects", "mlflow_run_id": "abc",
         "split": {"kind": "example", "n_train": 3763, "n_test": 941, "n_val": 890,
                   "val_objects": ["033_spatula"]},
         "best": {"epoch": 11, "test_acc": 0.40701, "test_top3": 0.69394, "test_gain": 0.74385}}
    text = model_description(m, tmp_path)
    assert text.startswith("nbvnet (1,581,996 parameters, conf/model/nbvnet.yaml) trained in "
                           "results folder `quick`.")
    assert "example split, 3763 train / 941 test examples, 890 validation examples" in text
    assert "epoch 11 of 12, chosen by val_gain on the validation objects; test top-1 0.407, " \
           "top-3 0.694, gain share 0.744." in text
    assert "Benchmark: not run yet" in text
    row = lambda v, mean: {"views": v, "mean": mean, "diff": -1.5, "diff_low": -2.25,  # noqa: E731
                           "diff_high": 0.5, "wins": 12, "ties": 3, "losses": 18}
    bench = tmp_path / "quick" / "benchmark"
    bench.mkdir(parents=True)
    (bench / "summary.json").write_text(json.dumps({
        "baseline": "unknown_voxels", "n_objects": 33, "n_episodes": 10,
        "coverage": {"nbvnet": [row(v, 90.0 + v) for v in range(1, 11)]}}))
    text = model_description(m, tmp_path)
    assert ("Benchmark (33 test objects, 10 episodes each): after 3 views 93.00 % (Δ unknown_voxels "
            "-1.50 [-2.25, +0.50], W/T/L 12/3/18); after 5 views 95.00 %") in text
    other = model_description({**m, "model": "voxnet"}, tmp_path)     # not that network's run
    assert "not run yet" in other and "93.00" not in other
