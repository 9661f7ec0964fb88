"""Training app: metrics, checkpoints, MLflow models, resume, determinism, errors, configs, multirun."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from nbv.io import NBVError, save_npz
from nbv.shards import PER_EXAMPLE, read_json, read_shard, sidecar_path, write_index, write_shard
from nbv.learn.splits import example_split, object_split

from .conftest import class_fields

REPO = Path(__file__).resolve().parent.parent
CONF = str(REPO / "conf")


def make_dataset(root: Path, n_obj: int = 3, n: int = 40, seed: int = 0) -> Path:
    """Shards whose label is a simple function of the grid: which of 14 8^3 blocks is occupied."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    paths = []
    for o in range(n_obj):
        labels = rng.integers(0, 14, n)
        grids = (127 + rng.integers(0, 3, (n, 32, 32, 32))).astype(np.uint8)
        for i, lab in enumerate(labels):
            a, b = divmod(int(lab), 4)
            c = (a * 7 + b * 3) % 4
            grids[i, a * 8:a * 8 + 8, b * 8:b * 8 + 8, c * 8:c * 8 + 8] = 254
        fields = {k: np.zeros(n, dt) for k, dt in PER_EXAMPLE.items()}
        fields["labels"] = labels
        fields.update(class_fields(labels, o))
        p = root / f"obj{o}.npz"
        write_shard(p, grids, fields, -np.ones((n, 3)), {"object": f"obj{o}"})
        paths.append(p)
    write_index(root / "index.json", paths)
    return root / "index.json"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture()
def results(tmp_path, monkeypatch) -> Path:
    res = tmp_path / "results"
    monkeypatch.setenv("NBV_RESULTS", str(res))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("NBV_PARENT_RUN_ID", raising=False)
    monkeypatch.delenv("NBV_TRACKING", raising=False)
    return res


def has_hparams_default() -> bool:
    defaults = OmegaConf.to_container(OmegaConf.load(REPO / "conf" / "config.yaml"))["defaults"]
    return any(isinstance(d, dict) and "hparams_search" in d for d in defaults)


def make_cfg(overrides: list[str]):
    with initialize_config_dir(version_base="1.3", config_dir=CONF):
        return compose(config_name="config", overrides=overrides)


def train_cfg(index: Path, out: Path, model: str = "voxnet", epochs: int = 3, *extra: str):
    return make_cfg(["experiment=quick", f"model={model}", f"io.index={index}", f"io.out={out}",
                     f"train.epochs={epochs}", "train.batch_size=40", "train.threads=2",
                     "train.progress=false", "train.val_fraction=0", *extra])


def run(cfg) -> float:
    from nbv.stages.train import run_training

    return run_training(cfg)


def fingerprint_of(cfg) -> str:
    """The resume fingerprint of the training ``cfg`` asks for."""
    from nbv.learn.checkpoints import fingerprint
    from nbv.stages.train import model_spec, train_spec

    return fingerprint(train_spec(cfg), model_spec(cfg), cfg.seed)


# ------------------------------------------------------------------------------ configs

@pytest.mark.parametrize("model,target", [("nbvnet", "NBVNet"), ("nbvnet_stride2", "NBVNet"),
                                          ("voxnet", "VoxNet"), ("fc", "FCNet")])
def test_compose_builds_every_model(model, target):
    from nbv.learn.loop import build_model
    from nbv.stages.train import model_spec

    cfg = make_cfg([f"model={model}"])
    assert cfg.model.name == model and cfg.model._target_ == f"nbv.models.{target}"
    m = build_model(model_spec(cfg))
    assert type(m).__name__ == target
    if model == "nbvnet_stride2":
        assert m.stride == 2


def test_compose_train_presets_and_search():
    paper = make_cfg([])
    assert (paper.train.lr, paper.train.batch_size, paper.train.epochs) == (1e-3, 200, 500)
    assert paper.train.split == "example" and paper.train.test_fraction == 0.2
    assert paper.oracle.explore == 0 and paper.train.lr_schedule == "constant"
    assert paper.model.dropout == 0.3 and paper.model.init == "trunc_normal"
    quick = make_cfg(["experiment=quick"])
    assert quick.preset == "quick" and quick.train.epochs == 12 and quick.train.lr == 1e-3
    assert quick.train.target == "soft" and quick.train.lr_schedule == "cosine"
    assert quick.oracle.explore == 1 and list(quick.train.dag_models) == ["nbvnet"]
    assert quick.train.batch_size == 32 and list(quick.train.dag_splits) == ["example"]
    assert quick.train.ema == 0.99 and paper.train.ema is None
    assert len(quick.objects.train) == 24 and not set(quick.objects.train) & set(quick.objects.test)
    # checkpoints are chosen on whole validation objects by default (2 of 14, 4 of 24)
    assert paper.train.val_fraction == quick.train.val_fraction == 0.15
    assert list(paper.train.dag_splits) == ["example", "object"]
    # every YCB object but the held-out three; at the paper's settings less three that give no example
    large = make_cfg(["objects=ycb_large"]).objects
    lp = make_cfg(["objects=ycb_large_paper"]).objects
    assert len(large.train) == 75 and not set(large.train) & set(large.test)
    assert list(lp.test) == list(large.test) == list(paper.objects.test)
    assert set(large.train) - set(lp.train) == {"062_dice", "072-d_toy_airplane", "072-e_toy_airplane"}
    assert [o for o in large.train if o in set(lp.train)] == list(lp.train)   # ycb_large's order
    prefix = "" if has_hparams_default() else "+"
    with initialize_config_dir(version_base="1.3", config_dir=CONF):
        s = compose(config_name="config", overrides=[f"{prefix}hparams_search=optuna"],
                    return_hydra_config=True)
    assert s.hydra.sweeper._target_.endswith("OptunaSweeper")
    assert s.hydra.sweeper.direction == "maximize"
    assert set(s.hydra.sweeper.params) == {"train.lr", "model.dropout", "train.batch_size"}


def _old_fingerprint(cfg) -> str:
    """The resume fingerprint as it was computed from the config itself (before the specs)."""
    t = OmegaConf.to_container(cfg.train, resolve=True)
    drop = ["progress", "stop_after", "checkpoint_every", "log_model", "resume",
            "early_stopping", "threads", "device", "dag_models", "dag_splits", "dag_seeds"]
    if str(t.get("lr_schedule", "constant")) != "cosine":
        drop.append("epochs")
    if str(t.get("select_metric", "gain")) != "coverage":
        drop += ["select_views", "val_meshes", "select_objects"]
    elif not t.get("select_objects"):
        drop.append("select_objects")
    if t.get("seed") is None:
        drop.append("seed")
    if not t.get("dagger_at"):
        drop += ["dagger_at", "dagger_budget", "dagger_starts", "dagger_data"]
    else:
        drop.append("dagger_data")
    if t.get("init_from") is None:      # the option came later: null is as if it were not there
        drop.append("init_from")
    if t.get("example_weight") == "uniform":    # as init_from: the default is as if not there
        drop.append("example_weight")
    for k in drop:
        t.pop(k, None)
    return json.dumps({"model": OmegaConf.to_container(cfg.model, resolve=True), "train": t,
                       "seed": cfg.seed}, sort_keys=True, default=str)


@pytest.mark.parametrize("overrides", [
    [], ["experiment=quick"], ["model=voxnet", "train.val_fraction=0", "train.lr=1"],
    ["model=viewnet", "viewsphere.classes=authors", "seed=3", "train.seed=2"],
    ["experiment=quick", "train.select_metric=coverage", "train.select_views=[2,3]",
     "train.select_objects=[a,b]", "train.val_meshes=/x"],
    ["train.dagger_at=[1,4]", "train.dagger_starts=3", "train.dagger_data=/d",
     "train.test_objects=[obj1]", "train.split=object", "train.dag_seeds=[0,1]"],
    ["model=fc", "train.lr_schedule=cosine", "train.ema=0.9", "model.dropout=[0.1,0.2,0.3,0.4]"]])
