"""Where a training run writes and how it is tracked: output folders (per job under Hydra
multirun), the MLflow run (new, or reopened on resume), the sweep's parent run, the logged model."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from .. import mlflow_store, tracking
from ..io import NBVError
from .loop import model_name


def _multirun_job():
    """Hydra's config of this job when it runs under multirun (a sweep), else None."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hc = HydraConfig.get()
        return hc if hc.mode == RunMode.MULTIRUN else None
    except Exception:
        return None


def _multirun_output_dir() -> Path | None:
    """The job's own folder under Hydra multirun (``multirun/DATE/TIME/N``), else None."""
    hc = _multirun_job()
    return Path(hc.runtime.output_dir) if hc is not None else None


def io_paths(cfg: DictConfig) -> tuple[Path, Path]:
    """Dataset index and output folder: ``io.index`` / ``io.out`` when given; else the preset's
    dataset and ``<paths.out>/train/<split>/<model>``, or, under multirun, each job's own folder (so that
    the jobs of a sweep neither overwrite nor resume each other)."""
    io = cfg.get("io") or {}
    index = Path(io.get("index") or Path(cfg.paths.out) / "dataset" / "index.json")
    out = io.get("out") or _multirun_output_dir() or \
        Path(cfg.paths.out) / "train" / str(cfg.train.split) / model_name(cfg)
    return index, Path(out)


def _trial_number() -> int | None:
    """The job number of a Hydra multirun (sweep trial), else None."""
    hc = _multirun_job()
    return int(hc.job.num) if hc is not None else None


def train_run_name(name: str, split: str, trial: int | None = None,
                   seed: int | None = None) -> str:
    """``train/<network>/<split>``, with ``/seed<S>`` for a training of an explicit
    ``train.seed`` (the DAG's ``train.dag_seeds``) and ``/trial-<n>`` for the jobs of a sweep."""
    return (f"train/{name}/{split}" + (f"/seed{seed}" if seed is not None else "")
            + (f"/trial-{trial}" if trial is not None else ""))


@contextlib.contextmanager
def open_run(cfg: DictConfig, name: str, run_id: str | None, params: dict):
    """A new job run (``tracking.job_run``) or, on resume, the same run reopened."""
    enabled = bool(cfg.get("tracking", True))
    if run_id is None or not enabled or os.environ.get("NBV_TRACKING", "on").lower() in (
            "off", "0", "false"):
        split = str(cfg.train.split)
        trial = _trial_number()
        seed = cfg.train.get("seed")
        wc = {"model": name, "split": split, **({"seed": str(seed)} if seed is not None else {}),
              **({"trial": str(trial)} if trial is not None else {})}
        with tracking.job_run("train", cfg.preset, cfg=params, wildcards=wc,
                              run_name=train_run_name(name, split, trial, seed),
                              enabled=enabled, flush="background") as run:
            yield run
        return
    mlflow_store.check_tracking()
    mlflow = mlflow_store.open_store()
    try:
        active = mlflow_store.retry(lambda: mlflow.start_run(run_id=run_id))
    except Exception as e:
        raise NBVError(f"resume: MLflow run {run_id} of the checkpoint cannot be reopened in "
                       f"{mlflow_store.redact_uri(mlflow_store.tracking_uri())} ({e}); delete "
                       "last.pt to start over") from e
    run = tracking.Run(mlflow, active)
    run.tags({"nbv.resumed": "true", **tracking.scheduler_tags()})   # this process now
    ok = False
    try:
        yield run
        ok = True
    finally:
        mlflow_store.retry(lambda: mlflow.end_run("FINISHED" if ok else "FAILED"))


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


def registered_name(preset: str, name: str, split: str) -> str:
    """The registry name of a network trained in results folder ``preset``:
    ``nbv-<preset>-<network>`` for the example split (the paper's), ``...-object`` for the other."""
    return f"nbv-{preset}-{name}" + ("" if split == "example" else f"-{split}")


def _log_model(run, model: torch.nn.Module, preset: str, name: str, register: bool,
               split: str = "example") -> str | None:
    import mlflow.pytorch
    from mlflow.models import infer_signature

    model = model.to("cpu").eval()
    example = np.full((1, 1, 32, 32, 32), 0.5, dtype=np.float32)
    with torch.no_grad():
        out = model(torch.from_numpy(example)).numpy()
    sig = infer_signature(example, out)
    reg = registered_name(preset, name, split) if register else None
    info = mlflow_store.retry(lambda: mlflow.pytorch.log_model(
        model, name=f"{name}-{preset}-{split}", signature=sig, input_example=example, registered_model_name=reg,
        serialization_format="pickle",
        pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"]))
    return info.model_uri
