"""NBV-Net's forward pass in NumPy, beside the PyTorch module of :mod:`nbv.models` whose weights
it runs: ``nbv plan`` plans one view this way without importing PyTorch (importing torch alone
takes longer than the whole plan).

The layers are those of :class:`nbv.models.NBVNet` (stride 1, eval mode: dropout off): three
blocks Conv3d(k3, pad 1) -> ReLU -> MaxPool(2), flatten (channel-major, as ``torch.flatten``),
FC 1500 -> 500 -> 100 -> 50 with ReLU, FC 14. Weights are the module's state dict as arrays
(:meth:`NumpyNBVNet.from_module`), or an ``.npz`` of it (:meth:`NumpyNBVNet.load`;
``scripts/ship_model.py`` writes the shipped one beside the ``.pt``). ``tests/test_models.py``
and ``tests/test_plan.py`` check the logits against the PyTorch module (equal to float32
rounding: only the order of the additions differs). The planner over it is
:class:`nbv.planning.numpy_net.NumpyNetworkPlanner`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .io import NBVError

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
    def from_module(cls, model) -> "NumpyNBVNet":
        """The same network from a stride-1 :class:`nbv.models.NBVNet`: its state dict as arrays
        (what ``scripts/ship_model.py`` writes to the ``.npz``)."""
        return cls({k: v.detach().cpu().numpy() for k, v in model.state_dict().items()})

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
