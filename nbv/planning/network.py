"""The network planner: argmax of a trained network's logits on the grid, quantised as in training
(in the fixed-budget protocol, the best-scoring unvisited class, as every planner takes).

One forward path, fixed when the planner is made and recorded in ``path``, by the rule of
:mod:`nbv.kernels` (the one switch and the model, the same as training's): ``torch``, the plain
module of :mod:`nbv.models` (the reference), or ``kernel``, its accelerated forward; for the
stride-1 NBV-Net that is the one-grid C++ inference kernel, which quantises the probability grid
while copying it in (bit-identical to ``dequantise(quantise(p))``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..io import NBVError
from ..shards import dequantise, quantise
from .base import Planner, State, best_unvisited


class NetworkPlanner(Planner):
    """argmax of a trained network's logits on the quantised grid (as in training)."""

    kind = "network"

    def __init__(self, model, name: str, source: str = ""):
        import torch

        from .. import kernels

        self.model, self.name, self.source = model.eval(), name, source
        self._torch = torch
        fast = kernels.accelerate(model)          # None with the kernels off or for ViewNet
        self._forward = fast or model
        self._one_grid = fast.grid_scorer() if fast is not None else None
        self.path = "torch" if fast is None else "kernel"

    def select(self, state: State) -> int:
        """argmax of the logits; among the unvisited classes when ``state.unvisited_only``.
        ``first_choice`` keeps the unconstrained argmax of this call (the network's own pick)."""
        s = self.scores(state)
        self.first_choice = int(s.argmax())
        if state.unvisited_only and state.visited:
            return best_unvisited(s, state.visited)
        return self.first_choice

    def scores(self, state: State) -> np.ndarray:
        if self._one_grid is not None:
            return self._one_grid(state.prob).astype(np.float64)
        x = dequantise(quantise(state.prob))
        with self._torch.inference_mode():
            t = self._torch.from_numpy(np.ascontiguousarray(x, np.float32))[None, None]
            return self._forward(t)[0].double().numpy()


def load_model(source: str | Path, name: str | None = None):
    """(model, name) from a training checkpoint (``best.pt``, loaded with weights_only=True) or
    an MLflow model URI (``runs:/...``, ``models:/...``, or a local MLflow model folder).

    A resume checkpoint (``last.pt``) of a training with ``train.ema`` holds the trained weights
    and their moving average: the average is loaded, as the training scores and keeps it."""
    import torch

    from ..models import build

    s = str(source)
    p = Path(s)
    if p.is_file():
        try:
            ck = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as e:
            raise NBVError(f"checkpoint {p}: cannot be loaded ({type(e).__name__}: {e})") from e
        if not isinstance(ck, dict) or "model" not in ck:
            raise NBVError(f"checkpoint {p}: no 'model' state dict (not an nbv training checkpoint)")
        recorded = ck.get("model_name")
        kw = {}
        if ck.get("config"):
            try:
                mc = dict(json.loads(ck["config"]).get("model") or {})
            except (ValueError, TypeError, AttributeError) as e:
                raise NBVError(f"checkpoint {p}: its stored config is not a JSON object of the "
                               f"settings ({type(e).__name__}: {e})") from None
            if recorded and mc.get("name") and mc["name"] != recorded:
                raise NBVError(f"checkpoint {p}: model_name {recorded!r} but its stored config's "
                               f"model.name is {mc['name']!r}: the checkpoint contradicts itself; "
                               "use the checkpoint its training wrote")
            recorded = recorded or mc.get("name")
            kw = {k: v for k, v in mc.items() if k not in ("_target_", "name")}
        mname = recorded or name
        if not mname:
            raise NBVError(f"checkpoint {p}: does not say which model it holds")
        try:
            model = build(mname, **kw)
        except NBVError as e:
            raise NBVError(f"checkpoint {p}: {e}") from None
        except (TypeError, ValueError) as e:
            raise NBVError(f"checkpoint {p}: its stored config's model options "
                           f"({', '.join(sorted(kw)) or 'none'}) do not build model {mname} "
                           f"({type(e).__name__}: {e})") from None
        model.recorded_name = recorded     # what the checkpoint says it holds (None: unsaid)
        weights = ck["model"]
        if isinstance(ck.get("ema"), dict):         # AveragedModel's state: module.<name>
            weights = {k[len("module."):]: v for k, v in ck["ema"].items()
                       if k.startswith("module.")}
        try:
            model.load_state_dict(weights)
        except RuntimeError as e:
            raise NBVError(f"checkpoint {p}: weights do not fit model {mname} ({e})") from e
        return model, name or mname
    if p.is_dir() or "://" in s or s.startswith(("runs:/", "models:/")):
        import mlflow.pytorch

        from .. import mlflow_store

        mlflow_store.open_store()
        try:
            model = mlflow.pytorch.load_model(s, map_location="cpu")
        except Exception as e:
            raise NBVError(f"MLflow model {s}: cannot be loaded ({type(e).__name__}: {e})") from e
        return model, name or type(model).__name__.lower()
    raise NBVError(f"model {s}: no such checkpoint file or MLflow model")


