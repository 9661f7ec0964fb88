"""Fast forwards of the plain networks of :mod:`nbv.models`: the same functions, computed faster.

Each reads the plain module's own parameters and dropout layers (train/eval mode included), so
the optimizer, checkpoints and MLflow models all see the plain module. What changes, exactly or to
float32 rounding:

* max-pooling before the (monotone) ReLU / LeakyReLU: ``max(relu(a), relu(b)) == relu(max(a, b))``
  bit for bit, on an 8x smaller tensor;
* NBV-Net's one-channel first block by the fused C++ kernel (:mod:`.conv1`);
* the backward of its second and third blocks from the pooling positions (:mod:`.pool_conv`);
* activation + dropout by one fused pass (:mod:`.dropout`; its masks are other random draws);
* small inference batches call oneDNN's convolution directly (PyTorch sends batch-1 3-D
  convolutions to a slow im2col kernel: 1.7 ms against 0.4 ms for NBV-Net's second layer);
* single-grid NBV-Net predictions by the C++ inference kernel (:mod:`.infer`);
* FC's first layer under bfloat16 autocast reads the bfloat16 copy that :class:`.optim.ShadowAdam`
  keeps (no two 196 MB casts per step).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from . import conv1, infer, pool_conv
from .dropout import act_dropout
from .optim import ShadowAdam, ShadowLinear, shadow_of


def conv(x: torch.Tensor, layer: nn.Conv3d) -> torch.Tensor:
    """``layer(x)``; for small CPU inference batches oneDNN's convolution called directly (the
    operator ``F.conv3d`` uses for large batches)."""
    if x.shape[0] < 16 and not torch.is_grad_enabled() and x.device.type == "cpu" \
            and x.dtype == torch.float32 and torch.backends.mkldnn.is_available() \
            and not torch.is_autocast_enabled("cpu") and layer.padding_mode == "zeros" \
            and layer.groups == 1:
        return torch.ops.aten.mkldnn_convolution(
            x, layer.weight, layer.bias, list(layer.padding), list(layer.stride),
            list(layer.dilation), 1)
    return layer(x)


def _fused_first_block(x: torch.Tensor, layer: nn.Conv3d) -> torch.Tensor | None:
    """relu(pool(conv1(x))) by the C++ kernel where it applies (float32 CPU grids of width 32,
    no gradient for x, no autocast), else None."""
    if x.shape[1] == 1 and not x.requires_grad and not any(s % 2 for s in x.shape[2:]) \
            and x.device.type == "cpu" and x.dtype == torch.float32 \
            and layer.weight.dtype == torch.float32 and x.shape[-1] == 32 \
            and layer.weight.shape[0] <= 64 and not torch.is_autocast_enabled("cpu") \
            and conv1.available():
        return conv1.Fused1.apply(x, layer.weight, layer.bias)
    return None


def _conv_block(x: torch.Tensor, layer: nn.Conv3d, pool: nn.MaxPool3d) -> torch.Tensor:
    """relu(pool(layer(x))); in a training step through a stride-1 layer, with the backward from
    the pooling positions (:mod:`.pool_conv`)."""
    if pool_conv.applies(x, layer, pool):
        return pool_conv.ConvPoolReLU.apply(x, layer.weight, layer.bias)
    return F.relu(pool(conv(x, layer)))


def nbvnet_forward(m, x: torch.Tensor) -> torch.Tensor:
    if m.stride == 1 and not m.training and tuple(x.shape) == (1, 1, 32, 32, 32) \
            and x.dtype == torch.float32 and x.device.type == "cpu" \
            and not torch.is_grad_enabled() and not torch.is_autocast_enabled("cpu") \
            and infer.available():
        return infer.nbvnet_forward(m, x)
    y = _fused_first_block(x, m.conv1) if m.stride == 1 else None
    x = y if y is not None else F.relu(m.pool(conv(x, m.conv1)))
    x = _conv_block(x, m.conv2, m.pool)
    x = _conv_block(x, m.conv3, m.pool)
    x = m.conv_drop(x).flatten(1)
    for fc in (m.fc1, m.fc2, m.fc3, m.fc4):
        x = act_dropout(fc(x), m.drop)
    return m.fc5(x)


def nbvnet_one_grid(m):
    """The stride-1 NBV-Net's one-grid kernel on probability grids (its weights packed now:
    :meth:`.infer.PackedNBVNet.from_prob`), or None where it does not apply or is not built."""
    if m.stride == 1 and infer.available():
        return infer.packed_for(m).from_prob
    return None


def voxnet_forward(m, x: torch.Tensor) -> torch.Tensor:
    x = act_dropout(conv(x, m.conv1), m.drop1, m.slope)
    x = act_dropout(m.pool(conv(x, m.conv2)), m.drop2, m.slope).flatten(1)
    x = act_dropout(m.fc1(x), m.drop3)
    return m.fc2(x)


def fc_forward(m, x: torch.Tensor) -> torch.Tensor:
    x = x.flatten(1)
    for i, fc in enumerate(m.hidden):
        sh = None
        if i == 0 and m.training and not x.requires_grad and torch.is_autocast_enabled("cpu") \
                and torch.get_autocast_dtype("cpu") == torch.bfloat16:
            sh = shadow_of(fc.weight)
        y = ShadowLinear.apply(x, fc.weight, fc.bias, sh) if sh is not None else fc(x)
        x = act_dropout(y, m.drop)
    return m.out(x)


def shadow_weights(model: nn.Module) -> list[nn.Parameter]:
    """Weights worth a bfloat16 shadow under bf16 autocast: FC's 32768 x 1500 first layer (97 %
    of its parameters)."""
    from ..models import FCNet

    return [model.hidden[0].weight] if isinstance(model, FCNet) else []


def make_optimizer(model: nn.Module, precision: str, **adam_kw) -> torch.optim.Optimizer:
    """Adam; under bf16 on the CPU with weights worth a shadow, :class:`ShadowAdam` (same update)."""
    shadow = shadow_weights(model) if precision == "bf16" else []
    if shadow and next(model.parameters()).device.type == "cpu":
        return ShadowAdam(model.parameters(), shadow=shadow, **adam_kw)
    return torch.optim.Adam(model.parameters(), **adam_kw)
