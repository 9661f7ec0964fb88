"""Evaluating one object: its world (:class:`.episode.World`), every planner of ``eval.planners``
(networks from ``eval.models``) under every protocol, and what each planner was."""

from __future__ import annotations

import numpy as np

from ..app import Timer
from ..geometry.mesh import CleanMesh
from ..planning import OraclePlanner, Planner, make_planners, PlannerSpec
from ..planning.network import load_model
from .episode import World, run_episode


def set_threads(n: int) -> None:
    import torch

    torch.set_num_threads(max(1, int(n)))
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(max(1, int(n)))
    except ImportError:
        pass


def evaluate_object(mesh: CleanMesh, W: np.ndarray, cfg, name: str,
                    planners: list[Planner] | None = None, timer: Timer | None = None):
    """Build the world and run every planner under every protocol; returns (episodes, world,
    planners)."""
    t = timer or Timer()
    ev = cfg.eval
    with t("world"):
        world = World(mesh, W, cfg, name, timer=t)
    if planners is None:
        with t("planners"):
            spec = PlannerSpec(tuple(ev.planners), world.n_classes, model_sources(cfg),
                               int(ev.seed), float(ev.unknown_tol),
                               bool(ev.classic_exclude_visited), float(ev.ig_unknown_occupancy),
                               str(ev.get("ensemble", "mean")))
            planners = make_planners(spec, world.ray_table)
    protocols = list(ev.protocols)
    episodes = []
    from tqdm import tqdm

    bar = tqdm(total=len(planners) * len(protocols) * world.n_episodes, unit="episode",
               desc=f"evaluate {name}", disable=not bool(ev.get("progress", True)),
               mininterval=2.0)
    for pl in planners:
        # the networks' choices are compared with the oracle's at the same states
        ref = OraclePlanner(True, name="oracle_reference") if pl.kind == "network" else None
        bar.set_postfix_str(pl.name)
        with t(f"plan_{pl.name}"):
            for proto in protocols:
                for e in range(world.n_episodes):
                    episodes.append(run_episode(world, pl, e, proto, int(ev.budget),
                                                int(ev.max_steps), keep_grids=bool(ev.save_grids),
                                                reference=ref))
                    bar.update(1)
    bar.close()
    return episodes, world, planners


def model_sources(cfg) -> dict:
    """Network name -> checkpoint / MLflow URI from ``eval.models`` and ``io.checkpoint``."""
    models = {k: v for k, v in dict(cfg.eval.models or {}).items() if v}
    ck = cfg.io.get("checkpoint")
    if ck:
        models.setdefault(load_model(ck)[1], ck)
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
