"""Checkpoint selection by planning (``train.select_metric=coverage``): the network plans its own
fixed-budget reconstructions of the validation objects, and the mean coverage after
``train.select_views`` next-best views is the epoch's score.

The one-step measures (top-1, gain share) score a network on the oracle's states; this one scores
it on the states its own choices lead to, the measure the evaluation reports. Each validation
object's world (:class:`nbv.recon.episode.World`: renders, grid updates and ground truth of every
class and initial view) is built once; an epoch then costs only the episodes' grid updates and
forward passes. The episodes are the evaluation's (``eval.n_episodes`` initial views, seeded by
``eval.seed`` and the object's name), on objects that are neither trained on nor held out.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Mapping

import numpy as np

from ..io import NBVError, load_npz

if TYPE_CHECKING:      # (the worlds' modules load Open3D: imported where they are built)
    from ..recon.episode import WorldSpec


def mesh_folder(train: Mapping, index: Path) -> Path:
    """Where the validation objects' ``<object>/mesh.ply`` and ``surface.npz`` are:
    ``train.val_meshes``, else the dataset's preset folder (``<index>/../../objects``)."""
    given = train.get("val_meshes")
    return Path(given) if given else Path(index).resolve().parent.parent / "objects"


def select_views(train: Mapping) -> list[int]:
    """``train.select_views``: the next-best-view counts whose coverage is averaged (>= 1)."""
    v = train.get("select_views") or [3, 5]
    v = [v] if isinstance(v, int) else list(v)
    if not v or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in v):
        raise NBVError(f"train.select_views={v!r}: expected a list of view counts >= 1")
    return sorted(set(int(k) for k in v))


@dataclass(frozen=True)
class SelectionSpec:
    """Checkpoint selection by planning: the coverage after each of ``views`` next-best views
    (:func:`select_views`), on worlds of ``world`` (:class:`nbv.recon.episode.WorldSpec`) whose
    meshes lie in ``folder`` (:func:`mesh_folder`)."""

    views: tuple[int, ...]
    folder: Path
    world: WorldSpec

    @classmethod
    def from_config(cls, train: Mapping, config: Mapping, index: Path) -> "SelectionSpec":
        """From the plain data of ``train`` and of the config (the world's sections,
        :meth:`nbv.recon.episode.WorldSpec.from_config`) and the dataset index's path."""
        from ..recon.episode import WorldSpec

        views = tuple(select_views(train))
        return cls(views, mesh_folder(train, index), WorldSpec.from_config(config))


class ValidationEpisodes:
    """Fixed-budget episodes of a network on the validation objects (worlds built once)."""

    def __init__(self, spec: SelectionSpec, objects: list[str]):
        from ..geometry.mesh import load_mesh
        from ..recon.episode import World

        self.views, self.objects = list(spec.views), list(objects)
        self.worlds = []
        folder = spec.folder
        for o in self.objects:
            mesh_p, surf_p = folder / o / "mesh.ply", folder / o / "surface.npz"
            if not mesh_p.is_file():
                raise NBVError(f"train.select_metric=coverage: validation object {o} has no mesh "
                               f"{mesh_p} (set train.val_meshes to the folder holding "
                               "<object>/mesh.ply and surface.npz)")
            W = load_npz(surf_p, what="surface sample")["points"]
            self.worlds.append(World(load_mesh(mesh_p, watertight=False), W, spec.world, o))
        self.budget = max(self.views)

    def coverage(self, model) -> dict[str, float]:
        """Mean coverage (fraction) after each of ``views`` next-best views, over objects and
        episodes, and their mean (``coverage``), of ``model`` planning on CPU in eval mode."""
        import torch

        from ..planning.network import NetworkPlanner
        from ..recon.episode import Protocol, run_episode

        net = copy.deepcopy(model).to("cpu").float().eval()
        pl = NetworkPlanner(net, "validation")
        per = {k: [] for k in self.views}
        with torch.no_grad():
            for w in self.worlds:
                for e in range(w.n_episodes):
                    ep = run_episode(w, pl, e, Protocol("budget", self.budget, self.budget,
                                                        keep_grids=False))
                    for k in self.views:
                        per[k].append(ep.coverage[k])
        out = {f"coverage_at_{k}": float(np.mean(v)) for k, v in per.items()}
        out["coverage"] = float(np.mean(list(out.values())))
        return out
