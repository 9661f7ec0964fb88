"""Optional speed: faster ways to compute the plain networks of :mod:`nbv.models`.

The one door is :func:`accelerate`; the one switch is :func:`enabled` (the config key
``kernels``, which defaults to the environment ``NBV_KERNELS``; ``0``/``false`` turns everything
here off; :func:`switched` forces it inside a block). With the switch off, or for a model this
package does not know, the plain module is used and the results are the reference ones.

    from nbv import kernels                   # inside the function that needs it, never at the
    fast = kernels.accelerate(model)          # top of a module outside nbv/kernels/
    forward = fast or model                   # logits = forward(x)
    opt = fast.optimizer("fp32", lr=1e-3) if fast else torch.optim.Adam(model.parameters(), lr=1e-3)

Which path a model gets is one rule, the same for training, evaluation, DAgger's rollouts and the
planners: the switch, then the model's class in :func:`registry` (NBV-Net, VoxNet, FC; ViewNet
has no fast path). Inside an :class:`Accelerated` the machine and the input decide which kernels
run (whether a C++ library built; batch size, grad and autocast mode), never the caller: a single
stride-1 NBV-Net grid in inference goes to the one-grid C++ kernel of :mod:`.infer`, which the
planner also reaches, for a probability grid, through :meth:`Accelerated.grid_scorer`.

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

from .build import enabled, set_enabled, switched

__all__ = ["Accelerated", "accelerate", "enabled", "registry", "set_enabled", "switched"]


@dataclass
class Accelerated:
    """A plain model's fast forward (``__call__``), the batch memory format it prefers, and the
    optimizer factory for its training (parameters are the plain model's own)."""

    model: nn.Module
    forward: Callable[[nn.Module, torch.Tensor], torch.Tensor]
    memory_format: torch.memory_format
    one_grid: Callable[[nn.Module], Callable | None] | None = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(self.model, x)

    def optimizer(self, precision: str, **adam_kw) -> torch.optim.Optimizer:
        from .fast import make_optimizer

        return make_optimizer(self.model, precision, **adam_kw)

    def grid_scorer(self) -> Callable | None:
        """Where the machine and the model have a one-grid kernel (the stride-1 NBV-Net with
        :mod:`.infer` built): a function from one (32, 32, 32) probability grid (float64) to its
        logits (float32, (n_classes,)), quantised as the training grids are while it is copied in
        and bit-identical to ``self(dequantise(quantise(p))[None, None])[0]`` in eval mode, for
        the weights as they are now (packed once). Else None."""
        return self.one_grid(self.model) if self.one_grid is not None else None


def registry() -> tuple[tuple, ...]:
    """The one table of fast paths: (plain class, fast forward, batch memory format, one-grid
    kernel or None) per network of :mod:`nbv.models` that has one."""
    from ..models import FCNet, NBVNet, VoxNet
    from . import fast

    return ((NBVNet, fast.nbvnet_forward, torch.channels_last_3d, fast.nbvnet_one_grid),
            (VoxNet, fast.voxnet_forward, torch.channels_last_3d, None),
            (FCNet, fast.fc_forward, torch.contiguous_format, None))


def accelerate(model: nn.Module) -> Accelerated | None:
    """The fast path for ``model`` (NBV-Net, VoxNet or FC of :mod:`nbv.models`), or None when the
    kernels are switched off or the model is another one."""
    if not enabled():
        return None
    for cls, forward, memory_format, one_grid in registry():
        if isinstance(model, cls):
            return Accelerated(model, forward, memory_format, one_grid)
    return None
