"""Optional speed: faster ways to compute the plain networks of :mod:`nbv.models`.

The one door is :func:`accelerate`; the one switch is :func:`enabled` (the config key
``kernels``, which defaults to the environment ``NBV_KERNELS``; ``0``/``false`` turns everything
here off). With the switch off, or for a model this package does not know, the plain module is
used and the results are the reference ones.

    from nbv import kernels
    fast = kernels.accelerate(model)          # an Accelerated, or None when off
    forward = fast or model                   # logits = forward(x)
    opt = fast.optimizer("fp32", lr=1e-3) if fast else torch.optim.Adam(model.parameters(), lr=1e-3)

The C++ sources are ``src/*.cpp`` (package data), built by :mod:`.build` on first use; what each
one does is told in :mod:`.conv1`, :mod:`.pool_conv`, :mod:`.dropout`, :mod:`.infer` and
:mod:`.optim`, and how the networks use them in :mod:`.fast`. Without a compiler the
PyTorch-level rewrites in :mod:`.fast` still apply and the kernels fall back to stock operators.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from .build import enabled, set_enabled

__all__ = ["Accelerated", "accelerate", "enabled", "set_enabled"]


@dataclass
class Accelerated:
    """A plain model's fast forward (``__call__``), the batch memory format it prefers, and the
    optimizer factory for its training (parameters are the plain model's own)."""

    model: nn.Module
    forward: Callable[[nn.Module, torch.Tensor], torch.Tensor]
    memory_format: torch.memory_format

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(self.model, x)

    def optimizer(self, precision: str, **adam_kw) -> torch.optim.Optimizer:
        from .fast import make_optimizer

        return make_optimizer(self.model, precision, **adam_kw)


def accelerate(model: nn.Module) -> Accelerated | None:
    """The fast path for ``model`` (NBV-Net, VoxNet or FC of :mod:`nbv.models`), or None when the
    kernels are switched off or the model is another one."""
    if not enabled():
        return None
    from ..models import FCNet, NBVNet, VoxNet
    from . import fast

    if isinstance(model, NBVNet):
        return Accelerated(model, fast.nbvnet_forward, torch.channels_last_3d)
    if isinstance(model, VoxNet):
        return Accelerated(model, fast.voxnet_forward, torch.channels_last_3d)
    if isinstance(model, FCNet):
        return Accelerated(model, fast.fc_forward, torch.contiguous_format)
    return None
