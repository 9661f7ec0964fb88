"""Every script in ``benchmarks/`` runs, with arguments small enough for the test suite, and
reports figures that look right. Each writes its result file into a temporary folder
(``--out``), never into ``benchmarks/results/``.

The scripts that train on a whole dataset or time the whole DAG run their reporting code on
fixtures made here: ``quick_dag.py --from`` reads a stub finished run's folder;
``quick_seeds.py`` and ``paper_targets.py`` skip every step whose outputs exist, so a stub work
folder (metrics and evaluation summaries) takes them straight to their tables;
``paper_seeds.py`` reads ``paper_targets.py``'s stub results.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
BENCH = REPO / "benchmarks"
PY = str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv" / "bin" / "python").is_file() \
    else sys.executable
HELD_OUT = ("006_mustard_bottle", "035_power_drill", "038_padlock")


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("bench")


@pytest.fixture(scope="module", autouse=True)
def committed_results_untouched():
    """No script writes into benchmarks/results/ while these tests run."""
    def listing():
        return {p.name: p.stat().st_mtime_ns for p in (BENCH / "results").glob("*")}

    before = listing()
    yield
    assert listing() == before


def bench(name: str, *args, work: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    """Run ``benchmarks/<name>.py`` with ``args`` and ``--out <work>/out``; it must succeed."""
    env = {**os.environ, "NBV_TRACKING": "off", "NBV_RESULTS": str(work / "mlflow"),
           "OMP_NUM_THREADS": "1"}
    p = subprocess.run([PY, str(BENCH / f"{name}.py"), *map(str, args), "--out", str(work / "out")],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"benchmarks/{name}.py failed:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p


def result(work: Path, name: str) -> tuple[str, dict]:
    """The text and the JSON figures of ``<work>/out/<name>.md`` (:func:`record.write`)."""
    t = (work / "out" / f"{name}.md").read_text()
    assert t.startswith(f"# benchmarks/{name}.py") and "- machine: " in t and "- command: `" in t
    return t, json.loads(t[t.index("```json") + len("```json"):t.rindex("```")])


def last_json(p: subprocess.CompletedProcess) -> dict:
    return json.loads(p.stdout.strip().splitlines()[-1])


def dump(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


# --- scripts that measure, with tiny arguments --------------------------------------------

def test_train(work):
    p = bench("train", "--models", "nbvnet", "--examples", 16, "--batch", 8, "--threads", 1,
              "--steps", 1, "--fastest-of", 1, "--latency-runs", 2, "--ema", 0.99, "--ema-reps", 1,
              "--baseline-steps", 1, "--name", "train", work=work)
    res = last_json(p)
    _, fig = result(work, "train")
    assert fig == res
    assert res["params"] == {"nbvnet": 1_581_996}
    assert res["examples"] == 16 and res["batch"] == 8 and res["epoch_extrapolated"]
    assert res["epoch_s"]["nbvnet"] > 0 and res["baseline_epoch_s"]["nbvnet"] > 0
    assert res["latency_ms"]["nbvnet"] > 0 and res["ema"]["nbvnet"]["decay"] == 0.99
    assert set(res["gemm_gflops"]) == {"fp32"}          # no bf16 rate for an fp32 run
    assert res["floor_epoch_s"]["nbvnet"]["fp32"] > 0 and res["epoch_over_floor"]["nbvnet"] > 0
    assert re.search(r"nbvnet +[0-9.]+ s/epoch \(scaled\) = [0-9.]+ x the fp32 compute floor",
                     p.stdout)


@pytest.fixture(scope="module")
def mug(work) -> Path:
    """The quick preset's 025_mug, prepared (mesh.ply, surface.npz) in ``<work>/objects``."""
    out = work / "objects" / "025_mug"
    subprocess.run([PY, "-m", "nbv.stages.prepare", "experiment=quick", "object=025_mug",
                    f"io.out={out}"], cwd=REPO, check=True, capture_output=True,
                   env={**os.environ, "NBV_TRACKING": "off"})
    return work / "objects"