def test_specs_read_as_the_config_did(overrides):
    """TrainSpec and ModelSpec give back the config's mappings (keys, order, values and their
    types): the MLflow parameters, the checkpoints' config and the resume fingerprint read as
    they did when the training took the config itself."""
    from nbv.learn.job import TrainSpec
    from nbv.stages.train import model_spec, train_spec

    cfg = make_cfg(overrides)
    t, m = train_spec(cfg), model_spec(cfg)
    want_t = OmegaConf.to_container(cfg.train, resolve=True)
    want_m = OmegaConf.to_container(cfg.model, resolve=True)
    assert list(t.as_config().items()) == list(want_t.items())
    assert json.dumps(t.as_config()) == json.dumps(want_t)
    assert json.dumps(m.as_config()) == json.dumps(want_m)          # _target_, name first
    assert fingerprint_of(cfg) == _old_fingerprint(cfg)
    assert isinstance(t.dag_models, tuple) and t.extra == {}
    with pytest.raises(Exception):
        t.lr = 2.0                                                  # frozen
    if not overrides:                                               # the defaults are paper.yaml
        assert TrainSpec().as_config() == want_t


def test_the_training_code_imports_no_config_library():
    """nbv.learn's training modules take specs: importing them loads neither OmegaConf nor Hydra
    (nor the config checks and apps that read them)."""
    code = ("import sys, nbv.learn.fit, nbv.learn.loop, nbv.learn.runs, nbv.learn.splits, "
            "nbv.learn.checkpoints, nbv.learn.dataset, nbv.learn.averaging, nbv.learn.job; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('omegaconf', 'hydra') "
            "or m in ('nbv.app', 'nbv.checks')); assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_unknown_model_is_named():
    with pytest.raises(Exception, match="resnet"):
        make_cfg(["model=resnet"])


# ------------------------------------------------------------------------------ splits

def test_splits():
    tr, te = example_split(100, 0.2, seed=0)
    assert len(te) == 20 and len(tr) == 80 and not set(tr.tolist()) & set(te.tolist())
    assert torch.equal(te, example_split(100, 0.2, seed=0)[1])
    objs = np.repeat(["a", "b", "c", "d", "e"], 10)
    tr, te, held = object_split(objs, 0.2, seed=0)
    assert len(held) == 1 and set(objs[te.numpy()]) == set(held)
    assert not set(objs[tr.numpy()]) & set(held)
    with pytest.raises(NBVError, match="not in the dataset"):
        object_split(objs, test_objects=["zzz"])


# ------------------------------------------------------------------------------ training

@pytest.mark.parametrize("model", ["nbvnet"])
def test_logged_mlflow_model_loads_and_predicts(dataset, results, tmp_path, model):
    """The logged MLflow model of NBV-Net (whose one-grid predictions run the C kernel) pickles
    and loads back into a planner that predicts as the checkpoint does; the kernel's packed
    weights are not part of the pickled module. (FC's bf16 weight copy: the ShadowAdam test.)"""
    import mlflow

    from nbv import mlflow_store
    from nbv.planning import load_network

    out = tmp_path / model
    extra = ["train.precision=bf16"] if model == "fc" else []
    run(train_cfg(dataset, out, model, 1, *extra))
    m = json.loads((out / "metrics.json").read_text())
    assert m["mlflow_model_uri"]
    mlflow.set_tracking_uri(mlflow_store.tracking_uri())
    a = load_network(m["mlflow_model_uri"], model)
    b = load_network(out / "best.pt", model)
    from nbv.planning import State

    g = np.random.default_rng(0).random((32, 32, 32))
    np.testing.assert_allclose(a.scores(State(g, ())), b.scores(State(g, ())), rtol=1e-5,
                               atol=1e-6)


def test_train_metrics_checkpoints_mlflow(dataset, results, tmp_path):
    import mlflow
    import mlflow.pytorch

    from nbv import mlflow_store

    out = tmp_path / "voxnet"
    best = run(train_cfg(dataset, out, "voxnet", 3))
    m = json.loads((out / "metrics.json").read_text())
    h = m["history"]
    assert h["epoch"] == [1, 2, 3] and m["epochs_run"] == 3 and m["n_params"] == 918_382
    assert m["split"]["n_train"] == 96 and m["split"]["n_test"] == 24
    for k in ("train_loss", "test_loss", "train_acc", "test_acc", "test_top3"):
        assert len(h[k]) == 3
    assert all(0 <= a <= t <= 1 for a, t in zip(h["test_acc"], h["test_top3"]))
    assert m["best"]["test_acc"] == max(h["test_acc"]) == pytest.approx(best)
    assert h["test_acc"][m["best"]["epoch"] - 1] == m["best"]["test_acc"]
    assert m["final"]["test_acc"] == h["test_acc"][-1]
    assert h["train_loss"][-1] < h["train_loss"][0]
    # confusion matrix counts the test set
    rows = (out / "confusion.csv").read_text().strip().splitlines()
    conf = np.array([[int(v) for v in r.split(",")[1:]] for r in rows[1:]])
    assert conf.shape == (14, 14) and conf.sum() == 24
    assert np.trace(conf) == round(m["best"]["test_acc"] * 24)
    assert (out / "confusion.png").stat().st_size > 1000
    # checkpoints load with weights_only=True and restore the best model
    ck = torch.load(out / "last.pt", weights_only=True)
    assert ck["epoch"] == 3 and "optimizer" in ck and "rng" in ck
    bk = torch.load(out / "best.pt", weights_only=True)
    from nbv.models import VoxNet

    vm = VoxNet()
    vm.load_state_dict(bk["model"])
    # MLflow: step metrics, logged + registered model, models:/ URI
    mlflow.set_tracking_uri(mlflow_store.tracking_uri())
    assert mlflow_store.tracking_uri().startswith(f"sqlite:///{results}")
    client = mlflow.MlflowClient()
    hist = client.get_metric_history(m["mlflow_run_id"], "test_acc")
    assert [x.step for x in hist] == [1, 2, 3]
    assert [x.value for x in hist] == pytest.approx(h["test_acc"])
    loaded = mlflow.pytorch.load_model("models:/nbv-quick-voxnet/1").eval()
    x = torch.rand(2, 1, 32, 32, 32)
    vm.eval()
    with torch.no_grad():
        assert torch.allclose(loaded(x), vm(x), atol=1e-6)
    assert m["mlflow_model_uri"]


# what last.pt holds: what resume reads, every key named (nbv/learn/fit.py: Training.resume)
LAST_KEYS = {"format", "model", "optimizer", "epoch", "history", "best", "best_confusion",
             "best_on_test", "rng", "mlflow_run_id", "model_name", "fingerprint", "config"}


@pytest.mark.parametrize("model,ema", [
    ("nbvnet", "0.99"), ("nbvnet", "null"),
    pytest.param("fc", "0.99", marks=pytest.mark.slow)])    # 806 MB: 4 copies of 50.4 M weights
def test_last_pt_holds_what_resume_needs_and_no_more(dataset, results, tmp_path, model, ema):
    """last.pt: the weights, Adam's two moments per weight (exp_avg, exp_avg_sq) and, with
    train.ema, the moving average: 3 or 4 float32 copies of the parameters, plus kilobytes of
    history, scores, the RNG state and the fingerprint (what resume compares)."""
    out = tmp_path / model
    run(train_cfg(dataset, out, model, 1, f"train.ema={ema}", "tracking=false"))
    ck = torch.load(out / "last.pt", weights_only=True)
    on = ema != "null"
    assert set(ck) == LAST_KEYS | ({"ema"} if on else set())
    n = sum(v.numel() for v in ck["model"].values())
    assert all(v.dtype == torch.float32 for v in ck["model"].values())
    moments = [k for st in ck["optimizer"]["state"].values() for k, v in st.items()
               if torch.is_tensor(v) and v.numel() > 1]
    assert sorted(set(moments)) == ["exp_avg", "exp_avg_sq"]
    copies = 1 + 2 + (1 if on else 0)
    size = (out / "last.pt").stat().st_size
    assert n * 4 * copies <= size <= n * 4 * copies * 1.01 + 64_000, (size, n, copies)
    assert not (out / ".train.lock").exists()      # the training's lock goes with it


def test_the_training_lock_is_removed_at_the_end_and_on_error(dataset, results, tmp_path,
                                                               monkeypatch):
    """.train.lock is removed when the training ends, also when it fails; a lock another trainer
    holds is neither taken nor removed."""
    from nbv.io import FileLock
    from nbv.learn import fit

    out = tmp_path / "x"
    out.mkdir()
    held = FileLock(out / ".train.lock").acquire()
    held.note("pid 12345")
    with pytest.raises(NBVError, match="pid 12345 is training into this folder"):
        run(train_cfg(dataset, out, "nbvnet", 1, "tracking=false"))
    assert (out / ".train.lock").read_text() == "pid 12345"     # still the holder's
    held.release()
    assert not (out / ".train.lock").exists()

    def fail(self, epoch):
        raise RuntimeError("boom")

    monkeypatch.setattr(fit.Training, "_scores", fail)
    with pytest.raises(RuntimeError, match="boom"):
        run(train_cfg(dataset, out, "nbvnet", 1, "tracking=false"))
    assert not (out / ".train.lock").exists()
    (out / ".train.lock").write_text("pid 1")      # left by a killed trainer: taken over
    monkeypatch.undo()
    run(train_cfg(dataset, out, "nbvnet", 1, "tracking=false"))
    assert (out / "metrics.json").is_file() and not (out / ".train.lock").exists()


def test_a_lock_released_while_another_waits_is_taken_again(tmp_path):
    """FileLock: the holder removes the file; a process that waited on it takes the lock on the
    file the path names after (never on the removed one beside a new holder)."""
    import threading

    from nbv.io import FileLock, file_lock

    p = tmp_path / "a.lock"
    first = FileLock(p).acquire()
    got = []

    def wait():
        with file_lock(p) as lk:
            got.append(os.fstat(lk.file.fileno()).st_ino == os.stat(p).st_ino)

    t = threading.Thread(target=wait)
    t.start()
    t.join(0.3)
    assert t.is_alive()                     # waiting on the holder
    first.release()
    t.join(10)
    assert got == [True] and not p.exists()
    with file_lock(p, block=False) as lk:
        assert lk is not None
        with file_lock(p, block=False) as other:
            assert other is None and p.exists()   # held: not taken, not removed
    assert not p.exists()


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_learns_a_simple_function_quickly(results, tmp_path):
    index = make_dataset(tmp_path / "learn", n_obj=4, n=100, seed=3)
    cfg = train_cfg(index, tmp_path / "out", "voxnet", 5, "model.dropout=0.0",
                    "train.batch_size=50", "train.log_model=false", "tracking=false")
    assert run(cfg) >= 0.9


def test_resume_equals_uninterrupted_and_seed_determinism(dataset, results, tmp_path):
    import mlflow

    from nbv import mlflow_store

    common = ["train.log_model=false"]
    a = tmp_path / "a"
    run(train_cfg(dataset, a, "nbvnet", 3, *common))
    b = tmp_path / "b"
    run(train_cfg(dataset, b, "nbvnet", 3, *common))          # same seed
    c = tmp_path / "c"
    run(train_cfg(dataset, c, "nbvnet", 3, "train.stop_after=1", *common))   # "interrupted"
    assert not (c / "metrics.json").exists() and (c / "last.pt").exists()
    (c / "best.pt").unlink()            # Snakemake deletes a job's declared outputs on a rerun
    run(train_cfg(dataset, c, "nbvnet", 3, *common))          # resumes from epoch 2
    ha, hb, hc = (json.loads((d / "metrics.json").read_text()) for d in (a, b, c))
    keys = ["train_loss", "train_acc", "test_loss", "test_acc", "test_top3"]
    for k in keys:
        assert ha["history"][k] == hb["history"][k], k
        assert ha["history"][k] == pytest.approx(hc["history"][k], rel=1e-6, abs=1e-7), k
    assert hc["mlflow_run_id"] == json.loads((c / "metrics.json").read_text())["mlflow_run_id"]
    mlflow.set_tracking_uri(mlflow_store.tracking_uri())
    steps = [x.step for x in mlflow.MlflowClient().get_metric_history(hc["mlflow_run_id"],
                                                                        "train_loss")]
    assert steps == [1, 2, 3]
    other_seed = tmp_path / "d"
    run(train_cfg(dataset, other_seed, "nbvnet", 1, "seed=1", "tracking=false", *common))
    hd = json.loads((other_seed / "metrics.json").read_text())
    assert hd["history"]["train_loss"][0] != ha["history"]["train_loss"][0]


def test_init_from_starts_from_a_checkpoints_weights(dataset, results, tmp_path):
    """train.init_from: the weights of another training start this one (at a learning rate too
    small to move them, the result is the start, bit for bit within 1e-6); the fingerprint
    follows the file's bytes, not its name; a missing file, another network's weights: errors
    that name the option."""
    import shutil

    import torch

    from nbv.checks import check_train_config
    from nbv.io import NBVError

    common = ["train.log_model=false", "tracking=false"]
    a, b = tmp_path / "a", tmp_path / "b"
    run(train_cfg(dataset, a, "nbvnet", 1, *common))
    start = torch.load(a / "best.pt", weights_only=True)["model"]
    cfg = train_cfg(dataset, b, "nbvnet", 1, "train.lr=1e-12", f"train.init_from={a / 'best.pt'}",
                    *common)
    run(cfg)
    got = torch.load(b / "best.pt", weights_only=True)["model"]
    assert set(got) == set(start)
    for k in start:
        assert torch.allclose(got[k], start[k], atol=1e-6), k
    fresh = tmp_path / "fresh"
    run(train_cfg(dataset, fresh, "nbvnet", 1, "train.lr=1e-12", *common))
    other = torch.load(fresh / "best.pt", weights_only=True)["model"]
    assert any(not torch.allclose(other[k], start[k], atol=1e-3) for k in start)
    shutil.copyfile(a / "best.pt", tmp_path / "copy.pt")
    same = train_cfg(dataset, b, "nbvnet", 1, "train.lr=1e-12",
                     f"train.init_from={tmp_path / 'copy.pt'}", *common)
    assert fingerprint_of(same) == fingerprint_of(cfg) != fingerprint_of(
        train_cfg(dataset, b, "nbvnet", 1, "train.lr=1e-12", *common))
    with pytest.raises(NBVError, match="train.init_from=.*nope.pt"):
        check_train_config(train_cfg(dataset, b, "nbvnet", 1, "train.init_from=/nope.pt").train)
    with pytest.raises(NBVError, match="train.init_from=.*not the weights of this network"):
        run(train_cfg(dataset, tmp_path / "c", "fc", 1, f"train.init_from={a / 'best.pt'}",
                      *common))


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_training_seed_apart_from_the_data_seed(dataset, results, tmp_path):
    # train.seed=1 under seed=0 trains exactly what seed=1 trains; null keeps the fingerprint
    from nbv.io import NBVError
    from nbv.learn.fit import training_seed
    from nbv.learn.runs import train_run_name
    from nbv.stages.train import train_spec

    common = ["tracking=false", "train.log_model=false"]
    a, b = tmp_path / "seed1", tmp_path / "train_seed1"
    run(train_cfg(dataset, a, "nbvnet", 2, "seed=1", *common))
    run(train_cfg(dataset, b, "nbvnet", 2, "seed=0", "train.seed=1", *common))
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    ha, hb = ma["history"], mb["history"]
    assert ha["train_loss"] == hb["train_loss"] and ha["test_acc"] == hb["test_acc"]
    assert ma["seed"] == mb["seed"] == 1          # metrics.json records the training's seed
    sa, sb = (torch.load(d / "best.pt", map_location="cpu", weights_only=False)["model"]
              for d in (a, b))
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)

    plain = train_cfg(dataset, a, "nbvnet", 2, "seed=0")
    assert training_seed(train_spec(plain), plain.seed) == 0
    seven = train_cfg(dataset, a, "nbvnet", 2, "seed=0", "train.seed=7")
    assert training_seed(train_spec(seven), seven.seed) == 7
    fp = json.loads(fingerprint_of(plain))
    assert "seed" not in fp["train"] and fp["seed"] == 0      # as before train.seed existed
    # train.dag_* (which trainings the DAG runs) is not part of what a checkpoint resumes
    for dag in ("train.dag_seeds=[0,1]", "train.dag_models=[fc]", "train.dag_splits=[object]"):
        assert fingerprint_of(train_cfg(dataset, a, "nbvnet", 2, "seed=0", dag)) == fingerprint_of(plain)
    assert not {"dag_models", "dag_splits", "dag_seeds"} & set(fp["train"])
    assert train_run_name("nbvnet", "example") == "train/nbvnet/example"
    assert train_run_name("nbvnet", "example", None, 3) == "train/nbvnet/example/seed3"
    assert fingerprint_of(train_cfg(dataset, a, "nbvnet", 2, "seed=0", "train.seed=1")) \
        != fingerprint_of(train_cfg(dataset, a, "nbvnet", 2, "seed=1"))
    with pytest.raises(NBVError, match=r"train\.seed="):
        run(train_cfg(dataset, tmp_path / "bad", "nbvnet", 1, "train.seed=-1", *common))
    for bad in ("'x'", "1.5"):          # not an integer: the schema refuses it as it composes
        with pytest.raises(Exception, match=r"train\.seed="):
            train_cfg(dataset, tmp_path / "bad", "nbvnet", 1, f"train.seed={bad}", *common)
    assert not (tmp_path / "bad").exists()


