"""Train NBV-Net / VoxNet / FC on the oracle shards (Hydra app).

    python -m nbv.train experiment=quick model=voxnet
    python -m nbv.train -m model=nbvnet,voxnet,fc train.lr=1e-3,1e-4     # one MLflow parent run
    python -m nbv.train -m hparams_search=optuna model=nbvnet             # Optuna, maximises test acc

Inputs/outputs: ``io.index`` (default ``${paths.out}/dataset/index.json``) and ``io.out``
(default ``${paths.out}/train/<model>``), which receives ``best.pt``, ``last.pt``, ``metrics.json``,
``confusion.csv``/``confusion.png``. Every epoch logs train/test loss, top-1 and top-3 accuracy as
MLflow step metrics; the best-on-test model is logged with ``mlflow.pytorch.log_model`` (signature
and input example) and registered as ``nbv-<preset>-<model>``. Rerunning with ``last.pt`` present
resumes the same MLflow run from the next epoch and gives the curves an uninterrupted run gives:
the shuffling and dropout of epoch e depend only on (seed, e).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf

from . import NUM_CLASSES, tracking
from .dataset import NBVDataset
from .io import NBVError, atomic_path, write_json, write_text
from .models import MODELS, count_parameters
from .splits import make_split

log = logging.getLogger("nbv.train")
CKPT_FORMAT = "nbv-train-ckpt/1"


# ------------------------------------------------------------------------------ setup helpers

def retain_freed_memory() -> bool:
    """Make glibc keep freed large blocks for reuse instead of unmapping them.

    By default a block above the mmap threshold (32 MB at most) is ``mmap``-ed on allocation and
    returned to the OS when freed, so every training step page-faults its big activations and
    gradients in again (FC's 196 MB weight gradient, VoxNet's 70 MB activations): a third of an
    FC step, a third of a VoxNet step here. Raising the mmap and trim thresholds makes freed
    memory reusable at once; the process keeps its peak footprint. Returns whether it applied
    (False off glibc)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(mallopt(M_TRIM_THRESHOLD, 2 ** 31 - 1))


def select_device(name: str = "auto", threads: int | None = None) -> torch.device:
    """CUDA when present (``auto``), else CPU with ``threads`` (default: the usable cores, <= 16)."""
    if name == "auto":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        dev = torch.device(name)
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise NBVError(f"train.device={name}: CUDA is not available here")
    if dev.type == "cpu":
        n = threads or min(16, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                           else (os.cpu_count() or 1))
        torch.set_num_threads(int(n))
    return dev


def model_name(cfg: DictConfig) -> str:
    m = cfg.get("model")
    if m is None or "_target_" not in m:
        raise NBVError("no model configured: pass model=nbvnet|nbvnet_stride2|voxnet|fc")
    name = m.get("name")
    if name not in MODELS:
        raise NBVError(f"model.name={name!r} is unknown: choose one of {', '.join(MODELS)}")
    return str(name)


def build_model(cfg: DictConfig) -> torch.nn.Module:
    """Instantiate ``cfg.model`` (its ``_target_``) without the bookkeeping key ``name``."""
    model_name(cfg)
    mcfg = OmegaConf.to_container(cfg.model, resolve=True)
    mcfg.pop("name", None)
    try:
        return hydra.utils.instantiate(mcfg, _convert_="all")
    except Exception as e:  # InstantiationException wraps a TypeError for a bad key
        cause = e.__cause__ or e
        if isinstance(cause, NBVError):
            raise cause from None
        raise NBVError(f"model {cfg.model.get('name')}: cannot be built from its config ({cause})") from e