def test_evaluate(work, mug):
    p = bench("evaluate", "--object", "025_mug", "--objects", mug, "--train", work / "no_train",
              "--models", "nbvnet", "--states", 3, "--repeats", 1, "--budget", 2,
              "eval.n_episodes=2", work=work)
    res = last_json(p)
    assert result(work, "evaluate")[1] == res
    assert res["object"] == "025_mug" and res["states"] == 3 and res["episode_views"] == 2
    assert res["network_sources"] == {"nbvnet": "random init (no checkpoint)"}
    assert set(res["median_decision_ms"]) == {"nbvnet", "unknown_voxels", "entropy_ig", "oracle",
                                              "oracle_free", "random"}
    assert all(v > 0 for v in res["median_decision_ms"].values())
    assert 0 < res["episode_s_median"] <= res["episode_s_max"]
    assert "episode of 2 next-best views with nbvnet" in p.stdout
    # the compute floor and the share of unknown_voxels' decision, measured in this run
    assert res["forward_mflop"]["nbvnet"] == pytest.approx(50.03, abs=0.01)
    assert res["gemm_gflops"] >= res["gemm_gflops_median"] > 0
    assert res["floor_ms"]["nbvnet"] == pytest.approx(
        res["forward_mflop"]["nbvnet"] / res["gemm_gflops"], rel=1e-9)
    assert res["decision_over_floor"]["nbvnet"] == pytest.approx(
        res["median_decision_ms"]["nbvnet"] / res["floor_ms"]["nbvnet"], rel=1e-9)
    assert res["share_of_unknown_voxels"]["nbvnet"] == pytest.approx(
        res["median_decision_ms"]["nbvnet"] / res["median_decision_ms"]["unknown_voxels"], rel=1e-9)
    assert re.search(r"NBV-Net decision / unknown_voxels decision = [0-9.]+ \(target <= 0.1: "
                     r"(met|NOT met)\); [0-9.]+ x its compute floor", p.stdout)
    assert re.search(r"nbvnet: forward 50.0 MFLOP, floor [0-9.]+ ms; decision [0-9.]+ ms = "
                     r"[0-9.]+ x the floor", p.stdout)


def test_decision(work):
    """Every path of one NBV-Net decision on the recorded grids: the same argmax as the plain
    forward, scores equal to float32 rounding, the rule's path among them."""
    p = bench("decision", "--repeats", 1, "--no-cold-build", work=work)
    res = last_json(p)
    assert result(work, "decision")[1] == res
    assert res["grids"] == 12 and res["cold_build_s"] is None
    assert {"torch", "torch_inference", "torch_mkldnn", "jit_frozen", "numpy"} <= set(
        res["median_decision_ms"])
    assert all(res["same_argmax"].values())
    assert res["max_abs_diff"]["torch"] == 0 and max(res["max_abs_diff"].values()) < 1e-4
    assert res["floor_ms"] == pytest.approx(res["forward_mflop"] / res["gemm_gflops"], rel=1e-9)
    assert res["rule_path"].startswith("kernel") == ("kernel" in res["median_decision_ms"])
    assert "the rule picks: " in p.stdout and "compute floor" in p.stdout


def test_oracle(work):
    """The core data work of one object and the Snakemake data DAG of the same object (in a
    temporary folder) label the same examples."""
    p = bench("oracle", "--names", "025_mug", "--preset", "quick", "--workflow", "--cores", 2,
              work=work)
    res = last_json(p)
    assert result(work, "oracle")[1] == res
    assert res["objects"] == 1 and res["examples"] > 0
    assert {"raycast", "keypoints", "oracle"} <= set(res["stage_s"])
    assert res["workflow_shards"] == 1 and res["workflow_examples"] == res["examples"]
    assert "Snakemake data DAG (quick, 1 objects, --cores 2" in p.stdout


def test_plan(work):
    g = np.full((8, 32, 32, 32), 127, np.uint8)
    g[:, 10:20, 10:20, 5:25] = 240
    np.savez(work / "grids.npz", grids=g)
    p = bench("plan", "--runs", 1, "--grid", work / "grids.npz", work=work)
    _, fig = result(work, "plan")
    assert set(fig) == {"import_numpy_s", "import_torch_s", "grid_s", "grid_torch_s", "clouds_s"}
    assert all(v > 0 for v in fig.values())
    assert p.stdout.count("nbv plan, ") == 3


