"""One training run from its config: checks, data, split, model, resume, the epochs, the best
checkpoint, metrics and the confusion matrix, tracked in MLflow (what ``nbv.stages.train`` runs).

Rerunning with ``last.pt`` present resumes the same MLflow run from the next epoch and gives the
curves an uninterrupted run gives: the shuffling and dropout of epoch e depend only on
(:func:`training_seed`, e).
"""

from __future__ import annotations

import json
import math
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from .. import NUM_CLASSES, tracking
from ..app import use_kernels
from ..checks import check_model_config, check_train_config
from ..figures import save_confusion
from ..io import NBVError, write_json
from ..models import count_parameters
from .checkpoints import _fingerprint, load_checkpoint, publish, save_checkpoint
from .averaging import weight_average
from ..specs import plain
from .dagger import (DaggerRound, DaggerSpec, collect_round, dagger_epochs, inputs_of, round_dir,
                     round_shards)
from .dataset import NBVDataset
from .loop import (build_model, evaluate, make_optimizer, model_name, precision_ctx,
                   retain_freed_memory, select_device, train_epoch)
from .runs import _ensure_parent_for_multirun, _log_model, _multirun_output_dir, io_paths, open_run
from .splits import make_split, selection_objects

log = logging.getLogger("nbv.train")


VAL_KEYS = ["val_loss", "val_acc", "val_top3", "val_gain"]
HIST_KEYS = ["train_loss", "train_acc", "train_top3", "test_loss", "test_acc", "test_top3",
             "test_gain", "lr",
             "epoch_seconds"]


def epoch_lr(tcfg, epoch: int, epochs: int) -> float:
    """The learning rate of epoch ``epoch`` (1-based) of ``epochs``: ``train.lr`` throughout
    (``lr_schedule: constant``, the paper) or a half cosine from it down to ``lr / 100`` at the
    last epoch (``cosine``)."""
    lr = float(tcfg.lr)
    if str(tcfg.get("lr_schedule", "constant")) != "cosine" or epochs <= 1:
        return lr
    f = (epoch - 1) / (epochs - 1)
    return lr * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * f)))


def training_seed(cfg: DictConfig) -> int:
    """The seed of the initial weights, batch order and dropout: ``train.seed``, or the top-level
    ``seed`` (which the data stages read too) when that is null."""
    s = cfg.train.get("seed")
    return int(cfg.seed if s is None else s)


_HELD: list = []


def hold_folder(out) -> None:
    """Take the training folder for this process (an exclusive lock on ``out/.train.lock``, held
    until it exits): two trainers never write one folder's checkpoints at once."""
    import fcntl

    f = open(out / ".train.lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        who = f.read().strip() or "another process"
        f.close()
        raise NBVError(f"{out}: {who} is training into this folder; wait for it to finish or "
                       "stop it (two trainers must not share a folder)") from None
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()}")
    f.flush()
    _HELD.append(f)


def run_training(cfg: DictConfig) -> float:
    """Train per ``cfg`` (see :func:`_run_training`), holding the output folder meanwhile."""
    try:
        return _run_training(cfg)
    finally:
        while _HELD:
            _HELD.pop().close()