def test_object_split_training(dataset, results, tmp_path):
    out = tmp_path / "obj"
    run(train_cfg(dataset, out, "voxnet", 1, "train.split=object", "train.test_objects=[obj1]",
                  "tracking=false", "train.log_model=false"))
    m = json.loads((out / "metrics.json").read_text())
    assert m["split"] == {"kind": "object", "test_objects": ["obj1"], "seed": 0,
                          "n_train": 80, "n_test": 40, "val_objects": [], "n_val": 0}


# ------------------------------------------------------------------------------ bad input

def _copy_dataset(src_index: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src_index.parent, dst)
    return dst / "index.json"


def test_bad_shards_fail_before_training(dataset, results, tmp_path):
    # truncated shard
    idx = _copy_dataset(dataset, tmp_path / "trunc")
    p = idx.parent / "obj1.npz"
    p.write_bytes(p.read_bytes()[:1000])
    with pytest.raises(NBVError, match="obj1.npz"):
        run(train_cfg(idx, tmp_path / "o1", "fc", 1, "tracking=false"))
    assert not (tmp_path / "o1" / "last.pt").exists()
    # missing shard
    idx = _copy_dataset(dataset, tmp_path / "miss")
    (idx.parent / "obj2.npz").unlink()
    with pytest.raises(NBVError, match="not found"):
        run(train_cfg(idx, tmp_path / "o2", "fc", 1, "tracking=false"))
    # labels out of range (a shard rewritten behind the writer's back, checksum updated)
    idx = _copy_dataset(dataset, tmp_path / "labels")
    p = idx.parent / "obj0.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["labels"][0] = 20
    side = read_json(sidecar_path(p))
    side["sha256"] = save_npz(p, **arrays)
    sidecar_path(p).write_text(json.dumps(side))
    with pytest.raises(NBVError, match="labels"):
        run(train_cfg(idx, tmp_path / "o3", "fc", 1, "tracking=false"))
    # wrong grid size
    idx = tmp_path / "small" / "index.json"
    q = idx.parent / "s.npz"
    fields = {k: np.zeros(4, dt) for k, dt in PER_EXAMPLE.items()}
    fields.update(class_fields(np.zeros(4)))
    write_shard(q, np.zeros((4, 16, 16, 16), np.uint8), fields, -np.ones((4, 1)), {"object": "s"})
    write_index(idx, [q])
    with pytest.raises(NBVError, match="expected"):
        run(train_cfg(idx, tmp_path / "o4", "fc", 1, "tracking=false"))
    # no dataset at all
    with pytest.raises(NBVError, match="not found"):
        run(train_cfg(tmp_path / "none" / "index.json", tmp_path / "o5", "fc", 1,
                      "tracking=false"))


