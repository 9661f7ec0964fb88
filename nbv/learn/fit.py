"""One training run (:class:`Training`) from its :class:`~nbv.learn.job.TrainJob`: data, split,
model, resume, the epochs, the best checkpoint, metrics and the confusion matrix, tracked in
MLflow through the job's tracker (what ``nbv.stages.train`` runs, after building the job from
its config).

Rerunning with ``last.pt`` present resumes the same MLflow run from the next epoch and gives the
curves an uninterrupted run gives: the shuffling and dropout of epoch e depend only on
(:func:`training_seed`, e).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import NUM_CLASSES
from ..io import FileLock, NBVError, write_json
from ..models import count_parameters
from .averaging import weight_average
from .checkpoints import fingerprint, initial_weights, load_checkpoint, publish, save_checkpoint
from .dagger import DaggerRound, collect_round, inputs_of, round_dir, round_shards
from .dataset import NBVDataset
from .job import TrainJob, TrainSpec
from .loop import (Stepper, build_model, evaluate, make_optimizer, precision_ctx,
                   retain_freed_memory, select_device, train_epoch)
from .registry import describe_version
from .runs import _log_model, registered_name
from .splits import SplitSpec, make_split, selection_objects

log = logging.getLogger("nbv.train")


VAL_KEYS = ["val_loss", "val_acc", "val_top3", "val_gain"]
HIST_KEYS = ["train_loss", "train_acc", "train_top3", "test_loss", "test_acc", "test_top3",
             "test_gain", "lr",
             "epoch_seconds"]


def epoch_lr(t: TrainSpec, epoch: int, epochs: int) -> float:
    """The learning rate of epoch ``epoch`` (1-based) of ``epochs``: ``train.lr`` throughout
    (``lr_schedule: constant``, the paper) or a half cosine from it down to ``lr / 100`` at the
    last epoch (``cosine``)."""
    lr = float(t.lr)
    if str(t.lr_schedule) != "cosine" or epochs <= 1:
        return lr
    f = (epoch - 1) / (epochs - 1)
    return lr * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * f)))


def training_seed(t: TrainSpec, seed: int) -> int:
    """The seed of the initial weights, batch order and dropout: ``train.seed``, or the top-level
    ``seed`` (which the data stages read too) when that is null."""
    return int(seed if t.seed is None else t.seed)


_HELD: list = []


def hold_folder(out) -> None:
    """Take the training folder for this process (an exclusive lock on ``out/.train.lock``, held
    until :func:`release_folders`, which removes it): two trainers never write one folder's
    checkpoints at once. A lock file left by a killed trainer holds nothing and is taken over."""
    lock = FileLock(out / ".train.lock")
    try:
        lock.acquire(block=False)
    except BlockingIOError:
        who = lock.read_note() or "another process"
        lock.release()
        raise NBVError(f"{out}: {who} is training into this folder; wait for it to finish or "
                       "stop it (two trainers must not share a folder)") from None
    lock.note(f"pid {os.getpid()}")
    _HELD.append(lock)


def release_folders() -> None:
    """Let go of the folders :func:`hold_folder` took, removing their lock files (at the end of
    every training, also one that failed)."""
    while _HELD:
        _HELD.pop().release()


# ------------------------------------------------------------------------------ the run's parts

@dataclass
class Examples:
    """The dataset and its split: index tensors of the training (grown by the DAgger rounds),
    test and validation examples, and the split's description for metrics.json."""

    data: NBVDataset
    train: torch.Tensor
    test: torch.Tensor
    val: torch.Tensor
    info: dict


@dataclass
class Choice:
    """How the checkpoint is chosen and what every epoch records: ``select``, the metric chosen
    on (``val_<select_metric>`` or ``test_acc``); ``keys``, the history's; ``episodes``, the
    validation episodes of ``select_metric: coverage`` (None otherwise)."""

    select: str
    keys: list[str]
    episodes: Any = None


@dataclass
class Nets:
    """The network being trained and what is scored: ``model`` and its forward (the model or
    its accelerated forward), the optimizer, the weight average of ``train.ema`` (None without
    it); ``scored``, the average's network or the model (evaluated, chosen and saved as best.pt)
    and its forward."""

    model: torch.nn.Module
    forward: Any
    opt: torch.optim.Optimizer
    ema: Any
    scored: torch.nn.Module
    score_forward: Any
    device: torch.device
    precision: str
    kernels: bool
    n_params: int


