"""The one registry of the networks this project trains: name -> where its class lives, how the
figures draw it, and what a training job of it asks the cluster for.

Torch-free on purpose (the Snakefile, the report and `nbv plan` read it without importing
PyTorch). Each entry has its config ``conf/model/<name>.yaml`` (same ``name``, same ``_target_``):
:func:`model_names` checks the two agree, and :data:`nbv.models.MODELS`, the figures' colours and
markers and the training rule's runtime and memory all read this table.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from .configs import conf_dir
from .io import NBVError

CONF_MODEL = conf_dir() / "model"
SHIPPED_MODEL = Path(__file__).parent / "data" / "nbvnet.pt"
"""The NBV-Net that `nbv plan` and `nbv reconstruct` use without ``--model`` (its model card:
``nbv/data/MODEL_CARD.md``)."""
SHIPPED_WEIGHTS = SHIPPED_MODEL.with_suffix(".npz")
"""The same weights as arrays: `nbv plan` runs the shipped NBV-Net in NumPy, without torch."""


@dataclass(frozen=True)
class Network:
    """One network. ``target``: dotted path of its constructor (the config's ``_target_``);
    ``color``/``marker``: matplotlib colour and marker in every figure; ``minutes``: runtime of
    one training job per preset (Snakemake ``resources: runtime``; 500 epochs on 2 CPU threads
    for ``paper``); ``mem_mb``: its memory (parameters, Adam moments, gradients, the dataset)."""

    name: str
    label: str
    target: str
    color: str
    marker: str
    minutes: Mapping[str, int] = field(default_factory=dict)
    mem_mb: int = 4000


NETWORKS: dict[str, Network] = {n.name: n for n in (
    Network("fc", "FC", "nbv.models.FCNet", "#7a7a7a", "^", {"paper": 600, "quick": 20},
            mem_mb=6000),
    Network("nbvnet", "NBV-Net", "nbv.models.NBVNet", "#1f5fd9", "o",
            {"paper": 900, "quick": 30}),
    Network("nbvnet_stride2", "NBV-Net (stride 2)", "nbv.models.NBVNet", "#5fa8ff", "D",
            {"paper": 240, "quick": 15}),
    Network("viewnet", "ViewNet", "nbv.models.ViewNet", "#00a5a8", "v",
            {"paper": 1800, "quick": 60}),
    Network("voxnet", "VoxNet", "nbv.models.VoxNet", "#e07b00", "s",
            {"paper": 600, "quick": 20}),
)}


@functools.lru_cache(maxsize=1)
def model_names() -> tuple[str, ...]:
    """The registered networks, sorted, after checking that every ``conf/model/*.yaml`` is one of
    them (its ``name`` its file's stem, its ``_target_`` the registered one) and every one has its
    config. The one list that the workflow's rules, the report and the benchmarks read."""
    import yaml

    seen = set()
    for p in sorted(CONF_MODEL.glob("*.yaml")):
        doc = yaml.safe_load(p.read_text()) or {}
        name = doc.get("name")
        if name != p.stem:
            raise NBVError(f"{p}: name {name!r} must equal the file's stem {p.stem!r}")
        net = NETWORKS.get(name)
        if net is None:
            raise NBVError(f"{p}: network {name!r} is not registered in nbv/networks.py NETWORKS "
                           "(its colour, marker, runtime and memory)")
        if doc.get("_target_") != net.target:
            raise NBVError(f"{p}: _target_ {doc.get('_target_')!r} differs from the registered "
                           f"{net.target!r} (nbv/networks.py)")
        seen.add(name)
    missing = sorted(set(NETWORKS) - seen)
    if missing:
        raise NBVError(f"networks {missing} are registered in nbv/networks.py but have no "
                       f"{CONF_MODEL}/<name>.yaml")
    return tuple(sorted(NETWORKS))


def network_label(name: str) -> str:
    """``name``'s label in tables and legends (``NBV-Net``); an unregistered name as it is."""
    net = NETWORKS.get(name)
    return net.label if net else name


def train_minutes(name: str, preset: str) -> int:
    """Runtime (minutes) of one training job of ``name`` under ``preset`` (``paper``'s table for
    other presets; the longest of the table for an unknown network)."""
    pick = "quick" if preset == "quick" else "paper"
    net = NETWORKS.get(name)
    if net is None:
        return max(n.minutes.get(pick, 0) for n in NETWORKS.values())
    return net.minutes.get(pick, max(net.minutes.values()))


def train_mem_mb(name: str) -> int:
    """Memory (MB) of one training job of ``name``."""
    net = NETWORKS.get(name)
    return net.mem_mb if net else max(n.mem_mb for n in NETWORKS.values())
