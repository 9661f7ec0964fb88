"""Next-best-view planners behind one interface (:mod:`.base`): the networks (:mod:`.network`),
the oracle and random (:mod:`.baselines`), and the classic utilities (:mod:`.utilities`).

As search-based planners that know where they have been, the classic utilities score only the
unvisited candidates (``exclude_visited``, on by default; all once every class is visited); the
networks, as in the paper, choose among all 14 and a repeat ends a paper-protocol episode.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from ..io import NBVError
from .base import Planner, State, Truth

log = logging.getLogger("nbv.planning")
# the other names load their module on first use (PEP 562): `nbv.planning.base` alone, as
# `nbv plan` needs it, does not pull in torch through the network planner
_LAZY = {"OraclePlanner": "baselines", "RandomPlanner": "baselines", "NetworkPlanner": "network",
         "load_network": "network", "CLASSIC": "utilities", "RayTable": "utilities",
         "UtilityPlanner": "utilities", "entropy": "utilities", "LookaheadPlanner": "lookahead"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
BASELINES = ("oracle", "oracle_free", "random", "lookahead", "lookahead_free")
"""Planner names that need no model (with :data:`CLASSIC`, and ``lookahead[_free]_dD_bK`` of
:mod:`.lookahead`); any other name is a network."""

__all__ = ["Planner", "State", "Truth", "OraclePlanner", "RandomPlanner", "NetworkPlanner",
           "load_network", "RayTable", "UtilityPlanner", "entropy", "CLASSIC", "BASELINES", "make_planners", "PlannerSpec",
           "LookaheadPlanner"]


@dataclass(frozen=True)
class PlannerSpec:
    """Which planners to build and how (``eval.*`` of the config). ``names`` in table order;
    ``models`` maps a network name to its checkpoint / MLflow URI (or several, an ensemble
    combined by ``ensemble``: ``mean`` | ``vote``); ``seed`` seeds ``random``; ``unknown_tol``,
    ``exclude_visited`` and ``ig_unknown_occupancy`` set the classic utilities
    (:mod:`.utilities`)."""

    names: tuple[str, ...]
    n_classes: int = 14
    models: Mapping[str, Any] = field(default_factory=dict)
    seed: int = 0
    unknown_tol: float = 0.01
    exclude_visited: bool = True
    ig_unknown_occupancy: float = 0.2
    ensemble: str = "mean"


def make_planners(spec: PlannerSpec, rays_factory: Callable[[], Any]) -> list[Planner]:
    """The planners of ``spec``, in order (names of the list that are neither a known planner
    nor in ``spec.models`` are skipped with a warning; networks given but not listed follow);
    ``rays_factory()`` builds the shared :class:`RayTable` on first use."""
    from .baselines import OraclePlanner, RandomPlanner
    from .lookahead import LookaheadPlanner, parse_name
    from .network import ENSEMBLE_RULES, load_network
    from .utilities import CLASSIC, UtilityPlanner

    names, models, ensemble = list(spec.names), dict(spec.models), spec.ensemble
    if ensemble not in ENSEMBLE_RULES:
        raise NBVError(f"eval.ensemble={ensemble!r}: expected one of {', '.join(ENSEMBLE_RULES)}")

    out: list[Planner] = []
    rays = None
    for n in names:
        if n == "oracle":
            out.append(OraclePlanner(True))
        elif n == "oracle_free":
            out.append(OraclePlanner(False))
        elif parse_name(n):
            out.append(LookaheadPlanner(**parse_name(n), name=n))
        elif n == "random":
            out.append(RandomPlanner(spec.n_classes, spec.seed))
        elif n in CLASSIC:
            rays = rays or rays_factory()
            out.append(UtilityPlanner(rays, n, spec.unknown_tol, exclude_visited=spec.exclude_visited,
                                      unknown_occupancy=spec.ig_unknown_occupancy))
        elif models.get(n):
            out.append(load_network(models[n], n, ensemble=ensemble))
        else:
            log.warning("planner %s: no model given (eval.models.%s=PATH); skipped", n, n)
    for n, src in models.items():      # networks given but not listed
        if src and n not in names:
            out.append(load_network(src, n, ensemble=ensemble))
    if not out:
        raise NBVError("no planner to evaluate: check eval.planners and eval.models")
    return out