def _run_training(cfg: DictConfig) -> float:
    """Train per ``cfg``; return the selection accuracy of the chosen checkpoint (validation
    objects when ``train.val_fraction``/``val_objects`` hold some out, else test): what the
    Optuna sweeper maximises."""
    from .. import kernels

    tcfg = cfg.train
    check_train_config(tcfg)
    check_model_config(cfg.model)
    use_kernels(cfg)
    name = model_name(cfg)
    retain_freed_memory()
    index, out = io_paths(cfg)
    # --- everything that can be wrong is checked before training starts
    data = NBVDataset(index if str(index).endswith(".json") else [index], resolution=32,
                      target=str(tcfg.get("target", "hard")),
                      temperature=float(tcfg.get("soft_temperature", 0.25)),
                      candidates=str(tcfg.get("soft_candidates", "valid")))
    bad = (data.labels < 0) | (data.labels >= NUM_CLASSES)
    if bool(bad.any()):
        raise NBVError(f"dataset {index}: labels outside 0..{NUM_CLASSES - 1}")
    tr_idx, te_idx, va_idx, split_info = make_split(
        str(tcfg.split), data.objects, float(tcfg.test_fraction), int(tcfg.split_seed),
        tcfg.get("test_objects"), float(tcfg.get("val_fraction") or 0.0), tcfg.get("val_objects"))
    # checkpoints (and a sweep's objective) are chosen on the validation objects when there are
    # any, else on the test set (the paper's practice)
    # (on the validation objects by train.select_metric: gain share by default, since top-1 on a
    # few unseen shapes is near chance and noisy; a degenerate object like the bowl, whose views
    # are nearly all as good, has a low top-1 but a high gain share)
    # (coverage: the network's own fixed-budget episodes on the validation objects,
    # nbv/learn/closed_loop.py)
    metric = str(tcfg.get("select_metric") or "gain")     # checked by check_train_config
    # train.select_objects: whole objects outside the dataset that also choose (coverage only)
    extra = selection_objects(cfg, data.objects)
    select = f"val_{metric}" if len(va_idx) or extra else "test_acc"
    keys = HIST_KEYS + (VAL_KEYS if len(va_idx) else [])
    episodes = None
    if metric == "coverage" and (len(va_idx) or extra):
        from .closed_loop import SelectionSpec, ValidationEpisodes

        sel = SelectionSpec.from_config(plain(tcfg), plain(cfg), Path(index))
        views = list(sel.views)
        va_objects = sorted({str(data.objects[i]) for i in va_idx}) + extra
        episodes = ValidationEpisodes(sel, va_objects)
        keys = keys + ["val_coverage"] + [f"val_coverage_at_{k}" for k in views]
        split_info["select_objects"] = va_objects
    # train.dagger_at: rounds of the network's own rollouts on the training instances, labelled
    # by the oracle, join the training set (nbv/learn/dagger.py)
    rounds = dagger_epochs(plain(tcfg))
    dagger_instances: list[str] = []
    dagger = None
    if rounds:
        dagger = DaggerSpec.from_config(plain(tcfg), plain(cfg.oracle), Path(index))
        dagger_instances = sorted({str(o) for o in data.objects[tr_idx]})
        for o in dagger_instances:
            inputs_of(dagger.folder, o)
    device = select_device(str(tcfg.device), tcfg.get("threads"))
    seed = training_seed(cfg)
    torch.manual_seed(seed)
    model = build_model(cfg).to(device)
    precision = str(tcfg.precision)
    with precision_ctx(precision, device):
        pass
    fast = kernels.accelerate(model)      # None with the kernels off: the plain module
    forward = fast or model
    opt = make_optimizer(model, tcfg, fast)
    # train.ema: the moving average of the weights is what is evaluated, chosen and saved as
    # best.pt; last.pt keeps the trained weights (to resume) and the average beside them
    ema = weight_average(model, tcfg.get("ema"))
    scored = ema.module if ema is not None else model
    fast_scored = kernels.accelerate(scored) if ema is not None else fast
    score_forward = fast_scored or scored
    n_params = count_parameters(model)
    bs, epochs = int(tcfg.batch_size), int(tcfg.epochs)
    if bs < 1 or epochs < 1:
        raise NBVError(f"train.batch_size={bs}, train.epochs={epochs}: both must be >= 1")

    # --- resume
    out.mkdir(parents=True, exist_ok=True)
    hold_folder(out)
    # best.pt is a hard link to .best-state.pt: a workflow that deletes its declared outputs
    # before rerunning a job (Snakemake does) leaves the resume state intact.
    last_p, best_p, best_state = out / "last.pt", out / "best.pt", out / ".best-state.pt"
    hist = {k: [] for k in keys}
    start, best, run_id, best_conf = 1, {select: -1.0, "epoch": 0}, None, None
    best_test = {"test_acc": -1.0, "epoch": 0}
    fp = _fingerprint(cfg)
    ck = load_checkpoint(last_p) if tcfg.get("resume", True) and last_p.exists() else None
    if ck is not None and ck.get("fingerprint") != fp:
        log.warning("%s was written with another model/training config: not resuming it, "
                    "training from scratch", last_p)
        ck = None
    if ck is not None and int(ck["best"]["epoch"]) > 0 and not best_state.exists():
        log.warning("%s lacks its best-model state %s: training from scratch", last_p, best_state)
        ck = None
    if ck is not None and int(ck["best"]["epoch"]) > 0 and not best_p.exists():
        publish(best_state, best_p)
    if ck is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        if ema is not None:
            if "ema" not in ck:
                raise NBVError(f"{last_p}: has no weight average to resume train.ema from; "
                               "delete it to train from scratch")
            ema.load_state_dict(ck["ema"])
        torch.set_rng_state(ck["rng"]["torch"])
        hist = {k: list(ck["history"].get(k, [])) for k in keys}
        start, best, run_id = int(ck["epoch"]) + 1, dict(ck["best"]), ck.get("mlflow_run_id")
        best_test = dict(ck.get("best_on_test") or best_test)
        best_conf = ck.get("best_confusion")
        log.info("resuming %s from epoch %d (%s)", name, start, last_p)
    elif last_p.exists():
        last_p.unlink()

    params = {"model": OmegaConf.to_container(cfg.model, resolve=True),
              "train": OmegaConf.to_container(tcfg, resolve=True), "seed": cfg.seed,
              "preset": cfg.preset, "index": str(index), "out": str(out),
              "n_params": n_params, "device": str(device), "threads": torch.get_num_threads(),
              "split_info": split_info, "kernels": fast is not None}
    _ensure_parent_for_multirun(cfg)
    patience = tcfg.get("early_stopping")
    stop_after = tcfg.get("stop_after")
    stopped_early = False
    with open_run(cfg, name, run_id, params) as run:
        if run is not None:
            run_id = run.run_id
            if start == 1:
                run.tags({"nbv.model": name, "nbv.split": split_info["kind"]})
        log.info("%s: %d params, %d train / %d test examples (%s split), %s, %d threads",
                 name, n_params, len(tr_idx), len(te_idx), split_info["kind"], device,
                 torch.get_num_threads())
        dagger_info = []
        for k, e in enumerate(rounds, 1):
            if e < start - 1:       # labelled before the interruption: read back, never relabelled
                paths = round_shards(out, k, dagger_instances)
                if paths is None:
                    raise NBVError(f"{last_p} resumes at epoch {start}, but DAgger round {k} "
                                   f"(after epoch {e}) is missing or damaged under "
                                   f"{round_dir(out, k)} and the weights that labelled it are "
                                   "gone; delete last.pt to train from scratch")
                paths, info = collect_round(dagger, scored, dagger_instances,
                                            DaggerRound(out, k, e))
                tr_idx = torch.cat([tr_idx, data.add_shards(paths)])
                dagger_info.append(info)
        for epoch in range(start, epochs + 1):
            if epoch - 1 in rounds:
                k = rounds.index(epoch - 1) + 1
                paths, info = collect_round(dagger, scored, dagger_instances,
                                            DaggerRound(out, k, epoch - 1),
                                            progress=bool(tcfg.progress))
                tr_idx = torch.cat([tr_idx, data.add_shards(paths)])
                dagger_info.append(info)
                log.info("%s: %d training examples from epoch %d on", name, len(tr_idx), epoch)
                if run is not None:
                    run.metrics({"dagger_examples": info["examples"],
                                 "train_examples": len(tr_idx)}, step=epoch)
            t0 = time.perf_counter()
            lr = epoch_lr(tcfg, epoch, epochs)
            for g in opt.param_groups:        # a function of the epoch alone: resumes exactly
                g["lr"] = lr
            m = train_epoch(forward, opt, data, tr_idx, bs, seed, epoch, device, precision,
                            bool(tcfg.progress), f"{name} epoch {epoch}/{epochs}",
                            after_step=ema.update_parameters if ema is not None else None)
            secs = time.perf_counter() - t0
            te, conf = evaluate(score_forward, data, te_idx, int(tcfg.eval_batch_size), device,
                                precision)
            m.update(te)
            m["lr"] = lr
            if len(va_idx):
                va, _ = evaluate(score_forward, data, va_idx, int(tcfg.eval_batch_size), device,
                                 precision)
                m.update({k.replace("test_", "val_"): v for k, v in va.items()})
            if episodes is not None:
                m.update({f"val_{k}": v for k, v in episodes.coverage(scored).items()})
            m["epoch_seconds"] = secs
            for k in keys:
                hist[k].append(m[k])
            log.info("%s epoch %d: train loss %.4f acc %.3f | test loss %.4f acc %.3f top3 %.3f "
                     "| %.1f s%s", name, epoch, m["train_loss"], m["train_acc"], m["test_loss"],
                     m["test_acc"], m["test_top3"], secs,
                     f" | validation gain share {m['val_gain']:.3f}" if len(va_idx) else "")
            if episodes is not None:
                log.info("%s epoch %d: validation objects' fixed-budget coverage %s", name, epoch,
                         ", ".join(f"{100 * m[f'val_coverage_at_{k}']:.2f} % after {k}"
                                   for k in episodes.views))
            if run is not None:
                run.metrics(m, step=epoch)
            if m["test_acc"] > best_test["test_acc"]:
                best_test = {"epoch": epoch, **{k: m[k] for k in keys if k != "epoch_seconds"}}
            if m[select] > best[select]:
                best = {"epoch": epoch, **{k: m[k] for k in keys if k != "epoch_seconds"}}
                best_conf = conf
                save_checkpoint(best_state, model=scored.state_dict(), epoch=epoch, best=best,
                                model_name=name, fingerprint=fp,
                                config=json.dumps(params, default=str))
                publish(best_state, best_p)
            no_gain = epoch - int(best["epoch"])
            stop = patience is not None and no_gain >= int(patience)
            interrupted = stop_after is not None and epoch >= int(stop_after)
            if epoch % int(tcfg.get("checkpoint_every", 1)) == 0 or stop or interrupted \
                    or epoch == epochs:
                save_checkpoint(last_p, model=model.state_dict(), optimizer=opt.state_dict(),
                                epoch=epoch, history=hist, best=best, best_confusion=best_conf,
                                best_on_test=best_test,
                                rng={"torch": torch.get_rng_state()}, mlflow_run_id=run_id,
                                model_name=name, fingerprint=fp,
                                config=json.dumps(params, default=str),
                                **({"ema": ema.state_dict()} if ema is not None else {}))
            if stop:
                log.info("early stopping at epoch %d: no %s gain for %d epochs", epoch,
                         select.replace("_", " "), no_gain)
                stopped_early = True
                break
            if interrupted and epoch < epochs:
                log.warning("train.stop_after=%s: stopping as if interrupted", stop_after)
                return float(best[select])

        done = len(hist["test_acc"])
        final = {k: hist[k][-1] for k in keys if k != "epoch_seconds"}
        final["epoch"] = done
        secs = hist["epoch_seconds"]
        metrics = {
            "schema": "nbv-train-metrics/1", "model": name, "preset": cfg.preset,
            "n_params": n_params, "split": split_info, "seed": seed, "epochs_run": done,
            "epochs_planned": epochs, "stopped_early": stopped_early,
            "seconds_per_epoch": float(np.median(secs)) if secs else None,
            "device": str(device), "threads": torch.get_num_threads(), "precision": precision,
            "kernels": fast is not None, "ema": tcfg.get("ema"),
            "history": {"epoch": list(range(1, done + 1)), **hist}, "final": final,
            "selected_on": "validation objects" if select.startswith("val") else "test set",
            "selected_by": select,
            "best": best, "best_on_test": best_test,
            **({"dagger": dagger_info, "n_train_final": int(len(tr_idx))} if rounds else {}),
            "mlflow_run_id": run_id, "checkpoints": {"best": str(best_p), "last": str(last_p)},
        }
        conf_np = (best_conf if best_conf is not None else conf).numpy()
        save_confusion(out, conf_np, f"{name} ({cfg.preset} preset): {split_info['kind']}-split "
                       f"test set, epoch "
                       f"{best['epoch']} (acc {best['test_acc']:.3f})")
        if run is not None:
            run.metrics({"best_test_acc": best["test_acc"], "best_epoch": best["epoch"],
                         **({"best_val_acc": best["val_acc"], "best_val_gain": best["val_gain"]}
                            if select.startswith("val") else {}),
                         **({"best_val_coverage": best["val_coverage"]}
                            if episodes is not None else {}),
                         "final_test_acc": final["test_acc"],
                         "seconds_per_epoch": metrics["seconds_per_epoch"]})
            model_uri = None
            if tcfg.get("log_model", True):
                bestm = build_model(cfg)
                bestm.load_state_dict(load_checkpoint(best_p)["model"])
                model_uri = _log_model(run, bestm, cfg.preset, name,
                                       register=_multirun_output_dir() is None,
                                       split=split_info["kind"])
            metrics["mlflow_model_uri"] = model_uri
            write_json(out / "metrics.json", metrics)
            for f in ("metrics.json", "confusion.csv", "confusion.png"):
                run.artifact(out / f)
            run.file_ref("checkpoint_best", best_p)
            run.file_ref("checkpoint_last", last_p)
        else:
            write_json(out / "metrics.json", metrics)
    owned = os.environ.get("NBV_SWEEP_PARENT_OWNED")
    if owned:
        tracking.end_parent(owned, ok=True)
    return float(best[select])
