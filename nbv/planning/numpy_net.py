"""The network planner of ``nbv plan`` over NBV-Net's NumPy forward
(:class:`nbv.models_numpy.NumpyNBVNet`, beside the PyTorch module whose weights it runs): the
same rule as :class:`nbv.planning.network.NetworkPlanner` without importing PyTorch.
"""

from __future__ import annotations

import numpy as np

from ..models_numpy import NumpyNBVNet
from .base import Planner, State, best_unvisited

__all__ = ["NumpyNBVNet", "NumpyNetworkPlanner"]


class NumpyNetworkPlanner(Planner):
    """The network planner's rule (argmax of the logits on the quantised grid, among the
    unvisited classes when asked) over :class:`NumpyNBVNet`."""

    kind = "network"
    path = "numpy"

    def __init__(self, net: NumpyNBVNet, name: str = "nbvnet", source: str = ""):
        self.net, self.name, self.source = net, name, source

    def scores(self, state: State) -> np.ndarray:
        """The logits of ``state``'s grid (the last grid's kept: ``select`` then ``scores`` of
        one state, as ``nbv plan`` asks, run the forward once)."""
        import hashlib

        from ..shards import dequantise, quantise

        q = quantise(state.prob)
        key = hashlib.sha256(q.tobytes()).digest()
        if getattr(self, "_last", (None,))[0] != key:
            self._last = (key, self.net.logits(dequantise(q)).astype(np.float64))
        return self._last[1].copy()

    def select(self, state: State) -> int:
        s = self.scores(state)
        self.first_choice = int(np.argmax(s))
        return best_unvisited(s, state.visited) if state.unvisited_only else int(np.argmax(s))