def test_bad_model_options(dataset, results, tmp_path):
    with pytest.raises(NBVError, match="init"):
        run(train_cfg(dataset, tmp_path / "x", "nbvnet", 1, "model.init=xavier",
                      "tracking=false"))
    with pytest.raises(NBVError, match="model.name"):
        run(train_cfg(dataset, tmp_path / "y", "nbvnet", 1, "model.name=resnet",
                      "tracking=false"))


# ------------------------------------------------------------------------------ multirun

@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_hydra_multirun_two_jobs_one_parent(dataset, results, tmp_path):
    import mlflow

    from nbv import tracking

    env = {**os.environ, "NBV_RESULTS": str(results)}
    cmd = [sys.executable, "-m", "nbv.stages.train", "-m", "experiment=quick", "model=fc,voxnet",
           f"io.index={dataset}", f"hydra.sweep.dir={tmp_path / 'multirun'}",
           "train.epochs=1", "train.batch_size=60", "train.threads=2", "train.progress=false",
           "train.log_model=false"]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    # without io.out every job writes into its own multirun folder
    ms = [json.loads((tmp_path / "multirun" / str(j) / "metrics.json").read_text())
          for j in (0, 1)]
    assert [m["model"] for m in ms] == ["fc", "voxnet"]
    ids = [m["mlflow_run_id"] for m in ms]
    mlflow.set_tracking_uri(f"sqlite:///{results / 'mlflow.db'}")
    client = mlflow.MlflowClient()
    parents = {client.get_run(i).data.tags.get("mlflow.parentRunId") for i in ids}
    assert len(parents) == 1 and None not in parents
    parent = client.get_run(parents.pop())
    assert parent.info.status == "FINISHED"
    # run names say network, split and trial
    assert [client.get_run(i).info.run_name for i in ids] == [
        "train/fc/example/trial-0", "train/voxnet/example/trial-1"]
    del tracking