def _multirun_output_dir() -> Path | None:
    """The job's own folder under Hydra multirun (``multirun/DATE/TIME/N``), else None."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hc = HydraConfig.get()
        if hc.mode == RunMode.MULTIRUN:
            return Path(hc.runtime.output_dir)
    except Exception:
        pass
    return None


def io_paths(cfg: DictConfig) -> tuple[Path, Path]:
    """Dataset index and output folder: ``io.index`` / ``io.out`` when given; else the preset's
    dataset and ``<paths.out>/train/<model>``, or, under multirun, each job's own folder (so that
    the jobs of a sweep neither overwrite nor resume each other)."""
    io = cfg.get("io") or {}
    index = Path(io.get("index") or Path(cfg.paths.out) / "dataset" / "index.json")
    out = io.get("out") or _multirun_output_dir() or Path(cfg.paths.out) / "train" / model_name(cfg)
    return index, Path(out)


@contextlib.contextmanager
def precision_ctx(precision: str, device: torch.device):
    """``fp32`` (nothing), ``bf16`` (autocast), ``bf16_onednn`` (oneDNN bf16 fp32-precision for
    convolutions and matmuls: the weights stay fp32, no re-cast per step)."""
    if precision == "fp32":
        yield
    elif precision == "bf16":
        with torch.autocast(device.type, dtype=torch.bfloat16):
            yield
    elif precision == "bf16_onednn":
        mk = torch.backends.mkldnn
        old = (mk.matmul.fp32_precision, mk.conv.fp32_precision)
        mk.matmul.fp32_precision = mk.conv.fp32_precision = "bf16"
        try:
            yield
        finally:
            mk.matmul.fp32_precision, mk.conv.fp32_precision = old
    else:
        raise NBVError(f"train.precision={precision!r}: expected fp32, bf16 or bf16_onednn")


def make_optimizer(model: torch.nn.Module, tcfg, device: torch.device) -> torch.optim.Optimizer:
    if tcfg.optimizer != "adam":
        raise NBVError(f"train.optimizer={tcfg.optimizer!r}: only 'adam' (the paper's) is provided")
    fused = tcfg.get("fused_adam", True)
    kw = dict(lr=float(tcfg.lr), weight_decay=float(tcfg.get("weight_decay", 0.0)),
              fused=bool(fused) or None)
    shadow = []
    if str(tcfg.get("precision", "fp32")) == "bf16" and device.type == "cpu" \
            and hasattr(model, "bf16_shadow_weights"):
        shadow = model.bf16_shadow_weights()
    if shadow:          # bf16 autocast without casting these weights every step (nbv.optim)
        from .optim import ShadowAdam

        return ShadowAdam(model.parameters(), shadow=shadow, **kw)
    return torch.optim.Adam(model.parameters(), **kw)


def topk_correct(logits: torch.Tensor, labels: torch.Tensor) -> tuple[int, int]:
    top3 = logits.topk(min(3, logits.shape[1]), dim=1).indices
    hit = top3 == labels.unsqueeze(1)
    return int(hit[:, 0].sum()), int(hit.any(1).sum())


# ------------------------------------------------------------------------------ the loops

def train_epoch(model, opt, data: NBVDataset, idx: torch.Tensor, batch_size: int, seed: int,
                epoch: int, device, memory_format, precision: str, progress: bool, desc: str):
    """One epoch; shuffling and dropout depend only on (seed, epoch)."""
    model.train()
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + epoch)
    torch.manual_seed(int(seed) * 1_000_033 + epoch)
    if device.type == "cuda":
        torch.cuda.manual_seed_all(int(seed) * 1_000_033 + epoch)
    order = idx[torch.randperm(len(idx), generator=g)]
    n_batches = math.ceil(len(order) / batch_size)
    tot_loss, c1, c3 = torch.zeros((), dtype=torch.float64), 0, 0
    bar = _bar(n_batches, desc, progress)
    for b in range(n_batches):
        x, y = data.batch(order[b * batch_size:(b + 1) * batch_size], device, memory_format)
        opt.zero_grad(set_to_none=True)
        with precision_ctx(precision, device):
            logits = model(x)
        loss = F.cross_entropy(logits.float(), y)
        loss.backward()
        opt.step()
        with torch.no_grad():
            tot_loss += loss.detach().double().cpu() * len(y)
            a1, a3 = topk_correct(logits.detach(), y)
            c1, c3 = c1 + a1, c3 + a3
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
    if bar is not None:
        bar.close()
    n = len(order)
    return {"train_loss": float(tot_loss) / n, "train_acc": c1 / n, "train_top3": c3 / n}


@torch.no_grad()
def evaluate(model, data: NBVDataset, idx: torch.Tensor, batch_size: int, device, memory_format,
             precision: str):
    """Test loss, top-1, top-3 and the confusion matrix (rows: true class, columns: predicted)."""
    model.eval()
    tot_loss, c1, c3 = 0.0, 0, 0
    conf = torch.zeros(NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)
    for b in range(0, len(idx), batch_size):
        x, y = data.batch(idx[b:b + batch_size], device, memory_format)
        with precision_ctx(precision, device):
            logits = model(x).float()
        tot_loss += float(F.cross_entropy(logits, y, reduction="sum"))
        a1, a3 = topk_correct(logits, y)
        c1, c3 = c1 + a1, c3 + a3
        pred = logits.argmax(1).cpu()
        conf += torch.bincount(y.cpu() * NUM_CLASSES + pred, minlength=NUM_CLASSES ** 2).view(
            NUM_CLASSES, NUM_CLASSES)
    n = len(idx)
    return {"test_loss": tot_loss / n, "test_acc": c1 / n, "test_top3": c3 / n}, conf


def _bar(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True, mininterval=1.0)


# ------------------------------------------------------------------------------ checkpoints

def save_checkpoint(path: Path, **state) -> None:
    with atomic_path(path) as tmp:
        torch.save({"format": CKPT_FORMAT, **state}, tmp)


def publish(src: Path, dst: Path) -> None:
    """Make ``dst`` a hard link to ``src`` (a copy where links are not possible), atomically."""
    tmp = dst.with_name(f".{dst.name}.link-{os.getpid()}")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        import shutil

        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise NBVError(f"checkpoint {path}: cannot be loaded ({type(e).__name__}: {e}); delete it "
                       "to start over") from e
    if not isinstance(ck, dict) or ck.get("format") != CKPT_FORMAT:
        raise NBVError(f"checkpoint {path}: not a {CKPT_FORMAT} checkpoint")
    return ck


def _fingerprint(cfg: DictConfig) -> str:
    """What must match to resume: the model and training settings except the epoch budget."""
    t = OmegaConf.to_container(cfg.train, resolve=True)
    for k in ("epochs", "progress", "stop_after", "checkpoint_every", "log_model", "resume",
              "early_stopping", "threads", "device"):
        t.pop(k, None)
    return json.dumps({"model": OmegaConf.to_container(cfg.model, resolve=True), "train": t,
                       "seed": cfg.seed}, sort_keys=True, default=str)


# ------------------------------------------------------------------------------ MLflow

@contextlib.contextmanager
def open_run(cfg: DictConfig, name: str, run_id: str | None, params: dict):
    """A new job run (``tracking.job_run``) or, on resume, the same run reopened."""
    enabled = bool(cfg.get("tracking", True))
    if run_id is None or not enabled or os.environ.get("NBV_TRACKING", "on").lower() in (
            "off", "0", "false"):
        with tracking.job_run("train", cfg.preset, cfg=params, wildcards={"model": name},
                              enabled=enabled) as run:
            yield run
        return
    tracking.check_tracking()
    mlflow = tracking._mlflow()
    try:
        active = tracking.retry(lambda: mlflow.start_run(run_id=run_id))
    except Exception as e:
        raise NBVError(f"resume: MLflow run {run_id} of the checkpoint cannot be reopened in "
                       f"{tracking.redact_uri(tracking.tracking_uri())} ({e}); delete last.pt to "
                       "start over") from e
    run = tracking.Run(mlflow, active)
    run.tags({"nbv.resumed": "true"})
    ok = False
    try:
        yield run
        ok = True
    finally:
        tracking.retry(lambda: mlflow.end_run("FINISHED" if ok else "FAILED"))


def _ensure_parent_for_multirun(cfg: DictConfig) -> None:
    """Under Hydra multirun (basic launcher / Optuna, jobs in this process) group every job under
    one parent run, created by the first job unless the workflow already exported one."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hc = HydraConfig.get()
        if hc.mode != RunMode.MULTIRUN:
            return
    except Exception:
        return
    if not cfg.get("tracking", True) or os.environ.get("NBV_TRACKING", "on").lower() in (
            "off", "0", "false"):
        return
    if os.environ.get("NBV_PARENT_RUN_ID"):
        return
    run_id, inv = tracking.start_parent(cfg.preset, f"train-sweep {hc.sweep.dir}")
    os.environ["NBV_PARENT_RUN_ID"], os.environ["NBV_INVOCATION"] = run_id, inv
    os.environ["NBV_SWEEP_PARENT_OWNED"] = run_id