def test_teachers(work):
    """Two teachers and the baseline on one development shape (never a test object)."""
    from nbv.geometry import shapes, sources

    p = bench("teachers", "--objects", 1, "--episodes", 2, "--budget", 2, "--role", "dev_shapes",
              "--poses", 2, "--planners", "oracle_free,lookahead_free_sum", work=work)
    res = last_json(p)
    text, fig = result(work, "teachers")
    first = shapes.roles()["dev"][0]
    assert fig["role"] == "dev_shapes" and fig["objects"] == [first, f"{first}.pose1"]
    assert not set(fig["objects"]) & set(sources.roles()["test"])
    assert res["planners"] == ["oracle_free", "lookahead_free_sum", "unknown_voxels"]
    assert res["views"] == 2
    for pl, cov in res["coverage"].items():
        rows = fig["coverage"][pl]
        assert len(rows) == 2 and 0 < rows[0]["mean"] <= rows[1]["mean"] <= 100
        assert cov == rows[1]["mean"]
    assert "diff" in fig["coverage"]["oracle_free"][0] and "diff" not in fig["coverage"]["unknown_voxels"][0]
    assert "teachers on 1 development (shapes) objects in 2 poses each (2 instances)" in text
    # a kept --work folder is reused only for the same request: another planner list evaluates
    # again (never the first run's table under the second's command)
    keep = work / "teachers_work"
    args = ("--objects", 1, "--episodes", 2, "--budget", 2, "--role", "dev", "--work", keep)
    first = last_json(bench("teachers", *args, "--planners", "oracle_free", work=work))
    again = last_json(bench("teachers", *args, "--planners", "random", work=work))
    assert first["planners"] == ["oracle_free", "unknown_voxels"]
    assert again["planners"] == ["random", "unknown_voxels"]
    assert again["coverage"]["unknown_voxels"] == first["coverage"]["unknown_voxels"]
    assert len(list((keep / "eval").iterdir())) == 2 and len(list((keep / "objects").iterdir())) == 1
    # an ensemble NAME=a.pt+b.pt (mean log-softmax): of one checkpoint twice, that network's plans
    net = Path(__file__).resolve().parent.parent / "nbv" / "data" / "nbvnet.pt"
    ens = last_json(bench("teachers", *args, "--planners", "random",
                          "--models", f"one={net},two={net}+{net}", work=work))
    assert ens["planners"] == ["one", "two", "random", "unknown_voxels"]
    assert ens["coverage"]["two"] == ens["coverage"]["one"]
    assert ens["coverage"]["random"] == again["coverage"]["random"]


def test_jobs(work):
    p = bench("jobs", "--runs", 1, "--cases", "off,journal", "--flush-records", 2,
              "--panels", "faces", work=work)
    _, fig = result(work, "jobs")
    for k in ("floor_s", "import_mlflow_s", "import_open3d_s", "import_open3d_nbv_s",
              "prepare_off_s", "prepare_journal_s", "flush_s", "flush_per_run_ms", "panel_faces_s"):
        assert fig[k] > 0, k
    assert fig["flush_runs"] == 1                   # the one journalled prepare job
    assert "prepare_live_s" not in fig and "panel_voxels_s" not in fig
    assert "flush_journal, per run (2 records" in p.stdout


# --- scripts of whole runs, on fixtures -------------------------------------------------------

def planner(budget: dict, share: float | None = None) -> dict:
    s = {"budget": budget}
    if share is not None:
        s["choices"] = {"budget": {"top_class_share": share}}
    return s