def test_bf16_shadow_adam_matches_autocast_adam():
    """train.precision=bf16 on FC: ShadowAdam + ShadowLinear give autocast + Adam's step (the
    bf16 gradient, Adam in float32) without casting the 49 M weights; the kept bf16 copy is the
    updated weight rounded to nearest even; the state dict is Adam's; nothing is pickled."""
    import pickle

    import torch.nn.functional as F

    from nbv import kernels
    from nbv.kernels import optim as nopt
    from nbv.learn.job import TrainSpec
    from nbv.learn.loop import make_optimizer, precision_ctx
    from nbv.models import FCNet

    if not kernels.enabled() or not nopt.adam_shadow_available():
        pytest.skip("no C++ compiler: bf16 uses plain autocast")
    t = TrainSpec(optimizer="adam", lr=1e-3, weight_decay=0.0, fused_adam=True, precision="bf16")
    x = torch.randint(0, 255, (8, 1, 32, 32, 32)).float() / 254
    y = torch.randint(0, 14, (8,))
    cpu = torch.device("cpu")
    out = {}
    for mode in ("autocast", "shadow"):
        torch.manual_seed(0)
        m = FCNet().train()
        fast = kernels.accelerate(m)
        opt = (torch.optim.Adam(m.parameters(), lr=1e-3, fused=True) if mode == "autocast"
               else make_optimizer(m, t, fast))
        torch.manual_seed(7)
        opt.zero_grad(set_to_none=True)
        with precision_ctx("bf16", cpu):
            loss = F.cross_entropy(fast(x).float(), y)
        loss.backward()
        w = m.hidden[0].weight
        if mode == "shadow":
            assert isinstance(opt, nopt.ShadowAdam) and w.grad is None   # the grad went around
        opt.step()
        out[mode] = (loss.item(), w.detach().clone(), opt.state_dict(), m, opt)
    (la, wa, sa, _, _), (ls, ws, ss, ms, os_) = out["autocast"], out["shadow"]
    assert la == ls
    assert torch.allclose(wa, ws, rtol=0, atol=1e-7)
    assert torch.allclose(sa["state"][0]["exp_avg"], ss["state"][0]["exp_avg"], atol=1e-9)
    assert sa["state"][0].keys() == ss["state"][0].keys() and float(ss["state"][0]["step"]) == 1
    w = ms.hidden[0].weight
    assert torch.equal(nopt.shadow_of(w), w.detach().bfloat16())
    assert "_nbv" not in "".join(vars(w)) and len(pickle.dumps(ms)) < 1.05 * 4 * 50_360_114
    torch.optim.Adam(ms.parameters(), lr=1e-3).load_state_dict(ss)         # plain Adam resumes
    with torch.no_grad():
        w.add_(1.0)                                 # changed by someone else: the copy follows
    assert torch.equal(nopt.shadow_of(w), w.detach().bfloat16())
    del out, os_, opt
    import gc

    gc.collect()
    assert nopt.shadow_of(w) is None                # no live optimizer: autocast's path again


def test_soft_target_distribution_and_loss_by_hand():
    """q_c = exp((g_c - g*) / (T g*)) over the valid candidates, normalised; the loss is the
    cross-entropy against q, checked on numbers worked out by hand."""
    import math

    import torch.nn.functional as F

    from nbv.learn.dataset import soft_targets

    gain = np.zeros((1, 14))
    gain[0, [2, 5, 9]] = [0.2, 0.15, 0.3]          # class 9 is valid but gains most: the label
    valid = np.zeros((1, 14), bool)
    valid[0, [2, 5, 9]] = True
    gain[0, 0] = 0.9                                # large gain, invalid: weight 0
    q = soft_targets(gain, valid, temperature=0.5)
    # (g - g*) / (T g*) = (0.2-0.3)/0.15, (0.15-0.3)/0.15, 0 -> e^-2/3, e^-1, 1
    w = np.array([math.exp(-2 / 3), math.exp(-1), 1.0])
    np.testing.assert_allclose(q[0, [2, 5, 9]], w / w.sum(), rtol=1e-6)
    assert q[0, 0] == 0 and q.sum() == pytest.approx(1) and int(q.argmax()) == 9
    logits = torch.zeros(1, 14)
    logits[0, 9] = math.log(2.0)                    # p_9 = 2/15, the others 1/15
    loss = F.cross_entropy(logits, torch.from_numpy(q))
    want = -(q[0, 9] * math.log(2 / 15) + (q[0, 2] + q[0, 5]) * math.log(1 / 15))
    assert loss.item() == pytest.approx(want, rel=1e-6)
    with pytest.raises(NBVError, match="no valid candidate"):
        soft_targets(gain, np.zeros((1, 14), bool), 0.5)


def test_soft_targets_over_all_candidates(dataset):
    """train.soft_candidates=all weighs every candidate by its gain alone (the unconstrained
    oracle's view), valid or not; valid (the default) keeps the oracle's constraints."""
    from nbv.learn.dataset import NBVDataset, soft_targets

    idx = dataset if dataset.name == "index.json" else dataset / "index.json"
    valid = NBVDataset(idx, target="soft")
    free = NBVDataset(idx, target="soft", candidates="all")
    shards = [read_shard(p) for p in free.paths]
    gain = np.concatenate([s.fields["class_gain"] for s in shards])
    ok = np.concatenate([s.fields["class_valid"] for s in shards])
    np.testing.assert_array_equal(free.soft.numpy(), soft_targets(gain, np.ones_like(ok), 0.25))
    np.testing.assert_array_equal(valid.soft.numpy(), soft_targets(gain, ok, 0.25))
    assert (free.soft.numpy() > 0).all()             # every candidate weighs something
    assert (valid.soft.numpy()[~ok] == 0).all()
    np.testing.assert_array_equal(free.soft.numpy().argmax(1), gain.argmax(1))
    # an invalid candidate that gains most is the free target's mode and weighs nothing in valid
    g = np.zeros((1, 14))
    g[0, [0, 9]] = [0.9, 0.3]
    v = np.zeros((1, 14), bool)
    v[0, 9] = True
    assert soft_targets(g, v, 0.25)[0, 0] == 0
    q = soft_targets(g, np.ones_like(v), 0.25)[0]
    # (g - g*) / (T g*): 0 for class 0, (0.3 - 0.9) / 0.225 for class 9, -1 / 0.25 for the rest
    w = np.exp([0.0, -0.6 / 0.225] + [-4.0] * 12)
    np.testing.assert_allclose(q[[0, 9] + [c for c in range(14) if c not in (0, 9)]],
                               w / w.sum(), rtol=1e-6)
    with pytest.raises(NBVError, match="train.soft_candidates='some'"):
        NBVDataset(idx, target="soft", candidates="some")
    from nbv.checks import check_train_config

    with pytest.raises(NBVError, match=r"train.soft_candidates='some': expected valid \| all"):
        check_train_config(make_cfg(["train.soft_candidates=some"]).train)


def test_stake_weights_by_hand():
    """train.example_weight=stake: an example's stake is its best candidate's value less its
    candidates' mean; its weight that stake over the mean stake of its iteration (the first
    examples' means kept for appended ones; an iteration of stakes all 0 weighs 1)."""
    from nbv.learn.dataset import stake_scales, stake_weights, stakes

    v = np.zeros((4, 14))
    ok = np.zeros((4, 14), bool)
    v[0, [1, 2]], ok[0, [1, 2]] = [0.3, 0.1], True       # stake 0.3 - 0.2 = 0.1
    v[1, [3, 4, 5]], ok[1, [3, 4, 5]] = [0.05, 0.05, 0.05], True    # all alike: 0
    v[2, [0, 7]], ok[2, [0, 7]] = [0.9, 0.5], True       # 0.9 - 0.7 = 0.2
    v[2, 8] = 5.0                                         # not a candidate: ignored
    v[3, :] = np.arange(14) / 100                         # no candidate: over all, 0.13 - 0.065
    s = stakes(v, ok)
    np.testing.assert_allclose(s, [0.1, 0.0, 0.2, 0.065], atol=1e-12)
    it = np.array([0, 0, 1, 1])
    sc = stake_scales(s, it)
    assert sc == pytest.approx({0: 0.05, 1: 0.1325})
    w = stake_weights(s, it, sc)
    np.testing.assert_allclose(w, [2.0, 0.0, 0.2 / 0.1325, 0.065 / 0.1325], rtol=1e-6, atol=1e-7)
    for k in (0, 1):                                      # each iteration keeps its weight
        assert w[it == k].mean() == pytest.approx(1.0)
    # appended examples: the first scales; a new iteration its own mean; all-0 stakes weigh 1
    np.testing.assert_allclose(stake_weights(np.array([0.1, 0.3, 0.1, 0.0]),
                                             np.array([0, 2, 2, 3]), sc),
                               [2.0, 1.5, 0.5, 1.0], rtol=1e-6)


