"""How a training run is tracked: the handle the stage passes in (:class:`Tracker`: the MLflow run,
new or reopened on resume, in the sweep's parent run; :class:`NoTracking` without one), the run's
name, and the logged and registered model. (Opening the run from the config is the stage's:
:mod:`nbv.stages.train`.)"""

from __future__ import annotations

import contextlib
from typing import Any, ContextManager, Protocol

import numpy as np
import torch

from .. import mlflow_store


class Tracker(Protocol):
    """Opens the MLflow run of a training. ``open(name, run_id, params)``: a new run logging
    ``params`` (``run_id`` None) or, on resume, the checkpoint's run reopened; it yields a
    :class:`nbv.tracking.Run`, or None when tracking is off. ``register``: whether the logged
    model is registered (not for the jobs of a sweep)."""

    register: bool

    def open(self, name: str, run_id: str | None, params: dict) -> ContextManager[Any]: ...


class NoTracking:
    """A training tracked nowhere (the run is None)."""

    register = False

    @contextlib.contextmanager
    def open(self, name: str, run_id: str | None, params: dict):
        yield None


def train_run_name(name: str, split: str, trial: int | None = None,
                   seed: int | None = None) -> str:
    """``train/<network>/<split>``, with ``/seed<S>`` for a training of an explicit
    ``train.seed`` (the DAG's ``train.dag_seeds``) and ``/trial-<n>`` for the jobs of a sweep."""
    return (f"train/{name}/{split}" + (f"/seed{seed}" if seed is not None else "")
            + (f"/trial-{trial}" if trial is not None else ""))


def registered_name(preset: str, name: str, split: str) -> str:
    """The registry name of a network trained in results folder ``preset``:
    ``nbv-<preset>-<network>`` for the example split (the paper's), ``...-object`` for the other."""
    return f"nbv-{preset}-{name}" + ("" if split == "example" else f"-{split}")


def _log_model(run, model: torch.nn.Module, preset: str, name: str, register: bool,
               split: str = "example"):
    """Log ``model`` in the active run as ``<network>-<preset>-<split>`` (and register it as
    :func:`registered_name` with ``register``); MLflow's ``ModelInfo`` (``model_uri``,
    ``registered_model_version``)."""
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
    return info
