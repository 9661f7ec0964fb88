"""Stage ``train_model``: train NBV-Net / VoxNet / FC on the oracle shards.

    python -m nbv.stages.train experiment=quick model=voxnet
    python -m nbv.stages.train -m model=nbvnet,voxnet,fc train.lr=1e-3,1e-4     # one MLflow parent run
    python -m nbv.stages.train -m hparams_search=optuna model=nbvnet             # Optuna, maximises test acc

Inputs/outputs: ``io.index`` (default ``${paths.out}/dataset/index.json``) and ``io.out``
(default ``${paths.out}/train/<split>/<model>``), which receives ``best.pt``, ``last.pt``, ``metrics.json``,
``confusion.csv``/``confusion.png``. Every epoch logs train/test loss, top-1 and top-3 accuracy as
MLflow step metrics; the best-on-test model is logged with ``mlflow.pytorch.log_model`` (signature
and input example) and registered as ``nbv-<preset>-<model>``. Rerunning with ``last.pt`` present
resumes the same MLflow run from the next epoch and gives the curves an uninterrupted run gives:
the shuffling and dropout of epoch e depend only on (seed, e).

The stage is the training's side of the config: it checks the options, builds the job
(:func:`training_job`: the typed specs of :mod:`nbv.learn.job`, the folders, the MLflow handle
:class:`RunTracking`) and runs :class:`nbv.learn.fit.Training`, which never sees the config.
"""

from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from .. import mlflow_store, tracking
from ..app import hydra_app, model_names, use_kernels, watch_driver
from ..checks import check_model_config, check_train_config
from ..io import NBVError
from ..learn.closed_loop import SelectionSpec
from ..learn.dagger import DaggerSpec
from ..learn.fit import Training
from ..learn.job import ModelSpec, TrainJob, TrainSpec, train_keys
from ..learn.runs import train_run_name
from ..specs import build, frozen, plain

__all__ = ["main", "run_training", "training_job", "train_spec", "model_spec", "io_paths",
           "RunTracking"]


# ------------------------------------------------------------------------------ the specs

def model_name(cfg: DictConfig) -> str:
    """``model.name``, checked: a network this project defines (``conf/model/``)."""
    m = cfg.get("model")
    if m is None or "_target_" not in m:
        raise NBVError(f"no model configured: pass model={'|'.join(model_names())}")
    name = m.get("name")
    if name not in model_names():
        raise NBVError(f"model.name={name!r} is unknown: choose one of {', '.join(model_names())}")
    return str(name)


def train_spec(cfg: DictConfig) -> TrainSpec:
    """``train.*`` as a :class:`TrainSpec` (keys it has no field for kept in ``extra``)."""
    node = plain(cfg.train)
    known = set(train_keys())
    return build(TrainSpec, node, extra={k: v for k, v in node.items() if k not in known})


def model_spec(cfg: DictConfig) -> ModelSpec:
    """``model.*`` as a :class:`ModelSpec` (its ``name``, ``_target_`` and keywords)."""
    m = plain(cfg.model)
    return ModelSpec(name=m.get("name"), target=m["_target_"],
                     kwargs=frozen({k: v for k, v in m.items() if k not in ("_target_", "name")}))


def training_job(cfg: DictConfig) -> TrainJob:
    """The training ``cfg`` asks for, its options checked first (no file read or written)."""
    check_train_config(cfg.train)
    check_model_config(cfg.model)
    use_kernels(cfg)
    model_name(cfg)
    index, out = io_paths(cfg)
    held = tuple(str(o) for o in (cfg.get("objects", {}).get("test") or []))
    t = train_spec(cfg)
    tracker = RunTracking(bool(cfg.get("tracking", True)), str(cfg.preset), str(t.split), t.seed,
                          register=_multirun_output_dir() is None)
    train = plain(cfg.train)
    dagger = DaggerSpec.from_config(train, plain(cfg.oracle), index)    # checked: with rounds
    selection = (functools.partial(SelectionSpec.from_config, train, plain(cfg), index)
                 if str(t.select_metric or "gain") == "coverage" else None)
    return TrainJob(t, model_spec(cfg), cfg.seed, cfg.preset, index, out, held, tracker, dagger,
                    selection)