def test_stake_weighted_dataset_and_loss(dataset, tmp_path):
    """The dataset's weights are stake_weights of its shards' gains (over the valid candidates
    for hard labels and train.soft_candidates=valid, over all with all), its targets unchanged;
    the weighted loss of an epoch is mean(w * cross-entropy); uniform (the default) has none and
    leaves a training's fingerprint as it was."""
    import torch.nn.functional as F

    from nbv.learn.dataset import NBVDataset, stake_scales, stake_weights, stakes
    from nbv.learn.job import TrainSpec

    idx = dataset if dataset.name == "index.json" else dataset / "index.json"
    plain = NBVDataset(idx, target="soft")
    assert plain.weights is None and plain.example_weights(torch.arange(3), "cpu") is None
    shards = [read_shard(p) for p in plain.paths]
    gain = np.concatenate([s.fields["class_gain"] for s in shards])
    ok = np.concatenate([s.fields["class_valid"] for s in shards])
    it = np.concatenate([s.fields["iteration"] for s in shards])
    # the grids are read shard by shard into one tensor: the shards' grids, in order
    np.testing.assert_array_equal(plain.grids.numpy(), np.concatenate([s.grids for s in shards]))
    for cand, mask in (("valid", ok), ("all", np.ones_like(ok))):
        d = NBVDataset(idx, target="soft", candidates=cand, weighting="stake")
        s = stakes(gain, mask)
        np.testing.assert_array_equal(d.weights.numpy(), stake_weights(s, it, stake_scales(s, it)))
        np.testing.assert_array_equal(d.soft.numpy(),
                                      NBVDataset(idx, target="soft", candidates=cand).soft.numpy())
    hard = NBVDataset(idx, weighting="stake")
    s = stakes(gain, ok)
    np.testing.assert_array_equal(hard.weights.numpy(), stake_weights(s, it, stake_scales(s, it)))
    assert hard.weights.mean().item() == pytest.approx(1.0, rel=1e-5)
    # appended shards are weighed by the first shards' scales
    n0 = len(hard)
    first = read_shard(hard.paths[0])
    new = hard.add_shards([first.path])
    s0 = stakes(first.fields["class_gain"], first.fields["class_valid"])
    np.testing.assert_array_equal(hard.weights[new].numpy(),
                                  stake_weights(s0, first.fields["iteration"], hard.stake_scales))
    assert len(hard.weights) == len(hard) == n0 + len(new)
    assert hard.paths == plain.paths + [first.path]
    np.testing.assert_array_equal(hard.grids[new].numpy(), first.grids)
    np.testing.assert_array_equal(hard.grids[:n0].numpy(), plain.grids.numpy())
    assert len(hard.labels) == len(hard.gains) == len(hard.objects) == len(hard)
    with pytest.raises(NBVError, match="train.example_weight='some'"):
        NBVDataset(idx, weighting="some")
    # the loss of one weighted batch, against its definition
    from nbv.learn.loop import Stepper, train_epoch
    from nbv.models import NBVNet

    torch.manual_seed(0)
    model = NBVNet(dropout=0.0)
    b = torch.arange(8)
    x, y = hard.batch(b)
    with torch.no_grad():
        want = float((F.cross_entropy(model(x), y, reduction="none") * hard.weights[b]).mean())
    opt = torch.optim.SGD(model.parameters(), lr=0.0)
    steps = Stepper(model, opt, batch_size=8, seed=0, device=torch.device("cpu"))
    got = train_epoch(steps, hard, b, 1)["train_loss"]
    assert got == pytest.approx(want, rel=1e-5)
    # the default leaves a fingerprint as before (test_specs_read_as_the_config_did); stake not
    assert TrainSpec().as_config()["example_weight"] == "uniform"
    f0, f1 = fingerprint_of(make_cfg([])), fingerprint_of(make_cfg(["train.example_weight=stake"]))
    assert "example_weight" not in f0 and '"example_weight": "stake"' in f1
    from nbv.checks import check_train_config

    with pytest.raises(NBVError, match=r"train.example_weight='some': expected uniform \| stake"):
        check_train_config(make_cfg(["train.example_weight=some"]).train)


def test_soft_target_training_runs_and_is_recorded(dataset, results, tmp_path):
    run(train_cfg(dataset, tmp_path / "soft", "voxnet", 2, "train.target=soft", "tracking=false"))
    m = json.loads((tmp_path / "soft" / "metrics.json").read_text())
    assert m["epochs_run"] == 2 and np.isfinite(m["history"]["train_loss"]).all()


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_checkpoint_chosen_on_validation_objects(dataset, results, tmp_path):
    """train.val_objects keeps whole objects out of training and testing; the checkpoint is chosen
    on them, and the best-on-test epoch is reported beside it."""
    from nbv.learn.splits import SplitSpec, make_split

    objs = np.array(["a"] * 5 + ["b"] * 5 + ["c"] * 5 + ["d"] * 5)
    tr, te, va, info = make_split(objs, SplitSpec("example", 0.2, 0, val_objects=("c",)))
    assert set(objs[va.numpy()]) == {"c"} and "c" not in set(objs[tr.numpy()]) | set(objs[te.numpy()])
    assert len(tr) + len(te) + len(va) == 20 and info["val_objects"] == ["c"]
    tr, te, va, info = make_split(objs, SplitSpec("object", 0.25, 0, val_fraction=0.3))
    assert len(info["test_objects"]) == 1 and len(info["val_objects"]) == 1
    assert not set(info["val_objects"]) & set(info["test_objects"])
    tr0, te0, va0, _ = make_split(objs, SplitSpec("example", 0.2, 0))   # off: the paper's split
    assert len(va0) == 0 and len(tr0) + len(te0) == 20
    with pytest.raises(NBVError, match="val_objects"):
        make_split(objs, SplitSpec("example", 0.2, 0, val_objects=("zzz",)))
    out = tmp_path / "val"
    run(train_cfg(dataset, out, "voxnet", 3, "train.val_objects=[obj2]", "tracking=false"))
    m = json.loads((out / "metrics.json").read_text())
    assert m["selected_on"] == "validation objects" and m["split"]["val_objects"] == ["obj2"]
    h = m["history"]
    # chosen by the gain share on the validation objects (train.select_metric=gain, the default)
    assert m["selected_by"] == "val_gain" and len(h["val_gain"]) == 3
    assert m["best"]["val_gain"] == max(h["val_gain"])
    assert m["best"]["epoch"] == 1 + h["val_gain"].index(max(h["val_gain"]))
    assert m["best_on_test"]["test_acc"] == max(h["test_acc"])
    out2 = tmp_path / "val_acc"
    run(train_cfg(dataset, out2, "voxnet", 3, "train.val_objects=[obj2]", "tracking=false",
                  "train.select_metric=acc"))
    m2 = json.loads((out2 / "metrics.json").read_text())
    assert m2["selected_by"] == "val_acc"
    assert m2["best"]["val_acc"] == max(m2["history"]["val_acc"])
    with pytest.raises(NBVError, match="select_metric"):
        run(train_cfg(dataset, tmp_path / "x", "fc", 1, "train.val_objects=[obj2]",
                      "tracking=false", "train.select_metric=top5"))
    assert m["split"]["n_train"] + m["split"]["n_test"] == 80 and m["split"]["n_val"] == 40


