"""Training checkpoints (``nbv-train-ckpt/1``, loaded with ``weights_only=True``), the hard-linked
``best.pt``, and the fingerprint that decides whether a checkpoint may be resumed."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from ..io import NBVError, atomic_path, sha256_file
from .job import ModelSpec, TrainSpec

CKPT_FORMAT = "nbv-train-ckpt/1"


def save_checkpoint(path: Path, **state) -> None:
    # into an open file, not a path: given a path, torch names the archive's inner folder after
    # the file (here the temporary name, which holds the pid), and the same state would not give
    # the same bytes
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save({"format": CKPT_FORMAT, **state}, f)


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


def fingerprint(train: TrainSpec, model: ModelSpec, seed: Any) -> str:
    """What must match to resume: the model and training settings except the epoch budget and
    the ``dag_*`` lists (which trainings the DAG runs, not what one of them trains), and the
    top-level ``seed`` (JSON of the config's mappings, as they read: :meth:`TrainSpec.as_config`).

    Under ``lr_schedule: cosine`` every epoch's rate depends on the budget, so there the budget is
    part of it too: another ``train.epochs`` trains from scratch (resuming would splice two
    schedules and give curves that no uninterrupted run gives). The options of
    ``select_metric: coverage`` count only under it."""
    t = train.as_config()
    drop = ["progress", "stop_after", "checkpoint_every", "log_model", "resume",
            "early_stopping", "threads", "device", "dag_models", "dag_splits", "dag_seeds"]
    if str(t.get("lr_schedule", "constant")) != "cosine":
        drop.append("epochs")
    if str(t.get("select_metric", "gain")) != "coverage":
        drop += ["select_views", "val_meshes", "select_objects"]   # they choose nothing then
    elif not t.get("select_objects"):
        drop.append("select_objects")
    if t.get("seed") is None:
        drop.append("seed")         # the top-level seed below is the training's then
    if t.get("example_weight") == "uniform":
        drop.append("example_weight")   # the default: fingerprints of earlier trainings unchanged
    if not t.get("dagger_at"):      # no DAgger round: its options do nothing
        drop += ["dagger_at", "dagger_budget", "dagger_starts", "dagger_data"]
    else:
        drop.append("dagger_data")  # where the render caches are, not what is trained
    for k in drop:
        t.pop(k, None)
    if t.get("init_from") is None:
        t.pop("init_from", None)    # fingerprints of trainings from the model's own init unchanged
    else:                           # the starting weights themselves, wherever the file lies
        t["init_from"] = sha256_file(Path(t["init_from"]))
    return json.dumps({"model": model.as_config(), "train": t, "seed": seed}, sort_keys=True,
                      default=str)


def initial_weights(model: torch.nn.Module, path: str) -> None:
    """Load ``train.init_from`` (a training checkpoint of the same network) into ``model``; an
    error naming the file and the option when it is missing or another network's weights."""
    p = Path(path)
    if not p.is_file():
        raise NBVError(f"train.init_from={path}: no such file (a best.pt, last.pt or "
                       "nbv/data/nbvnet.pt of the network trained)")
    try:
        model.load_state_dict(load_checkpoint(p)["model"])
    except (RuntimeError, KeyError) as e:
        raise NBVError(f"train.init_from={path}: not the weights of this network "
                       f"({type(e).__name__}: {str(e).splitlines()[0]})") from None
