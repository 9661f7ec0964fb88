"""An exponential moving average of a network's weights over the training steps (Polyak
averaging), built on :class:`torch.optim.swa_utils.AveragedModel`.

The first update copies the weights; each later one moves the average towards them by
``1 - d_n``, with n the updates so far and ``d_n = min(decay, (1 + n) / (10 + n))``. The early
steps (d_1 = 0.18, d_90 = 0.91) follow the weights closely instead of dragging the random
initialisation along, then the decay settles at ``decay`` (0.99: a horizon of about
1 / (1 - 0.99) = 100 optimizer steps). The networks have no batch norm, so no buffers need
recomputing.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel


def ema_decay_at(decay: float, n: int) -> float:
    """The decay of an update after ``n`` earlier ones: ``min(decay, (1 + n) / (10 + n))``."""
    return min(float(decay), (1.0 + n) / (10.0 + n))


def _ema_fn(decay: float):
    @torch.no_grad()
    def update(avg: list[torch.Tensor], cur: list[torch.Tensor], n: torch.Tensor) -> None:
        d = ema_decay_at(decay, int(n))
        torch._foreach_lerp_(avg, cur, 1.0 - d)      # AveragedModel passes detached tensors
    return update


def weight_average(model: nn.Module, decay: float | None) -> AveragedModel | None:
    """The moving average of ``model``'s parameters (``train.ema``), or None when ``decay`` is
    null. ``.module`` is a plain copy of the network holding the averaged weights."""
    from ..checks import check_ema      # here: nbv.checks reads configs, the training none

    check_ema(decay)
    if decay is None:
        return None
    # AveragedModel deep-copies the module: the average is a network of the same class that
    # evaluates, accelerates and saves like the trained one
    return AveragedModel(model, multi_avg_fn=_ema_fn(float(decay)))
