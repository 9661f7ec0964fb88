"""NBV-Net's forward pass in NumPy, for planning one view without importing PyTorch.

``nbv plan`` answers in well under a second this way: importing torch alone takes longer than the
whole plan. The layers are those of :class:`nbv.models.NBVNet` (stride 1, eval mode: dropout off):
three blocks Conv3d(k3, pad 1) -> ReLU -> MaxPool(2), flatten (channel-major, as ``torch.flatten``),
FC 1500 -> 500 -> 100 -> 50 with ReLU, FC 14. Weights come from an ``.npz`` of the state dict
(``scripts/ship_model.py`` writes it beside the ``.pt``); ``tests/test_plan.py`` checks the scores
against the PyTorch module.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ..io import NBVError
from .base import Planner, State, best_unvisited

LAYERS = ("conv1", "conv2", "conv3", "fc1", "fc2", "fc3", "fc4", "fc5")


def conv3d(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(C, D, H, W) * (O, C, 3, 3, 3) with zero padding 1, stride 1 -> (O, D, H, W)."""
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (1, 1)))
    win = sliding_window_view(xp, (3, 3, 3), axis=(1, 2, 3))        # (C, D, H, W, 3, 3, 3)
    c, d, h, wd = win.shape[:4]
    cols = win.transpose(1, 2, 3, 0, 4, 5, 6).reshape(d * h * wd, c * 27)
    out = cols @ w.reshape(w.shape[0], -1).T + b
    return out.T.reshape(w.shape[0], d, h, wd)


def maxpool2(x: np.ndarray) -> np.ndarray:
    c, d, h, w = x.shape
    return x.reshape(c, d // 2, 2, h // 2, 2, w // 2, 2).max(axis=(2, 4, 6))


class NumpyNBVNet:
    """NBV-Net (stride 1) from a state dict of arrays; ``logits(prob)`` for one (32, 32, 32) grid."""

    def __init__(self, weights: dict[str, np.ndarray]):
        need = [f"{n}.{k}" for n in LAYERS for k in ("weight", "bias")]
        missing = [k for k in need if k not in weights]
        if missing:
            raise NBVError(f"NBV-Net weights: missing {', '.join(missing)}")
        self.p = {k: np.asarray(weights[k], np.float32) for k in need}
        if self.p["conv1.weight"].shape[2:] != (3, 3, 3) or self.p["fc1.weight"].shape[1] != 512:
            raise NBVError("NBV-Net weights: not the stride-1 network (conv 3x3x3, flatten 512)")

    @classmethod
    def load(cls, path: str | Path) -> "NumpyNBVNet":
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                return cls({k: z[k] for k in z.files})
        except (OSError, ValueError) as e:
            raise NBVError(f"weights {p}: cannot be read ({e})") from e

    def logits(self, prob: np.ndarray) -> np.ndarray:
        x = np.asarray(prob, np.float32)[None]
        for n in ("conv1", "conv2", "conv3"):
            x = maxpool2(np.maximum(conv3d(x, self.p[f"{n}.weight"], self.p[f"{n}.bias"]), 0))
        x = x.reshape(-1)
        for n in ("fc1", "fc2", "fc3", "fc4"):
            x = np.maximum(self.p[f"{n}.weight"] @ x + self.p[f"{n}.bias"], 0)
        return self.p["fc5.weight"] @ x + self.p["fc5.bias"]


class NumpyNetworkPlanner(Planner):
    """The network planner's rule (argmax of the logits on the quantised grid, among the
    unvisited classes when asked) over :class:`NumpyNBVNet`."""

    kind = "network"
    path = "numpy"

    def __init__(self, net: NumpyNBVNet, name: str = "nbvnet", source: str = ""):
        self.net, self.name, self.source = net, name, source

    def scores(self, state: State) -> np.ndarray:
        from ..shards import dequantise, quantise

        return self.net.logits(dequantise(quantise(state.prob))).astype(np.float64)

    def select(self, state: State) -> int:
        s = self.scores(state)
        self.first_choice = int(np.argmax(s))
        return best_unvisited(s, state.visited) if state.unvisited_only else int(np.argmax(s))