def test_quick_dag(work):
    run = work / "quick_dag_run"
    stamps = ["[Wed Dec 23 10:00:00 2026]", "[Wed Dec 23 10:00:30 2026]",
              "[Wed Dec 23 10:01:40 2026]"]
    log = "\n".join(f"{s}\nlocalrule r{i}:\n{s}\nFinished jobid: {i} (Rule: r{i})"
                    for i, s in enumerate(stamps))
    (run / "benchmarks" / "label").mkdir(parents=True)
    (run / "snakemake.log").write_text("Building DAG of jobs...\n" + log + "\n")
    head = "s\th:m:s\tmax_rss\n"
    (run / "benchmarks" / "label" / "a.tsv").write_text(head + "2.5\t0:00:02\t100\n")
    (run / "benchmarks" / "label" / "b.tsv").write_text(head + "1.5\t0:00:01\t100\n")
    (run / "benchmarks" / "train_model.tsv").write_text(head + "40.0\t0:00:40\t900\n")
    for o, (cov, share) in zip(HELD_OUT, ((97.0, 0.4), (90.0, 0.3), (80.0, 0.6))):
        dump(run / "eval" / o / "summary.json", {"planners": {
            "random": planner({"coverage_at_3": 85.0}),
            "nbvnet": planner({"coverage_at_3": cov}, share)}})
    p = bench("quick_dag", "--from", run, "--target-s", 60, work=work)
    _, fig = result(work, "quick_dag")
    assert fig["jobs"] == 3 and fig["span_s"] == 100 and fig["command_s"] is None
    assert fig["stages_job_s"] == {"label": 4.0, "train_model": 40.0}
    assert not fig["time_met"] and not fig["criteria_met"]
    assert fig["floor_s"] > 0 and fig["gemm_s"] > 0
    assert "DAG: 3 jobs, 100 s from the first job to the last" in p.stdout
    assert "006_mustard_bottle: nbvnet 97.00 % after 3 views (random 85.00 %), 40 % of first " \
           "choices to one class: met" in p.stdout
    assert "038_padlock: nbvnet 80.00 % after 3 views" in p.stdout and \
           "60 % of first choices to one class: not met" in p.stdout


def test_quick_seeds(work):
    res, runs = work / "quick_results", work / "quick_seeds"
    for o in HELD_OUT:
        dump(res / "eval" / o / "summary.json", {"planners": {"random": planner({"coverage_at_3": 90.0})}})
    for seed, (cov, share) in enumerate(((95.0, 0.45), (92.0, 0.7))):
        dump(runs / f"seed{seed}" / "train" / "metrics.json", {"best": {"epoch": 7 + seed, "val_gain": 0.5}})
        for o in HELD_OUT:
            dump(runs / f"seed{seed}" / "eval" / o / "summary.json",
                 {"planners": {"nbvnet": planner({"coverage_at_3": cov}, share)}})
    p = bench("quick_seeds", "--seeds", 0, 1, "--tag", "stub", "--results", res, "--work", runs,
              work=work)
    _, fig = result(work, "quick_seeds_stub")
    assert fig["passed"] == 1 and [r["pass"] for r in fig["rows"]] == [True, False]
    assert fig["random"] == {o: 90.0 for o in HELD_OUT}
    assert "| 0 | 7 | 0.500 | 95.0 / 45 | 95.0 / 45 | 95.0 / 45 | yes |" in p.stdout
    assert "1 of 2 seeds meet both criteria on all three objects" in p.stdout


BASE = {"unknown_voxels": (90.0, 95.0), "oracle": (91.0, 96.0), "oracle_free": (92.0, 97.0),
        "random": (80.0, 85.0)}