@dataclass
class Progress:
    """What the epochs accumulate, and ``last.pt`` keeps to resume them."""

    hist: dict[str, list]
    best: dict
    start: int = 1
    best_test: dict = field(default_factory=lambda: {"test_acc": -1.0, "epoch": 0})
    best_conf: torch.Tensor | None = None
    run_id: str | None = None
    conf: torch.Tensor | None = None          # the last epoch's test confusion matrix
    dagger_info: list = field(default_factory=list)
    stopped_early: bool = False


@dataclass(frozen=True)
class Files:
    """The training folder's checkpoints. ``best.pt`` is a hard link to ``.best-state.pt``: a
    workflow that deletes its declared outputs before rerunning a job (Snakemake does) leaves
    the resume state intact."""

    out: Path

    @property
    def last(self) -> Path:
        return self.out / "last.pt"

    @property
    def best(self) -> Path:
        return self.out / "best.pt"

    @property
    def best_state(self) -> Path:
        return self.out / ".best-state.pt"


# ------------------------------------------------------------------------------ the run

class Training:
    """One training run of ``job``: :meth:`setup` (everything that can be wrong is checked
    before anything is written), :meth:`resume` (from ``last.pt`` when it fits), then, inside
    the MLflow run, the epochs (:meth:`epoch`) and :meth:`finish` (metrics.json, the confusion
    matrix, the logged model). :meth:`run` does it all and returns the selection score of the
    chosen checkpoint (validation objects when ``train.val_fraction``/``val_objects`` hold some
    out, else test top-1): what the Optuna sweeper maximises. ``interrupted``: whether
    ``train.stop_after`` stopped it before its last epoch (no metrics.json then)."""

    def __init__(self, job: TrainJob):
        self.job, self.t = job, job.train
        self.name = job.model.name
        self.files = Files(Path(job.out))
        self.interrupted = False

    def run(self) -> float:
        """Train (holding the output folder meanwhile); see the class."""
        try:
            self.setup()
            self.resume()
            params = self.params()
            with self.job.tracker.open(self.name, self.progress.run_id, params) as run:
                self.start(run)
                for epoch in range(self.progress.start, self.epochs + 1):
                    if self.epoch(epoch, run):
                        break
                if self.interrupted:
                    return float(self.progress.best[self.choice.select])
                self.finish(run)
            return float(self.progress.best[self.choice.select])
        finally:
            release_folders()

    # --- set-up: everything that can be wrong is checked before training starts

    def setup(self) -> None:
        """Data, split, the checkpoint's choice, the DAgger inputs, the networks."""
        retain_freed_memory()
        self.examples = self._examples()
        self.choice = self._choice()
        self._check_dagger()
        self.nets = self._nets()
        bs, epochs = int(self.t.batch_size), int(self.t.epochs)
        if bs < 1 or epochs < 1:
            raise NBVError(f"train.batch_size={bs}, train.epochs={epochs}: both must be >= 1")
        self.epochs = epochs

    def _examples(self) -> Examples:
        t, index = self.t, self.job.index
        data = NBVDataset(index if str(index).endswith(".json") else [index], resolution=32,
                          target=str(t.target), temperature=float(t.soft_temperature),
                          candidates=str(t.soft_candidates),
                          weighting=str(t.example_weight))
        bad = (data.labels < 0) | (data.labels >= NUM_CLASSES)
        if bool(bad.any()):
            raise NBVError(f"dataset {index}: labels outside 0..{NUM_CLASSES - 1}")
        split = SplitSpec(str(t.split), float(t.test_fraction), int(t.split_seed), t.test_objects,
                          float(t.val_fraction or 0.0), t.val_objects)
        tr, te, va, info = make_split(data.objects, split)
        return Examples(data, tr, te, va, info)

    def _choice(self) -> Choice:
        """Checkpoints (and a sweep's objective) are chosen on the validation objects when there
        are any, else on the test set (the paper's practice): by ``train.select_metric``, the
        gain share by default, since top-1 on a few unseen shapes is near chance and noisy (a
        degenerate object like the bowl, whose views are nearly all as good, has a low top-1 but
        a high gain share); ``coverage``: the network's own fixed-budget episodes on the
        validation objects (nbv/learn/closed_loop.py), and on ``train.select_objects``, whole
        objects outside the dataset."""
        t, ex = self.t, self.examples
        metric = str(t.select_metric or "gain")     # checked by check_train_config
        extra = selection_objects(t.select_objects, t.select_metric, ex.data.objects,
                                  self.job.held_out)
        select = f"val_{metric}" if len(ex.val) or extra else "test_acc"
        keys = HIST_KEYS + (VAL_KEYS if len(ex.val) else [])
        episodes = None
        if metric == "coverage" and (len(ex.val) or extra):
            from .closed_loop import ValidationEpisodes

            data, va_idx = ex.data, ex.val
            sel = self.job.selection()
            views = list(sel.views)
            va_objects = sorted({str(data.objects[i]) for i in va_idx}) + extra
            episodes = ValidationEpisodes(sel, va_objects)
            keys = keys + ["val_coverage"] + [f"val_coverage_at_{k}" for k in views]
            ex.info["select_objects"] = va_objects
        return Choice(select, keys, episodes)

    def _check_dagger(self) -> None:
        """``train.dagger_at``: rounds of the network's own rollouts on the training instances,
        labelled by the oracle, join the training set (nbv/learn/dagger.py, the job's
        :class:`~nbv.learn.dagger.DaggerSpec`); every training instance's inputs are checked
        here."""
        self.dagger = self.job.dagger
        self.rounds = list(self.dagger.epochs)
        self.dagger_instances: list[str] = []
        if self.rounds:
            data, tr_idx = self.examples.data, self.examples.train
            self.dagger_instances = sorted({str(o) for o in data.objects[tr_idx]})
            for o in self.dagger_instances:
                inputs_of(self.dagger.folder, o)

    def _nets(self) -> Nets:
        from .. import kernels

        t = self.t
        device = select_device(str(t.device), t.threads)
        self.seed = training_seed(t, self.job.seed)
        torch.manual_seed(self.seed)
        model = build_model(self.job.model)
        if t.init_from:       # before the average and the kernels copy it
            initial_weights(model, str(t.init_from))
        model = model.to(device)
        precision = str(t.precision)
        with precision_ctx(precision, device):
            pass
        fast = kernels.accelerate(model)      # None with the kernels off: the plain module
        opt = make_optimizer(model, t, fast)
        # train.ema: the moving average of the weights is what is evaluated, chosen and saved as
        # best.pt; last.pt keeps the trained weights (to resume) and the average beside them
        ema = weight_average(model, t.ema)
        scored = ema.module if ema is not None else model
        fast_scored = kernels.accelerate(scored) if ema is not None else fast
        return Nets(model, fast or model, opt, ema, scored, fast_scored or scored, device,
                    precision, fast is not None, count_parameters(model))

    # --- resume

    def resume(self) -> None:
        """Take the folder and continue from ``last.pt`` when it fits (same fingerprint, its
        best-model state present), else start from epoch 1."""
        f, nets = self.files, self.nets
        f.out.mkdir(parents=True, exist_ok=True)
        hold_folder(f.out)
        self.fp = fingerprint(self.t, self.job.model, self.job.seed)
        keys, select = self.choice.keys, self.choice.select
        self.progress = Progress({k: [] for k in keys}, {select: -1.0, "epoch": 0})
        ck = self._resumable()
        if ck is not None:
            nets.model.load_state_dict(ck["model"])
            nets.opt.load_state_dict(ck["optimizer"])
            if nets.ema is not None:
                if "ema" not in ck:
                    raise NBVError(f"{f.last}: has no weight average to resume train.ema from; "
                                   "delete it to train from scratch")
                nets.ema.load_state_dict(ck["ema"])
            torch.set_rng_state(ck["rng"]["torch"])
            p = self.progress
            p.hist = {k: list(ck["history"].get(k, [])) for k in keys}
            p.start, p.best, p.run_id = int(ck["epoch"]) + 1, dict(ck["best"]), ck.get("mlflow_run_id")
            p.best_test = dict(ck.get("best_on_test") or p.best_test)
            p.best_conf = ck.get("best_confusion")
            log.info("resuming %s from epoch %d (%s)", self.name, p.start, f.last)
        elif f.last.exists():
            f.last.unlink()

    def _resumable(self) -> dict | None:
        """``last.pt`` when it may be resumed (republishing ``best.pt`` when it was deleted)."""
        f = self.files
        ck = load_checkpoint(f.last) if self.t.resume and f.last.exists() else None
        if ck is not None and ck.get("fingerprint") != self.fp:
            log.warning("%s was written with another model/training config: not resuming it, "
                        "training from scratch", f.last)
            ck = None
        if ck is not None and int(ck["best"]["epoch"]) > 0 and not f.best_state.exists():
            log.warning("%s lacks its best-model state %s: training from scratch", f.last,
                        f.best_state)
            ck = None
        if ck is not None and int(ck["best"]["epoch"]) > 0 and not f.best.exists():
            publish(f.best_state, f.best)
        return ck

    def params(self) -> dict:
        """The run's MLflow parameters (and the checkpoints' ``config``)."""
        job, nets = self.job, self.nets
        self.params_ = {
            "model": job.model.as_config(), "train": self.t.as_config(), "seed": job.seed,
            "preset": job.preset, "index": str(job.index), "out": str(job.out),
            "n_params": nets.n_params, "device": str(nets.device),
            "threads": torch.get_num_threads(), "split_info": self.examples.info,
            "kernels": nets.kernels}
        self.config = json.dumps(self.params_, default=str)
        return self.params_

    # --- the epochs

    def start(self, run) -> None:
        """The run opened: its id and tags; the DAgger rounds labelled before an interruption,
        read back (never relabelled)."""
        p, ex = self.progress, self.examples
        if run is not None:
            p.run_id = run.run_id
            if p.start == 1:
                run.tags({"nbv.model": self.name, "nbv.split": ex.info["kind"]})
        log.info("%s: %d params, %d train / %d test examples (%s split), %s, %d threads",
                 self.name, self.nets.n_params, len(ex.train), len(ex.test), ex.info["kind"],
                 self.nets.device, torch.get_num_threads())
        scored, dagger_instances = self.nets.scored, self.dagger_instances
        out, start = self.files.out, p.start
        for k, e in enumerate(self.rounds, 1):
            if e < start - 1:
                paths = round_shards(out, k, dagger_instances)
                if paths is None:
                    raise NBVError(f"{self.files.last} resumes at epoch {start}, but DAgger round "
                                   f"{k} (after epoch {e}) is missing or damaged under "
                                   f"{round_dir(out, k)} and the weights that labelled it are "
                                   "gone; delete last.pt to train from scratch")
                paths, info = collect_round(self.dagger, scored, dagger_instances,
                                            DaggerRound(out, k, e))
                ex.train = torch.cat([ex.train, ex.data.add_shards(paths)])
                p.dagger_info.append(info)

    def dagger_round(self, epoch: int, run) -> None:
        """The DAgger round labelled after epoch ``epoch - 1`` joins the training set."""
        ex = self.examples
        k = self.rounds.index(epoch - 1) + 1
        scored, dagger_instances, out = self.nets.scored, self.dagger_instances, self.files.out
        paths, info = collect_round(self.dagger, scored, dagger_instances,
                                    DaggerRound(out, k, epoch - 1), progress=bool(self.t.progress))
        ex.train = torch.cat([ex.train, ex.data.add_shards(paths)])
        self.progress.dagger_info.append(info)
        log.info("%s: %d training examples from epoch %d on", self.name, len(ex.train), epoch)
        if run is not None:
            run.metrics({"dagger_examples": info["examples"],
                         "train_examples": len(ex.train)}, step=epoch)

    def epoch(self, epoch: int, run) -> bool:
        """Epoch ``epoch``: its DAgger round, the steps, the scores, the history, the best
        checkpoint and ``last.pt``; returns whether the run stops here (early stopping, or
        ``train.stop_after``: then :attr:`interrupted`)."""
        if epoch - 1 in self.rounds:
            self.dagger_round(epoch, run)
        m = self._scores(epoch)
        p, keys = self.progress, self.choice.keys
        for k in keys:
            p.hist[k].append(m[k])
        self._log_epoch(epoch, m)
        if run is not None:
            run.metrics(m, step=epoch)
        self._keep_best(epoch, m)
        return self._checkpoint(epoch)

    def _scores(self, epoch: int) -> dict:
        """Train one epoch; its training, test (and validation) scores, rate and seconds."""
        t, nets, ex = self.t, self.nets, self.examples
        t0 = time.perf_counter()
        lr = epoch_lr(t, epoch, self.epochs)
        for g in nets.opt.param_groups:        # a function of the epoch alone: resumes exactly
            g["lr"] = lr
        steps = Stepper(nets.forward, nets.opt, int(t.batch_size), self.seed, nets.device,
                        nets.precision, bool(t.progress),
                        nets.ema.update_parameters if nets.ema is not None else None)
        m = train_epoch(steps, ex.data, ex.train, epoch, f"{self.name} epoch {epoch}/{self.epochs}")
        secs = time.perf_counter() - t0
        te, self.progress.conf = evaluate(nets.score_forward, ex.data, ex.test,
                                          int(t.eval_batch_size), nets.device, nets.precision)
        m.update(te)
        m["lr"] = lr
        if len(ex.val):
            va, _ = evaluate(nets.score_forward, ex.data, ex.val, int(t.eval_batch_size),
                             nets.device, nets.precision)
            m.update({k.replace("test_", "val_"): v for k, v in va.items()})
        if self.choice.episodes is not None:
            m.update({f"val_{k}": v for k, v in self.choice.episodes.coverage(nets.scored).items()})
        m["epoch_seconds"] = secs
        return m

    def _log_epoch(self, epoch: int, m: dict) -> None:
        log.info("%s epoch %d: train loss %.4f acc %.3f | test loss %.4f acc %.3f top3 %.3f "
                 "| %.1f s%s", self.name, epoch, m["train_loss"], m["train_acc"], m["test_loss"],
                 m["test_acc"], m["test_top3"], m["epoch_seconds"],
                 f" | validation gain share {m['val_gain']:.3f}" if len(self.examples.val)
                 else "")
        episodes = self.choice.episodes
        if episodes is not None:
            log.info("%s epoch %d: validation objects' fixed-budget coverage %s", self.name,
                     epoch, ", ".join(f"{100 * m[f'val_coverage_at_{k}']:.2f} % after {k}"
                                      for k in episodes.views))

    def _keep_best(self, epoch: int, m: dict) -> None:
        """The best epochs so far (on test, and on the selection metric: saved as best.pt)."""
        p, keys, select = self.progress, self.choice.keys, self.choice.select
        if m["test_acc"] > p.best_test["test_acc"]:
            p.best_test = {"epoch": epoch, **{k: m[k] for k in keys if k != "epoch_seconds"}}
        if m[select] > p.best[select]:
            p.best = {"epoch": epoch, **{k: m[k] for k in keys if k != "epoch_seconds"}}
            p.best_conf = p.conf
            save_checkpoint(self.files.best_state, model=self.nets.scored.state_dict(),
                            epoch=epoch, best=p.best, model_name=self.name, fingerprint=self.fp,
                            config=self.config)
            publish(self.files.best_state, self.files.best)

    def _checkpoint(self, epoch: int) -> bool:
        """``last.pt`` every ``train.checkpoint_every`` epochs and when the run stops; whether it
        stops (``train.early_stopping`` without gain, ``train.stop_after``)."""
        t, p, nets, epochs = self.t, self.progress, self.nets, self.epochs
        no_gain = epoch - int(p.best["epoch"])
        stop = t.early_stopping is not None and no_gain >= int(t.early_stopping)
        interrupted = t.stop_after is not None and epoch >= int(t.stop_after)
        if epoch % int(t.checkpoint_every) == 0 or stop or interrupted or epoch == epochs:
            save_checkpoint(self.files.last, model=nets.model.state_dict(),
                            optimizer=nets.opt.state_dict(), epoch=epoch, history=p.hist,
                            best=p.best, best_confusion=p.best_conf, best_on_test=p.best_test,
                            rng={"torch": torch.get_rng_state()}, mlflow_run_id=p.run_id,
                            model_name=self.name, fingerprint=self.fp, config=self.config,
                            **({"ema": nets.ema.state_dict()} if nets.ema is not None else {}))
        if stop:
            log.info("early stopping at epoch %d: no %s gain for %d epochs", epoch,
                     self.choice.select.replace("_", " "), no_gain)
            p.stopped_early = True
            return True
        if interrupted and epoch < epochs:
            log.warning("train.stop_after=%s: stopping as if interrupted", t.stop_after)
            self.interrupted = True
            return True
        return False

    # --- the end

    def finish(self, run) -> None:
        """metrics.json, the confusion matrix, and in MLflow the best scores, the logged (and
        registered) best model, the files."""
        from ..figures import save_confusion      # matplotlib, and the report's tables

        p, name, out, select = self.progress, self.name, self.files.out, self.choice.select
        metrics = self.metrics()
        conf_np = (p.best_conf if p.best_conf is not None else p.conf).numpy()
        save_confusion(out, conf_np, f"{name} ({self.job.preset} preset): "
                       f"{self.examples.info['kind']}-split test set, epoch "
                       f"{p.best['epoch']} (acc {p.best['test_acc']:.3f})")
        if run is None:
            write_json(out / "metrics.json", metrics)
            return
        run.metrics({"best_test_acc": p.best["test_acc"], "best_epoch": p.best["epoch"],
                     **({"best_val_acc": p.best["val_acc"], "best_val_gain": p.best["val_gain"]}
                        if select.startswith("val") else {}),
                     **({"best_val_coverage": p.best["val_coverage"]}
                        if self.choice.episodes is not None else {}),
                     "final_test_acc": metrics["final"]["test_acc"],
                     "seconds_per_epoch": metrics["seconds_per_epoch"]})
        model_uri = info = None
        if self.t.log_model:
            bestm = build_model(self.job.model)
            bestm.load_state_dict(load_checkpoint(self.files.best)["model"])
            info = _log_model(run, bestm, self.job.preset, name,
                              register=self.job.tracker.register,
                              split=self.examples.info["kind"])
            model_uri = info.model_uri
        metrics["mlflow_model_uri"] = model_uri
        write_json(out / "metrics.json", metrics)
        if info is not None and getattr(info, "registered_model_version", None):
            # the registry's entry says what the model is and how well it did (nbv.learn.registry)
            describe_version(registered_name(self.job.preset, name, self.examples.info["kind"]),
                             info.registered_model_version, metrics, out / "metrics.json")
        for f in ("metrics.json", "confusion.csv", "confusion.png"):
            run.artifact(out / f)
        run.file_ref("checkpoint_best", self.files.best)
        run.file_ref("checkpoint_last", self.files.last)

    def metrics(self) -> dict:
        """metrics.json (``nbv-train-metrics/1``), less the logged model's URI."""
        p, keys, select, nets = self.progress, self.choice.keys, self.choice.select, self.nets
        done = len(p.hist["test_acc"])
        final = {k: p.hist[k][-1] for k in keys if k != "epoch_seconds"}
        final["epoch"] = done
        secs = p.hist["epoch_seconds"]
        return {
            "schema": "nbv-train-metrics/1", "model": self.name, "preset": self.job.preset,
            "n_params": nets.n_params, "split": self.examples.info, "seed": self.seed,
            "epochs_run": done, "epochs_planned": self.epochs, "stopped_early": p.stopped_early,
            "seconds_per_epoch": float(np.median(secs)) if secs else None,
            "device": str(nets.device), "threads": torch.get_num_threads(),
            "precision": nets.precision, "kernels": nets.kernels, "ema": self.t.ema,
            "history": {"epoch": list(range(1, done + 1)), **p.hist}, "final": final,
            "selected_on": "validation objects" if select.startswith("val") else "test set",
            "selected_by": select,
            "best": p.best, "best_on_test": p.best_test,
            **({"dagger": p.dagger_info, "n_train_final": int(len(self.examples.train))}
               if self.rounds else {}),
            "mlflow_run_id": p.run_id,
            "checkpoints": {"best": str(self.files.best), "last": str(self.files.last)},
        }


def train(job: TrainJob) -> float:
    """Run the training ``job`` (:class:`Training`); the selection score of its checkpoint."""
    return Training(job).run()