def test_gain_share_by_hand():
    """evaluate()'s gain share: mean of min(1, g(pred) / g(label)) over the examples."""
    from nbv.learn.loop import evaluate

    class Data:
        gains = torch.tensor([[0.2, 0.1] + [0.0] * 12, [0.05, 0.1] + [0.0] * 12,
                              [0.3, 0.2] + [0.0] * 12])
        labels = torch.tensor([0, 1, 1])

        def batch(self, idx, device, memory_format):
            return torch.zeros(len(idx), 1, 2, 2, 2), self.labels.index_select(0, idx)

    class AlwaysClass0(torch.nn.Module):
        def forward(self, x):
            out = torch.zeros(len(x), 14)
            out[:, 0] = 1.0
            return out

    m, conf = evaluate(AlwaysClass0(), Data(), torch.arange(3), 2, "cpu", "fp32")
    # example 0: label 0 (1.0); example 1: 0.05 / 0.1 = 0.5; example 2: min(1, 0.3 / 0.2) = 1
    assert m["test_gain"] == pytest.approx((1.0 + 0.5 + 1.0) / 3)
    assert m["test_acc"] == pytest.approx(1 / 3) and int(conf.sum()) == 3


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_cosine_schedule_by_epoch_and_recorded(dataset, results, tmp_path, caplog):
    from nbv.learn.fit import epoch_lr
    from nbv.learn.job import TrainSpec

    t = TrainSpec(lr=1e-3, lr_schedule="cosine")
    lrs = [epoch_lr(t, e, 5) for e in range(1, 6)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-5)
    assert lrs[2] == pytest.approx(1e-3 * (0.01 + 0.99 * 0.5))      # half way: cos(pi/2) = 0
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    assert epoch_lr(TrainSpec(lr=1e-3, lr_schedule="constant"), 4, 5) == 1e-3
    out = tmp_path / "cos"
    run(train_cfg(dataset, out, "voxnet", 3, "train.lr_schedule=cosine", "tracking=false"))
    h = json.loads((out / "metrics.json").read_text())["history"]
    assert h["lr"] == pytest.approx([epoch_lr(t, e, 3) for e in (1, 2, 3)])
    # another budget changes every epoch's rate: last.pt of the 3-epoch run is not resumed
    caplog.clear()
    run(train_cfg(dataset, out, "voxnet", 4, "train.lr_schedule=cosine", "tracking=false"))
    assert "not resuming" in caplog.text and "resuming voxnet" not in caplog.text
    h4 = json.loads((out / "metrics.json").read_text())["history"]
    assert h4["lr"] == pytest.approx([epoch_lr(t, e, 4) for e in (1, 2, 3, 4)])
    # a constant rate does not depend on the budget: the same run extended by one epoch resumes
    const = tmp_path / "const"
    run(train_cfg(dataset, const, "voxnet", 2, "train.lr_schedule=constant", "tracking=false"))
    caplog.clear()
    caplog.set_level(logging.INFO, logger="nbv.train")
    run(train_cfg(dataset, const, "voxnet", 3, "train.lr_schedule=constant", "tracking=false"))
    assert "resuming voxnet from epoch 3" in caplog.text
    hc = json.loads((const / "metrics.json").read_text())["history"]
    assert len(hc["train_loss"]) == 3      # resume == uninterrupted: test_resume_equals_...
    with pytest.raises(NBVError, match="lr_schedule"):
        run(train_cfg(dataset, tmp_path / "bad", "voxnet", 1, "train.lr_schedule=step",
                      "tracking=false"))


def test_a_checkpoint_is_the_same_bytes_whatever_its_name(tmp_path):
    """The same state gives the same bytes (torch names a checkpoint's inner folder after the file
    it is given; ours gets an open file, so neither the name nor the temporary name's pid shows)."""
    import torch

    from nbv.learn.checkpoints import load_checkpoint, save_checkpoint

    state = {"model": {"w": torch.arange(6.0).reshape(2, 3)}, "epoch": 3}
    save_checkpoint(tmp_path / "a" / "best.pt", **state)
    save_checkpoint(tmp_path / "b" / "last.pt", **state)
    assert (tmp_path / "a" / "best.pt").read_bytes() == (tmp_path / "b" / "last.pt").read_bytes()
    assert torch.equal(load_checkpoint(tmp_path / "b" / "last.pt")["model"]["w"], state["model"]["w"])


@pytest.mark.parametrize("model", ["nbvnet", "voxnet", "fc"])
def test_quick_preset_sets_the_fc_init_and_dropout_of_whichever_network(model):
    """experiment=quick changes two model keys for every network (short training); the paper's
    settings keep PyTorch's FC init and the paper's dropout."""
    from nbv.learn.loop import build_model
    from nbv.stages.train import model_spec

    q = make_cfg(["experiment=quick", f"model={model}"])
    assert q.model.fc_init == "glorot" and q.model.dropout == 0.1
    m = build_model(model_spec(q))
    drops = {x.p for x in m.modules() if isinstance(x, torch.nn.Dropout)} - {0.0}
    assert drops == {0.1}
    assert all((x.bias == 0).all() for x in m.modules() if isinstance(x, torch.nn.Linear))
    p = make_cfg([f"model={model}"])
    assert p.model.fc_init == "default" and p.model.dropout != 0.1


def test_weight_average_by_hand():
    """train.ema: the first update copies the weights, each later one moves the average by
    1 - min(decay, (1 + n) / (10 + n)) towards them (n: updates so far)."""
    from nbv.learn.averaging import ema_decay_at, weight_average

    assert ema_decay_at(0.99, 1) == pytest.approx(2 / 11)
    assert ema_decay_at(0.99, 90) == pytest.approx(91 / 100)
    assert ema_decay_at(0.99, 10_000) == 0.99
    assert weight_average(torch.nn.Linear(2, 1), None) is None
    for bad in (0, 1, 1.5, True, "0.9"):
        with pytest.raises(NBVError, match=r"train\.ema"):
            weight_average(torch.nn.Linear(2, 1), bad)
    net = torch.nn.Linear(2, 1)
    avg = weight_average(net, 0.5)
    w = [torch.tensor([[1.0, 2.0]]), torch.tensor([[3.0, 6.0]]), torch.tensor([[5.0, 2.0]])]
    expect = None
    for n, wi in enumerate(w):
        with torch.no_grad():
            net.weight.copy_(wi)
        avg.update_parameters(net)
        d = ema_decay_at(0.5, n)
        expect = wi.clone() if expect is None else d * expect + (1 - d) * wi
        assert torch.allclose(avg.module.weight, expect)
    # d_1 = 2/11, d_2 = min(0.5, 3/12) = 0.25: (1, 2) -> (2.636, 5.273) -> (4.409, 2.818)
    assert torch.allclose(avg.module.weight, torch.tensor([[4.4091, 2.8182]]), atol=1e-4)
    assert type(avg.module) is torch.nn.Linear and avg.module is not net


def test_ema_training_keeps_the_average_and_resumes_exactly(dataset, results, tmp_path):
    """best.pt holds the averaged weights (what was scored), last.pt the trained ones and the
    average; an interrupted run resumes both and ends where the uninterrupted run ends."""
    from nbv.learn.checkpoints import load_checkpoint

    common = ["train.ema=0.9", "train.log_model=false", "tracking=false"]
    a, c = tmp_path / "a", tmp_path / "c"
    run(train_cfg(dataset, a, "nbvnet", 3, *common))
    run(train_cfg(dataset, c, "nbvnet", 3, "train.stop_after=1", *common))
    run(train_cfg(dataset, c, "nbvnet", 3, *common))
    ha, hc = (json.loads((d / "metrics.json").read_text()) for d in (a, c))
    assert ha["ema"] == 0.9
    for k in ("train_loss", "test_loss", "test_acc"):
        assert ha["history"][k] == pytest.approx(hc["history"][k], rel=1e-6, abs=1e-7), k
    last = load_checkpoint(a / "last.pt")
    assert int(last["ema"]["n_averaged"]) == 3 * 3       # 3 epochs of 3 batches (96 / 40)
    w = "fc5.weight"
    assert not torch.equal(last["model"][w], last["ema"]["module." + w])
    one = tmp_path / "one"                               # one epoch: best.pt is that epoch's
    run(train_cfg(dataset, one, "nbvnet", 1, *common))
    l1, b1 = load_checkpoint(one / "last.pt"), load_checkpoint(one / "best.pt")
    assert all(torch.equal(b1["model"][k], l1["ema"]["module." + k]) for k in b1["model"])
    cl = load_checkpoint(c / "last.pt")
    assert torch.allclose(cl["ema"]["module." + w], last["ema"]["module." + w], atol=1e-6)
    from nbv.planning.network import load_model   # a planner from last.pt plans with the average

    m_last, _ = load_model(one / "last.pt")
    assert all(torch.equal(v, b1["model"][k]) for k, v in m_last.state_dict().items())
    with pytest.raises(NBVError, match=r"train\.ema"):
        run(train_cfg(dataset, tmp_path / "bad", "nbvnet", 1, "train.ema=1.0", "tracking=false"))