ENSEMBLE_RULES = ("mean", "vote")


def log_softmax(s: np.ndarray) -> np.ndarray:
    m = s.max()
    return s - m - np.log(np.exp(s - m).sum())


def vote_scores(logps: list[np.ndarray], visited=()) -> np.ndarray:
    """Scores of a vote: each member's best class (among the unvisited ones, given ``visited``)
    gets one vote; a class scores its votes plus half its geometric-mean probability (the exp of
    the mean log-softmax, in (0, 1]), so that the most voted class wins, ties and unvoted classes
    go by the mean, and a visited class never outranks an unvisited one by votes."""
    mean = np.mean(logps, axis=0)
    votes = np.zeros_like(mean)
    for lp in logps:
        votes[best_unvisited(lp, visited)] += 1.0
    return votes + 0.5 * np.exp(mean)


class EnsemblePlanner(NetworkPlanner):
    """Several trained networks as one planner on the quantised grid. ``rule``: ``mean``, the
    argmax of their mean log-softmax (the log of the geometric mean of their class
    distributions); ``vote``, the class most members rank first (:func:`vote_scores`; in the
    fixed-budget protocol each member votes for its best unvisited class)."""

    def __init__(self, members: list[NetworkPlanner], name: str, rule: str = "mean"):
        if not members:
            raise NBVError(f"ensemble {name}: no member network")
        if rule not in ENSEMBLE_RULES:
            raise NBVError(f"eval.ensemble={rule!r}: expected one of {', '.join(ENSEMBLE_RULES)}")
        self.members, self.name, self.rule = members, name, rule
        self.source = " + ".join(m.source for m in members)
        self.path = "+".join(sorted({m.path for m in members}))
        self.model = members[0].model

    def _logps(self, state: State) -> list[np.ndarray]:
        return [log_softmax(m.scores(state)) for m in self.members]

    def scores(self, state: State) -> np.ndarray:
        """The rule's scores with no class excluded (a vote over every member's own argmax)."""
        logps = self._logps(state)
        return vote_scores(logps) if self.rule == "vote" else np.mean(logps, axis=0)

    def select(self, state: State) -> int:
        if self.rule == "mean":
            return super().select(state)
        logps = self._logps(state)
        s = vote_scores(logps)
        self.first_choice = int(np.argmax(s))
        if not state.unvisited_only:
            return self.first_choice
        return best_unvisited(vote_scores(logps, state.visited), state.visited)


def sources(source) -> list[str]:
    """The checkpoints / URIs of a model source: one, a list, or several joined by ``+``."""
    if isinstance(source, (str, Path)):
        return [t.strip() for t in str(source).split("+") if t.strip()]
    return [str(t) for t in source]


def recorded_names(planner) -> set[str]:
    """The model names the checkpoints of a network planner (or of each ensemble member) record;
    empty where none says (an MLflow model, an old checkpoint)."""
    members = getattr(planner, "members", None) or [planner]
    return {n for m in members if (n := getattr(m.model, "recorded_name", None))}


def load_network(source, name: str | None = None, ensemble: str = "mean") -> NetworkPlanner:
    """A network planner from a checkpoint or MLflow model URI (see :func:`load_model`); several
    sources (a list, or joined by ``+``) give an :class:`EnsemblePlanner` of them, combined by
    ``ensemble`` (``mean`` | ``vote``)."""
    srcs = sources(source)
    if len(srcs) != 1:
        if not srcs:
            raise NBVError(f"network {name}: empty model source")
        members = [load_network(s) for s in srcs]
        return EnsemblePlanner(members, name or "ensemble", ensemble)
    model, name = load_model(srcs[0], name)
    return NetworkPlanner(model, name, source=srcs[0])
