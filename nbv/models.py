"""The three networks of the paper's comparison, in plain PyTorch: NBV-Net, VoxNet and FC.

Every network maps a batch of occupancy grids (B, 1, 32, 32, 32), probabilities in [0, 1], to
14 class **logits** (no softmax; train with plain ``F.cross_entropy``). The authors' released code
applied ReLU and softmax before ``CrossEntropyLoss`` (a double softmax whose loss cannot fall below
~1.75); that is deliberately not repeated.

Conventions

* ``dropout`` is the PyTorch *drop* probability. The paper's "dropout of 0.7" comes from a
  TensorFlow implementation, where ``tf.nn.dropout`` took ``keep_prob``; the authors' PyTorch port
  carries the comment ``# 1 - 0.7`` next to its dropout rate. We therefore read 0.7 as a keep
  probability: the default drop rate is **0.3** (configurable; ``dropout=0.7`` gives the other reading).
* ``init``: ``trunc_normal`` (default, the paper's: conv weights ~ N(0, 0.1^2) truncated at +-2 sigma
  like ``tf.truncated_normal``, conv biases 0) or ``default`` (PyTorch's Kaiming-uniform).
  Fully connected layers keep PyTorch's default initialisation in both cases.
* ``fc_init`` (every network): the FC layers' weights. ``default`` is PyTorch's (uniform, bound
  1/sqrt(fan_in)); ``glorot`` is TensorFlow's dense-layer default (Glorot-uniform, biases 0), which
  the paper's TensorFlow implementation would have had; ``kaiming`` is He-normal for ReLU
  (std sqrt(2 / fan_in), biases 0). PyTorch's default scales the signal's std by about
  sqrt(1/6) ~ 0.41 per ReLU layer, so after NBV-Net's five FC layers the initial logits are
  nearly equal.

These modules are the reference. Faster ways to compute the same functions (fused C++ kernels,
pool-before-activation) live in :mod:`nbv.kernels`, which reads these modules' parameters and is
entered through :func:`nbv.kernels.accelerate`; nothing here imports it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from . import NUM_CLASSES
from .io import NBVError

GRID = 32


def init_conv(module: nn.Module, init: str) -> None:
    """Initialise the conv layers of ``module`` (``trunc_normal`` sigma 0.1 | ``default``)."""
    if init == "default":
        return
    if init != "trunc_normal":
        raise NBVError(f"model.init={init!r}: expected 'trunc_normal' or 'default'")
    for m in module.modules():
        if isinstance(m, nn.Conv3d):
            nn.init.trunc_normal_(m.weight, mean=0.0, std=0.1, a=-0.2, b=0.2)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


FC_INITS = ("default", "glorot", "kaiming")


def init_fc(module: nn.Module, init: str) -> None:
    """Initialise the Linear layers of ``module`` (``default`` | ``glorot`` | ``kaiming``)."""
    if init not in FC_INITS:
        raise NBVError(f"model.fc_init={init!r}: expected one of {', '.join(FC_INITS)}")
    if init == "default":
        return
    for m in module.modules():
        if isinstance(m, nn.Linear):
            if init == "glorot":
                nn.init.xavier_uniform_(m.weight)
            else:
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            nn.init.zeros_(m.bias)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


class NBVNet(nn.Module):
    """NBV-Net (Mendoza et al.): three blocks conv -> ReLU -> max-pool, then five FC layers.

    ``stride=1`` (default): the authors' released network, Conv3d(k3, stride 1, pad 1) x3 each
    followed by ReLU and MaxPool(2): 32 -> 16 -> 8 -> 4, flatten 8 * 4^3 = 512.
    ``stride=2``: the paper's text C(10,3,2)-P(2)-C(12,3,2)-P(2)-C(8,3,2)-P(2) (pad 1):
    32 -> 16 -> 8 -> 4 -> 2 -> 1 -> the last 2x2x2 pool sees a 1^3 map, so it uses
    ``ceil_mode=True`` (a 1^3 max is the identity), flatten 8.
    Then FC 1500 -> 500 -> 100 -> 50 -> 14 with ReLU and dropout after every FC layer but the last,
    and dropout after the last convolutional block (the paper's text; ``conv_dropout``).
    """

    def __init__(self, stride: int = 1, dropout: float = 0.3, conv_dropout: bool = True,
                 init: str = "trunc_normal", num_classes: int = NUM_CLASSES,
                 fc_init: str = "default"):
        super().__init__()
        if stride not in (1, 2):
            raise NBVError(f"model.stride={stride}: NBV-Net is defined for stride 1 or 2")
        self.stride = stride
        self.conv1 = nn.Conv3d(1, 10, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv3d(10, 12, 3, stride=stride, padding=1)
        self.conv3 = nn.Conv3d(12, 8, 3, stride=stride, padding=1)
        self.pool = nn.MaxPool3d(2, ceil_mode=(stride == 2))
        self.conv_drop = nn.Dropout(dropout if conv_dropout else 0.0)
        side = GRID // 8 if stride == 1 else 1
        self.flat = 8 * side ** 3
        self.fc1 = nn.Linear(self.flat, 1500)
        self.fc2 = nn.Linear(1500, 500)
        self.fc3 = nn.Linear(500, 100)
        self.fc4 = nn.Linear(100, 50)
        self.fc5 = nn.Linear(50, num_classes)
        self.drop = nn.Dropout(dropout)
        init_conv(self, init)
        init_fc(self, fc_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.pool(F.relu(self.conv1(x)))
        x = self.pool(F.relu(self.conv2(x)))
        x = self.pool(F.relu(self.conv3(x)))
        x = self.conv_drop(x).flatten(1)
        for fc in (self.fc1, self.fc2, self.fc3, self.fc4):
            x = self.drop(F.relu(fc(x)))
        return self.fc5(x)


def nbvnet_stride2(**kw) -> NBVNet:
    """NBV-Net as the paper's text writes it (stride-2 convolutions)."""
    kw.pop("stride", None)
    return NBVNet(stride=2, **kw)


class VoxNet(nn.Module):
    """VoxNet (Maturana & Scherer, IROS 2015): Conv3d(32, k5, s2) -> LeakyReLU(0.1) -> Dropout(0.2)
    -> Conv3d(32, k3, s1) -> LeakyReLU(0.1) -> MaxPool(2) -> Dropout(0.3) -> FC 128 -> ReLU ->
    Dropout(0.4) -> FC 14 (VoxNet's published layout and rates). 32 -> 14 -> 12 -> 6: flatten
    32 * 6^3 = 6912."""

    def __init__(self, dropout: tuple[float, float, float] | list[float] = (0.2, 0.3, 0.4),
                 init: str = "trunc_normal", num_classes: int = NUM_CLASSES,
                 negative_slope: float = 0.1, fc_init: str = "default"):
        super().__init__()
        if isinstance(dropout, (int, float)):
            dropout = (dropout,) * 3
        if len(dropout) != 3:
            raise NBVError(f"model.dropout={dropout}: VoxNet takes one rate or three")
        self.slope = negative_slope
        self.conv1 = nn.Conv3d(1, 32, 5, stride=2)
        self.conv2 = nn.Conv3d(32, 32, 3, stride=1)
        self.pool = nn.MaxPool3d(2)
        self.drop1, self.drop2, self.drop3 = (nn.Dropout(float(p)) for p in dropout)
        self.fc1 = nn.Linear(32 * 6 ** 3, 128)
        self.fc2 = nn.Linear(128, num_classes)
        init_conv(self, init)
        init_fc(self, fc_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.drop1(F.leaky_relu(self.conv1(x), self.slope))
        x = self.pool(F.leaky_relu(self.conv2(x), self.slope))
        x = self.drop2(x).flatten(1)
        x = self.drop3(F.relu(self.fc1(x)))
        return self.fc2(x)


class FCNet(nn.Module):
    """Flatten 32^3 -> FC 1500 -> 750 -> 100 -> 50 -> 14, ReLU + dropout after each hidden layer."""

    def __init__(self, dropout: float = 0.3, num_classes: int = NUM_CLASSES,
                 init: str = "default", hidden=(1500, 750, 100, 50), fc_init: str = "default"):
        super().__init__()
        if init not in ("default", "trunc_normal"):
            raise NBVError(f"model.init={init!r}: expected 'trunc_normal' or 'default'")
        sizes = [GRID ** 3, *hidden]
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.out = nn.Linear(sizes[-1], num_classes)
        self.drop = nn.Dropout(dropout)
        init_fc(self, fc_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.flatten(1)
        for fc in self.hidden:
            x = self.drop(F.relu(fc(x)))
        return self.out(x)


MODELS = {"nbvnet": NBVNet, "nbvnet_stride2": nbvnet_stride2, "voxnet": VoxNet, "fc": FCNet}
"""Network name (``model.name`` of ``conf/model/<name>.yaml``) -> constructor."""


def build(name: str, **kw) -> nn.Module:
    """Build a model by name (the Hydra configs use ``_target_`` instead). ``fast``, a key of
    checkpoints written before the speed code moved to :mod:`nbv.kernels`, is ignored."""
    if name not in MODELS:
        raise NBVError(f"unknown model {name!r}: choose one of {', '.join(MODELS)}")
    kw.pop("fast", None)
    return MODELS[name](**kw)


__all__ = ["NBVNet", "VoxNet", "FCNet", "nbvnet_stride2", "build", "count_parameters", "MODELS"]