def _log_model(run, model: torch.nn.Module, preset: str, name: str, register: bool) -> str | None:
    import mlflow.pytorch
    from mlflow.models import infer_signature

    model = model.to("cpu").eval()
    example = np.full((1, 1, 32, 32, 32), 0.5, dtype=np.float32)
    with torch.no_grad():
        out = model(torch.from_numpy(example)).numpy()
    sig = infer_signature(example, out)
    reg = f"nbv-{preset}-{name}" if register else None
    info = tracking.retry(lambda: mlflow.pytorch.log_model(
        model, name="model", signature=sig, input_example=example, registered_model_name=reg,
        serialization_format="pickle",
        pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"]))
    return info.model_uri


# ------------------------------------------------------------------------------ figures

def save_confusion(out: Path, conf: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = ["true\\pred," + ",".join(str(c) for c in range(conf.shape[1]))]
    lines += [f"{i}," + ",".join(str(int(v)) for v in row) for i, row in enumerate(conf)]
    write_text(out / "confusion.csv", "\n".join(lines) + "\n")
    rown = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    im = ax.imshow(rown, cmap="Blues", vmin=0, vmax=1)
    for i in range(conf.shape[0]):
        for j in range(conf.shape[1]):
            if conf[i, j]:
                ax.text(j, i, int(conf[i, j]), ha="center", va="center", fontsize=6,
                        color="white" if rown[i, j] > 0.5 else "black")
    ax.set(xlabel="predicted class", ylabel="true class (oracle NBV)", title=title,
           xticks=range(conf.shape[1]), yticks=range(conf.shape[0]))
    fig.colorbar(im, ax=ax, label="fraction of the true class")
    fig.tight_layout()
    with atomic_path(out / "confusion.png") as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


# ------------------------------------------------------------------------------ main

HIST_KEYS = ["train_loss", "train_acc", "train_top3", "test_loss", "test_acc", "test_top3",
             "epoch_seconds"]


_INT_KEYS = {"batch_size": 1, "epochs": 1, "split_seed": None, "checkpoint_every": 1,
             "eval_batch_size": 1}
_OPT_INT_KEYS = {"early_stopping": 1, "threads": 1, "stop_after": 1}
_CHOICES = {"precision": ("fp32", "bf16", "bf16_onednn"), "split": ("example", "object"),
            "optimizer": ("adam",)}


def check_train_config(tcfg: DictConfig) -> None:
    """Refuse a bad ``train.*`` option by name before any file is read or written."""
    def bad(key, val, want):
        raise NBVError(f"train.{key}={val!r}: expected {want}")

    for key, lo in _INT_KEYS.items():
        v = tcfg.get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            bad(key, v, "an integer")
        if lo is not None and v < lo:
            bad(key, v, f"an integer >= {lo}")
    for key, lo in _OPT_INT_KEYS.items():
        v = tcfg.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < lo):
            bad(key, v, f"null or an integer >= {lo}")
    for key in ("lr", "weight_decay", "test_fraction"):
        v = tcfg.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v or v < 0:
            bad(key, v, "a non-negative number")
    if not 0.0 < float(tcfg.test_fraction) < 1.0:
        bad("test_fraction", tcfg.test_fraction, "a fraction strictly between 0 and 1")
    for key, choices in _CHOICES.items():
        v = tcfg.get(key)
        if key in tcfg and str(v) not in choices:
            bad(key, v, " | ".join(choices))


def run_training(cfg: DictConfig) -> float:
    """Train per ``cfg``; return the best test accuracy (what the Optuna sweeper maximises)."""
    tcfg = cfg.train
    check_train_config(tcfg)
    name = model_name(cfg)
    retain_freed_memory()
    index, out = io_paths(cfg)
    # --- everything that can be wrong is checked before training starts
    data = NBVDataset(index if str(index).endswith(".json") else [index], resolution=32)
    bad = (data.labels < 0) | (data.labels >= NUM_CLASSES)
    if bool(bad.any()):
        raise NBVError(f"dataset {index}: labels outside 0..{NUM_CLASSES - 1}")
    tr_idx, te_idx, split_info = make_split(str(tcfg.split), data.objects,
                                            float(tcfg.test_fraction), int(tcfg.split_seed),
                                            tcfg.get("test_objects"))
    device = select_device(str(tcfg.device), tcfg.get("threads"))
    torch.manual_seed(int(cfg.seed))
    model = build_model(cfg).to(device)
    precision = str(tcfg.precision)
    with precision_ctx(precision, device):
        pass
    mem = torch.channels_last_3d if getattr(model, "fast", False) and not name == "fc" \
        else torch.contiguous_format
    opt = make_optimizer(model, tcfg, device)
    n_params = count_parameters(model)
    bs, epochs = int(tcfg.batch_size), int(tcfg.epochs)
    if bs < 1 or epochs < 1:
        raise NBVError(f"train.batch_size={bs}, train.epochs={epochs}: both must be >= 1")

    # --- resume
    out.mkdir(parents=True, exist_ok=True)
    # best.pt is a hard link to .best-state.pt: a workflow that deletes its declared outputs
    # before rerunning a job (Snakemake does) leaves the resume state intact.
    last_p, best_p, best_state = out / "last.pt", out / "best.pt", out / ".best-state.pt"
    hist = {k: [] for k in HIST_KEYS}
    start, best, run_id, best_conf = 1, {"test_acc": -1.0, "epoch": 0}, None, None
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
        torch.set_rng_state(ck["rng"]["torch"])
        hist = {k: list(ck["history"].get(k, [])) for k in HIST_KEYS}
        start, best, run_id = int(ck["epoch"]) + 1, dict(ck["best"]), ck.get("mlflow_run_id")
        best_conf = ck.get("best_confusion")
        log.info("resuming %s from epoch %d (%s)", name, start, last_p)
    elif last_p.exists():
        last_p.unlink()

    params = {"model": OmegaConf.to_container(cfg.model, resolve=True),
              "train": OmegaConf.to_container(tcfg, resolve=True), "seed": cfg.seed,
              "preset": cfg.preset, "index": str(index), "out": str(out),
              "n_params": n_params, "device": str(device), "threads": torch.get_num_threads(),
              "split_info": split_info}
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
        for epoch in range(start, epochs + 1):
            t0 = time.perf_counter()
            m = train_epoch(model, opt, data, tr_idx, bs, int(cfg.seed), epoch, device, mem,
                            precision, bool(tcfg.progress), f"{name} epoch {epoch}/{epochs}")
            secs = time.perf_counter() - t0
            te, conf = evaluate(model, data, te_idx, int(tcfg.eval_batch_size), device, mem,
                                precision)
            m.update(te)
            m["epoch_seconds"] = secs
            for k in HIST_KEYS:
                hist[k].append(m[k])
            log.info("%s epoch %d: train loss %.4f acc %.3f | test loss %.4f acc %.3f top3 %.3f "
                     "| %.1f s", name, epoch, m["train_loss"], m["train_acc"], m["test_loss"],
                     m["test_acc"], m["test_top3"], secs)
            if run is not None:
                run.metrics(m, step=epoch)
            if m["test_acc"] > best["test_acc"]:
                best = {"epoch": epoch, **{k: m[k] for k in HIST_KEYS if k != "epoch_seconds"}}
                best_conf = conf
                save_checkpoint(best_state, model=model.state_dict(), epoch=epoch, best=best,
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
                                rng={"torch": torch.get_rng_state()}, mlflow_run_id=run_id,
                                model_name=name, fingerprint=fp,
                                config=json.dumps(params, default=str))
            if stop:
                log.info("early stopping at epoch %d: no test-accuracy gain for %d epochs",
                         epoch, no_gain)
                stopped_early = True
                break
            if interrupted and epoch < epochs:
                log.warning("train.stop_after=%s: stopping as if interrupted", stop_after)
                return float(best["test_acc"])

        done = len(hist["test_acc"])
        final = {k: hist[k][-1] for k in HIST_KEYS if k != "epoch_seconds"}
        final["epoch"] = done
        secs = hist["epoch_seconds"]
        metrics = {
            "schema": "nbv-train-metrics/1", "model": name, "preset": cfg.preset,
            "n_params": n_params, "split": split_info, "epochs_run": done,
            "epochs_planned": epochs, "stopped_early": stopped_early,
            "seconds_per_epoch": float(np.median(secs)) if secs else None,
            "device": str(device), "threads": torch.get_num_threads(), "precision": precision,
            "history": {"epoch": list(range(1, done + 1)), **hist}, "final": final, "best": best,
            "mlflow_run_id": run_id, "checkpoints": {"best": str(best_p), "last": str(last_p)},
        }
        conf_np = (best_conf if best_conf is not None else conf).numpy()
        save_confusion(out, conf_np, f"{name}: test set, epoch {best['epoch']} "
                       f"(acc {best['test_acc']:.3f})")
        if run is not None:
            run.metrics({"best_test_acc": best["test_acc"], "best_epoch": best["epoch"],
                         "final_test_acc": final["test_acc"],
                         "seconds_per_epoch": metrics["seconds_per_epoch"]})
            model_uri = None
            if tcfg.get("log_model", True):
                bestm = build_model(cfg)
                bestm.load_state_dict(load_checkpoint(best_p)["model"])
                model_uri = _log_model(run, bestm, cfg.preset, name,
                                       register=_multirun_output_dir() is None)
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
    return float(best["test_acc"])


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    try:
        return run_training(cfg)
    except NBVError as e:
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