def run_training(cfg: DictConfig) -> float:
    """Train per ``cfg``; return the selection score of the chosen checkpoint (validation objects
    when ``train.val_fraction``/``val_objects`` hold some out, else test top-1): what the Optuna
    sweeper maximises."""
    training = Training(training_job(cfg))
    score = training.run()
    if not training.interrupted:
        owned = os.environ.get("NBV_SWEEP_PARENT_OWNED")
        if owned:
            tracking.end_parent(owned, ok=True)
    return score


# ------------------------------------------------------------------------------ folders and runs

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
    """The job's own folder under Hydra multirun (``results/<preset>/multirun/DATE/TIME/N``), else None."""
    hc = _multirun_job()
    return Path(hc.runtime.output_dir) if hc is not None else None


def _trial_number() -> int | None:
    """The job number of a Hydra multirun (sweep trial), else None."""
    hc = _multirun_job()
    return int(hc.job.num) if hc is not None else None


def io_paths(cfg: DictConfig) -> tuple[Path, Path]:
    """Dataset index and output folder: ``io.index`` / ``io.out`` when given; else the preset's
    dataset and ``<paths.out>/train/<split>/<model>``, or, under multirun, each job's own folder (so that
    the jobs of a sweep neither overwrite nor resume each other)."""
    io = cfg.get("io") or {}
    index = Path(io.get("index") or Path(cfg.paths.out) / "dataset" / "index.json")
    out = io.get("out") or _multirun_output_dir() or \
        Path(cfg.paths.out) / "train" / str(cfg.train.split) / model_name(cfg)
    return index, Path(out)


def _tracking_off(enabled: bool) -> bool:
    return not enabled or os.environ.get("NBV_TRACKING", "on").lower() in ("off", "0", "false")


@dataclass(frozen=True)
class RunTracking:
    """The MLflow handle of a training (:class:`nbv.learn.runs.Tracker`): ``enabled`` (the config
    key ``tracking``), the results folder's ``preset``, ``train.split`` and ``train.seed`` (the
    run's name and wildcards), ``register`` (the logged model is registered: not for the jobs of
    a sweep)."""

    enabled: bool
    preset: str
    split: str
    seed: Any = None
    register: bool = True

    def open(self, name: str, run_id: str | None, params: dict):
        """Under a sweep, its parent run first (:func:`_ensure_parent_for_multirun`); then the
        job's run (:func:`open_run`)."""
        _ensure_parent_for_multirun(self.enabled, self.preset)
        return open_run(self, name, run_id, params)


@contextlib.contextmanager
def open_run(rt: RunTracking, name: str, run_id: str | None, params: dict):
    """A new job run (``tracking.job_run``) or, on resume, the same run reopened."""
    if run_id is None or _tracking_off(rt.enabled):
        trial = _trial_number()
        seed = rt.seed
        wc = {"model": name, "split": rt.split,
              **({"seed": str(seed)} if seed is not None else {}),
              **({"trial": str(trial)} if trial is not None else {})}
        with tracking.job_run("train", rt.preset, cfg=params, wildcards=wc,
                              run_name=train_run_name(name, rt.split, trial, seed),
                              enabled=rt.enabled, flush="background") as run:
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


def _ensure_parent_for_multirun(enabled: bool, preset: str) -> None:
    """Under Hydra multirun (basic launcher / Optuna, jobs in this process) group every job under
    one parent run, created by the first job unless the workflow already exported one."""
    hc = _multirun_job()
    if hc is None or _tracking_off(enabled) or os.environ.get("NBV_PARENT_RUN_ID"):
        return
    run_id, inv = tracking.start_parent(preset, f"train-sweep {hc.sweep.dir}")
    os.environ["NBV_PARENT_RUN_ID"], os.environ["NBV_INVOCATION"] = run_id, inv
    os.environ["NBV_SWEEP_PARENT_OWNED"] = run_id


# ------------------------------------------------------------------------------ the app

@hydra_app
def main(cfg: DictConfig) -> float:
    watch_driver()
    try:
        return run_training(cfg)
    except NBVError as e:
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