def test_training_benchmark_runs_on_the_training_code():
    """benchmarks/train.py drives nbv.learn.loop.train_epoch (and the weight average) on synthetic
    grids: a tiny run completes and reports an epoch time for each setting (figures unchecked)."""
    r = subprocess.run([sys.executable, "benchmarks/train.py", "--models", "nbvnet",
                        "--examples", "64", "--batch", "32", "--steps", "1", "--fastest-of", "0",
                        "--latency-runs", "3", "--no-floor", "--no-record", "--threads", "1",
                        "--ema", "0.99", "--ema-reps", "1"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["epoch_s"]["nbvnet"] > 0 and res["latency_ms"]["nbvnet"] > 0
    assert res["ema"]["nbvnet"]["decay"] == 0.99
    assert len(res["ema"]["nbvnet"]["ema_epoch_s"]) == 1 and res["ema"]["nbvnet"]["ema_epoch_s"][0] > 0


def test_viewnet_trains_and_plans_from_its_checkpoint(dataset, results, tmp_path):
    """ViewNet goes through the same training, checkpoint and planner path as the paper's
    networks: best.pt names it, rebuilds it with the view sphere's rotations, and scores a grid."""
    from nbv.models import ViewNet
    from nbv.planning.network import load_network

    out = tmp_path / "vn"
    run(train_cfg(dataset, out, "viewnet", 1, "tracking=false", "train.log_model=false"))
    m = json.loads((out / "metrics.json").read_text())
    assert m["model"] == "viewnet" and m["n_params"] == 280_081
    planner = load_network(out / "best.pt")
    assert planner.name == "viewnet" and isinstance(planner.model, ViewNet)
    assert planner.path == "torch"                  # no fused kernel: the plain module plans
    ck = torch.load(out / "best.pt", weights_only=True)
    assert json.loads(ck["config"])["model"]["classes"] == "even"
    x = torch.rand(2, 1, 32, 32, 32)
    with torch.no_grad():
        s = planner.model(x)
    assert s.shape == (2, 14) and torch.isfinite(s).all()


def test_checkpoint_chosen_by_the_networks_own_episodes_on_validation_objects(dataset, tmp_path):
    """train.select_metric=coverage: every epoch the network plans fixed-budget episodes on the
    validation objects; the chosen checkpoint is the epoch of best mean coverage after
    select_views, and the evaluation stage's episodes with best.pt give the same figures."""
    from nbv.geometry.mesh import o3d, sample_surface
    from nbv.recon.evaluation import EvalSpec, evaluate_object
    from nbv.specs import plain

    from .conftest import box_mesh

    meshes = tmp_path / "objects"
    (meshes / "obj2").mkdir(parents=True)
    mesh = box_mesh((0.12, 0.06, 0.04))
    o3d().io.write_triangle_mesh(str(meshes / "obj2" / "mesh.ply"), mesh.to_o3d())
    W = sample_surface(mesh, 0.004, seed=0)
    save_npz(meshes / "obj2" / "surface.npz", points=W)
    small = ["sensor.width=160", "sensor.height=120", "sensor.fx=131.25", "sensor.fy=131.25",
             "viewsphere.n_initial=12", "eval.n_episodes=3", "tracking=false",
             "train.val_objects=[obj2]", "train.select_metric=coverage", "train.select_views=[2,3]",
             f"train.val_meshes={meshes}"]
    out = tmp_path / "cov"
    cfg = train_cfg(dataset, out, "nbvnet", 3, *small)
    run(cfg)
    m = json.loads((out / "metrics.json").read_text())
    h = m["history"]
    assert m["selected_by"] == "val_coverage" and len(h["val_coverage"]) == 3
    assert m["best"]["val_coverage"] == max(h["val_coverage"])
    assert m["best"]["epoch"] == 1 + h["val_coverage"].index(max(h["val_coverage"]))
    for e in range(3):
        assert np.isclose(h["val_coverage"][e],
                          (h["val_coverage_at_2"][e] + h["val_coverage_at_3"][e]) / 2)
    # the evaluation stage, from best.pt, on the same object and episodes
    from nbv.geometry.mesh import load_mesh

    ev_cfg = train_cfg(dataset, out, "nbvnet", 3, *small, "eval.planners=[nbvnet]",
                       f"eval.models.nbvnet={out / 'best.pt'}", "eval.protocols=[budget]",
                       "eval.budget=3")
    episodes, world, _ = evaluate_object(load_mesh(meshes / "obj2" / "mesh.ply"), W,
                                         EvalSpec.from_config(plain(ev_cfg)), "obj2")
    got = [np.mean([ep.coverage[k] for ep in episodes]) for k in (2, 3)]
    assert np.allclose(got, [m["best"]["val_coverage_at_2"], m["best"]["val_coverage_at_3"]],
                       atol=1e-12)
    # a validation object without a mesh is named with the option that says where meshes are
    with pytest.raises(NBVError, match="train.val_meshes"):
        run(train_cfg(dataset, tmp_path / "x", "nbvnet", 1, *small[:-1],
                      f"train.val_meshes={tmp_path / 'none'}"))
    with pytest.raises(NBVError, match="select_views"):
        run(train_cfg(dataset, tmp_path / "y", "nbvnet", 1, *small[:-2], "train.select_views=[0]"))


def test_objects_outside_the_dataset_choose_the_checkpoint(dataset, tmp_path):
    """train.select_objects: whole objects that are not in the dataset plan the episodes that
    choose the checkpoint; with val_fraction=0 every dataset object trains. One that is in the
    dataset, or held out for the evaluation, or without select_metric=coverage, is refused."""
    from nbv.geometry.mesh import o3d, sample_surface

    from .conftest import box_mesh

    meshes = tmp_path / "objects"
    (meshes / "extra").mkdir(parents=True)
    mesh = box_mesh((0.10, 0.07, 0.05))
    o3d().io.write_triangle_mesh(str(meshes / "extra" / "mesh.ply"), mesh.to_o3d())
    save_npz(meshes / "extra" / "surface.npz", points=sample_surface(mesh, 0.004, seed=0))
    small = ["sensor.width=160", "sensor.height=120", "sensor.fx=131.25", "sensor.fy=131.25",
             "viewsphere.n_initial=12", "eval.n_episodes=2", "tracking=false",
             "train.select_metric=coverage", "train.select_views=[2]", f"train.val_meshes={meshes}"]
    out = tmp_path / "sel"
    run(train_cfg(dataset, out, "nbvnet", 2, *small, "train.select_objects=[extra]"))
    m = json.loads((out / "metrics.json").read_text())
    h = m["history"]
    assert m["selected_by"] == "val_coverage" and m["selected_on"] == "validation objects"
    assert m["split"]["select_objects"] == ["extra"] and m["split"]["val_objects"] == []
    assert m["split"]["n_val"] == 0 and "val_gain" not in h       # no example held out for it
    assert len(h["val_coverage"]) == 2 and 0 < max(h["val_coverage"]) <= 1
    assert m["best"]["epoch"] == 1 + h["val_coverage"].index(max(h["val_coverage"]))
    for bad, match in ((["train.select_objects=[obj1]"], r"\['obj1'\] in the dataset"),
                       (["train.select_objects=[extra]", "objects.test=[extra]"],
                        "held out for the evaluation"),
                       (["train.select_objects=[extra]", "train.select_metric=gain"],
                        "only train.select_metric=coverage")):
        with pytest.raises(NBVError, match=match):
            run(train_cfg(dataset, tmp_path / "bad", "nbvnet", 1, *small, *bad))
        assert not (tmp_path / "bad" / "metrics.json").exists()