@pytest.fixture(scope="module")
def paper_stub(work) -> dict:
    """The paper_targets.py folders with every step done: the held-out objects, the dataset
    index, the baselines' and two seeds' evaluations, their training metrics and checkpoints."""
    res, runs = work / "paper_results", work / "paper_targets"
    for o in HELD_OUT:
        for f in ("mesh.ply", "surface.npz"):
            (res / "objects" / o).mkdir(parents=True, exist_ok=True)
            (res / "objects" / o / f).write_text("")
        dump(runs / "baselines" / "eval" / o / "summary.json", {"planners": {
            k: planner({"coverage_at_3": a, "coverage_at_5": b}) for k, (a, b) in BASE.items()}})
    dump(res / "dataset" / "index.json", {})
    # seed 0: 0.5 under unknown_voxels everywhere (6 cells met); seed 1: 2 under on the drill
    for seed, drill in ((0, -0.5), (1, -2.0)):
        tag = runs / f"stub_seed{seed}"
        dump(tag / "train" / "metrics.json", {
            "best": {"epoch": 3 + seed, "val_gain": 0.7, "test_acc": 0.4}, "epochs_run": 10,
            "selected_by": "coverage", "seconds_per_epoch": 12.0, "threads": 1})
        (tag / "train" / "best.pt").write_text("")
        for o in HELD_OUT:
            d = drill if o == "035_power_drill" else -0.5
            dump(tag / "eval_best" / o / "summary.json", {"planners": {"nbvnet": planner(
                {"coverage_at_3": 90.0 + d, "coverage_at_5": 95.0 + d}, 0.4)}})
    for o in HELD_OUT:
        for ev in ("ens/eval_best", "files/eval"):
            dump(runs / ev / o / "summary.json", {"planners": {"nbvnet": planner(
                {"coverage_at_3": 90.5, "coverage_at_5": 95.5}, 0.3)}})
    args = ["--results", res, "--work", runs]
    out = {}
    for seed in (0, 1):
        out[seed] = bench("paper_targets", "--tag", f"stub_seed{seed}", "--model", "nbvnet", *args,
                          "train.epochs=10", f"seed={seed}", work=work)
    out["ens"] = bench("paper_targets", "--tag", "ens", "--model", "nbvnet", *args, "--ensemble",
                       "stub_seed0", "stub_seed1", work=work)
    out["files"] = bench("paper_targets", "--tag", "files", "--model", "nbvnet", *args,
                         "--checkpoints", runs / "stub_seed0" / "train" / "best.pt",
                         runs / "stub_seed1" / "train" / "best.pt", work=work)
    return out


def test_paper_targets(work, paper_stub):
    _, f0 = result(work, "paper_targets_stub_seed0")
    _, f1 = result(work, "paper_targets_stub_seed1")
    assert f0["met"] and not f1["met"] and f0["chosen_epoch"] == 3 and f0["epochs_run"] == 10
    assert f0["overrides"] == ["train.epochs=10", "seed=0"] and f0["episodes"] == 10
    assert f0["coverage"]["nbvnet"]["035_power_drill"] == {"3": 89.5, "5": 94.5}
    assert f0["coverage"]["unknown_voxels"]["038_padlock"] == {"3": 90.0, "5": 95.0}
    assert f0["top_class_share"] == {o: 0.4 for o in HELD_OUT}
    out1 = paper_stub[1].stdout
    assert "| nbvnet | 89.50 | 88.00 | 89.50 | 94.50 | 93.00 | 94.50 |" in out1
    assert "after 3, 035_power_drill: -2.00 from unknown_voxels, -3.00 from the oracle: not met" in out1
    assert "chosen epoch 4 of 10 by coverage (validation gain share 0.700)" in out1
    _, fe = result(work, "paper_targets_ens")
    assert fe["met"] and fe["ensemble"] == ["stub_seed0", "stub_seed1"]
    assert fe["chosen_epochs"] == {"stub_seed0": 3, "stub_seed1": 4}
    _, ff = result(work, "paper_targets_files")
    assert ff["met"] and len(ff["checkpoints"]) == 2 and sorted(ff["chosen_epochs"].values()) == [3, 4]
    assert "member " in paper_stub["files"].stdout and "test top-1 0.400" in paper_stub["files"].stdout


def test_paper_seeds(work, paper_stub):
    p = bench("paper_seeds", "--name", "stub", "--tag", "stub_seed{seed}", "--seeds", 0, 1, work=work)
    _, fig = result(work, "paper_seeds_stub")
    assert fig["per_seed"]["0"]["cells_met"] == 6 and fig["per_seed"]["1"]["cells_met"] == 4
    assert fig["seeds_all_six"] == 1 and fig["mean_cells_met"] == 4
    drill3 = next(c for c in fig["cells"] if c["object"] == "035_power_drill" and c["views"] == 3)
    assert (drill3["min"], drill3["max"], drill3["mean"]) == (88.0, 89.5, 88.75)
    assert drill3["seeds_met"] == 1 and not drill3["mean_met"]
    assert "1 of 2 seeds meet all six cells; the seeds' mean meets 4 of 6" in p.stdout


def test_every_script_is_run():
    """Each benchmark script (but the helper record.py) is run by a test of this file."""
    scripts = {p.stem for p in BENCH.glob("*.py")} - {"record"}
    run_here = set(re.findall(r'bench\("(\w+)"', Path(__file__).read_text()))
    assert scripts == run_here, f"not run by a test here: {sorted(scripts - run_here)}"
