"""What one training run is given: its settings (:class:`TrainSpec`, ``train.*`` of the config),
its network (:class:`ModelSpec`, ``model.*``) and the rest (:class:`TrainJob`: seeds, folders,
the tracking handle).

``nbv.stages.train`` builds them once from the config (:mod:`nbv.specs`); the training code
(:mod:`nbv.learn.fit`) never sees the config. Values stay as the config gave them (an ``int`` stays
an ``int``; lists become tuples, mappings read-only ones): the MLflow parameters, the checkpoint's
``config`` and its resume fingerprint read exactly as the config did (:meth:`TrainSpec.as_config`,
:meth:`ModelSpec.as_config`).
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from ..io import NBVError
from ..specs import Frozen, as_dict, thawed
from .dagger import DaggerSpec
from .runs import NoTracking, Tracker


@dataclass(frozen=True)
class TrainSpec:
    """``train.*``: every key of ``conf/train/paper.yaml`` (whose values are the defaults), in
    its order; the comments there say what each does. ``extra``: keys the config adds beyond
    these (a ``+train.<key>`` override), which do nothing but are recorded as given."""

    optimizer: str = "adam"
    lr: float = 1.0e-3
    lr_schedule: str = "constant"
    weight_decay: float = 0.0
    batch_size: int = 200
    epochs: int = 500
    target: str = "hard"
    ema: float | None = None
    soft_temperature: float = 0.25
    soft_candidates: str = "valid"
    example_weight: str = "uniform"
    dag_models: tuple[str, ...] = ("nbvnet", "voxnet", "fc")
    dag_splits: tuple[str, ...] = ("example", "object")
    dag_seeds: tuple[int, ...] | None = None
    split: str = "example"
    test_fraction: float = 0.2
    test_objects: tuple[str, ...] | None = None
    val_fraction: float | None = 0.15
    val_objects: tuple[str, ...] | None = None
    select_metric: str | None = "gain"
    select_views: tuple[int, ...] | int | None = (3, 5)
    val_meshes: str | None = None
    select_objects: tuple[str, ...] | None = None
    split_seed: int = 0
    seed: int | None = None
    dagger_at: tuple[int, ...] | int | None = None
    dagger_budget: int = 5
    dagger_starts: int | None = None
    dagger_data: str | None = None
    init_from: str | None = None
    early_stopping: int | None = 25      # conf/train/paper.yaml (quick: null)
    precision: str = "fp32"
    fused_adam: bool = True
    device: str = "auto"
    threads: int | None = None
    checkpoint_every: int = 1
    progress: bool = True
    eval_batch_size: int = 1000
    log_model: bool = True
    resume: bool = True
    stop_after: int | None = None
    extra: Mapping[str, Any] = field(default_factory=lambda: Frozen({}))

    def as_config(self) -> dict[str, Any]:
        """The settings as the config's ``train`` mapping reads (plain data, its key order)."""
        d = as_dict(self)
        extra = d.pop("extra")
        return {**d, **extra}


def train_keys() -> tuple[str, ...]:
    """The keys of ``train.*`` that :class:`TrainSpec` has a field for."""
    return tuple(f.name for f in dataclasses.fields(TrainSpec) if f.name != "extra")


@dataclass(frozen=True)
class ModelSpec:
    """``model.*``: the network's ``name``, its constructor ``target`` (the config's
    ``_target_``, a dotted path) and the constructor's keywords, in the config's order."""

    name: str
    target: str
    kwargs: Mapping[str, Any] = field(default_factory=lambda: Frozen({}))

    def as_config(self) -> dict[str, Any]:
        """The network as the config's ``model`` mapping reads (``_target_``, ``name``, then the
        keywords, as every ``conf/model/*.yaml`` orders them)."""
        return {"_target_": self.target, "name": self.name, **thawed(self.kwargs)}

    def build(self):
        """The network (``target(**kwargs)``; an :class:`~nbv.io.NBVError` naming the model when
        its options do not fit)."""
        module, _, attr = self.target.rpartition(".")
        try:
            ctor = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError, ValueError) as e:
            raise NBVError(f"model {self.name}: cannot be built from its config (no constructor "
                           f"{self.target!r}: {e})") from e
        try:
            return ctor(**thawed(self.kwargs))
        except NBVError:
            raise
        except Exception as e:      # a TypeError for a bad key
            raise NBVError(f"model {self.name}: cannot be built from its config ({e})") from e


@dataclass(frozen=True)
class TrainJob:
    """One training: ``train`` and ``model``; ``seed``, the top-level seed (the training's when
    ``train.seed`` is null, :func:`nbv.learn.fit.training_seed`); ``preset``, the results folder's
    name; ``index``, the dataset (``index.json`` or one shard) and ``out``, the training folder;
    ``held_out``, the objects the evaluation holds out (``objects.test``: never chosen on);
    ``tracker``, how the run is tracked (:class:`nbv.learn.runs.Tracker`); ``dagger``, its DAgger
    rounds (:class:`nbv.learn.dagger.DaggerSpec`; none by default); ``selection``, for
    ``train.select_metric: coverage``, what builds the validation episodes' spec
    (:meth:`nbv.learn.closed_loop.SelectionSpec.from_config` bound to the config's plain data),
    called, as the options were read before, only when there are objects to plan on."""

    train: TrainSpec
    model: ModelSpec
    seed: int
    preset: str
    index: Path
    out: Path
    held_out: tuple[str, ...] = ()
    tracker: Tracker = field(default_factory=NoTracking)
    dagger: DaggerSpec = field(default_factory=DaggerSpec)
    selection: Callable[[], Any] | None = None
