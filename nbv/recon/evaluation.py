"""Evaluating one object: its world (:class:`.episode.World`), every planner of ``eval.planners``
(networks from ``eval.models``) under every protocol, and what each planner was."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..runtime import Timer
from ..specs import Frozen
from ..geometry.mesh import CleanMesh
from ..planning import OraclePlanner, Planner, make_planners, PlannerSpec
from ..planning.network import load_model
from .episode import Protocol, World, WorldSpec, run_episode


def set_threads(n: int) -> None:
    import torch

    torch.set_num_threads(max(1, int(n)))
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(max(1, int(n)))
    except ImportError:
        pass


@dataclass(frozen=True)
class EvalSpec:
    """The evaluation of an object (``eval.*``): its world, the planners (``planners.models``: the
    networks' sources, :func:`model_sources`), every one under each of ``protocols`` (the
    ``budget`` and ``max_steps`` of :class:`.episode.Protocol`), the grids kept when
    ``save_grids``, a progress bar when ``progress``."""

    world: WorldSpec
    planners: PlannerSpec
    protocols: tuple[str, ...] = ("paper", "budget")
    budget: int = 10
    max_steps: int = 14
    save_grids: bool = True
    progress: bool = True

    @classmethod
    def from_config(cls, config: Mapping) -> "EvalSpec":
        """From the plain data of the config (its ``eval``, ``io.checkpoint`` and the world's
        sections, :meth:`.episode.WorldSpec.from_config`); the networks' sources are resolved
        (a checkpoint of ``io.checkpoint`` is read for its model's name)."""
        ev = config["eval"]
        world = WorldSpec.from_config(config)
        models = model_sources(ev.get("models"), config["io"].get("checkpoint"))
        planners = PlannerSpec(tuple(ev["planners"]), int(config["viewsphere"]["n_classes"]),
                               Frozen({k: tuple(v) if isinstance(v, list) else v
                                       for k, v in models.items()}),
                               int(ev["seed"]), float(ev["unknown_tol"]),
                               bool(ev["classic_exclude_visited"]),
                               float(ev["ig_unknown_occupancy"]), str(ev.get("ensemble", "mean")))
        return cls(world, planners, tuple(ev["protocols"]), int(ev["budget"]),
                   int(ev["max_steps"]), bool(ev["save_grids"]), bool(ev.get("progress", True)))

    def protocol(self, name: str) -> Protocol:
        return Protocol(name, self.budget, self.max_steps, keep_grids=self.save_grids)


def evaluate_object(mesh: CleanMesh, W: np.ndarray, spec: EvalSpec, name: str,
                    planners: list[Planner] | None = None, timer: Timer | None = None):
    """Build the world and run every planner (those of ``spec.planners`` unless ``planners`` are
    given) under every protocol; returns (episodes, world, planners)."""
    t = timer or Timer()
    with t("world"):
        world = World(mesh, W, spec.world, name, timer=t)
    if planners is None:
        with t("planners"):
            planners = make_planners(spec.planners, world.ray_table)
    episodes = []
    from tqdm import tqdm

    bar = tqdm(total=len(planners) * len(spec.protocols) * world.n_episodes, unit="episode",
               desc=f"evaluate {name}", disable=not spec.progress, mininterval=2.0)
    for pl in planners:
        # the networks' choices are compared with the oracle's at the same states
        ref = OraclePlanner(True, name="oracle_reference") if pl.kind == "network" else None
        bar.set_postfix_str(pl.name)
        with t(f"plan_{pl.name}"):
            for proto in spec.protocols:
                for e in range(world.n_episodes):
                    episodes.append(run_episode(world, pl, e, spec.protocol(proto), reference=ref))
                    bar.update(1)
    bar.close()
    return episodes, world, planners


def model_sources(models: Mapping | None, checkpoint: str | None = None) -> dict:
    """Network name -> checkpoint / MLflow URI from ``eval.models`` (those given) and
    ``io.checkpoint`` (named after its model)."""
    models = {k: v for k, v in dict(models or {}).items() if v}
    if checkpoint:
        models.setdefault(load_model(checkpoint)[1], checkpoint)
    return models


def planner_meta(planners: list[Planner]) -> dict:
    meta = {}
    for p in planners:
        m = {"kind": p.kind}
        if getattr(p, "source", None):
            m["source"] = str(p.source)
            m["forward"] = getattr(p, "path", "torch")
        if hasattr(p, "members"):
            m["ensemble"], m["members"] = p.rule, len(p.members)
        if hasattr(p, "fallbacks"):
            m["fallbacks"] = p.fallbacks
        meta[p.name] = m
    return meta
