"""The three networks of the paper's comparison: NBV-Net, VoxNet and a fully connected baseline.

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
* ``fast`` (default True) only changes how the same function is computed:
  max-pooling before the (monotone) ReLU / LeakyReLU, which is the same maths since
  ``max(relu(a), relu(b)) == relu(max(a, b))``; and for NBV-Net's one-channel first layer a fused
  convolution + pooling + ReLU (:class:`Conv1PoolReLU`, forward and backward). ``fast=False`` is the
  plain reference module (conv -> activation -> pool, stock operators); the tests check the two give
  the same outputs and gradients within float32 tolerance. The state dicts are identical.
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


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# --------------------------------------------------------------------------------------------
# Fused first layer of NBV-Net: Conv3d(1 -> C, k3, s1, p1) -> MaxPool3d(2) -> ReLU
# --------------------------------------------------------------------------------------------
# A one-channel 3x3x3 convolution followed by 2x2x2 max-pooling is rewritten exactly as a
# space-to-depth: the zero-padded 34^3 input becomes 8 channels of 17^3 (the 2x2x2 phases), and the
# C x 8 convolution outputs inside each pooling window (sub-position s) become one 2x2x2
# convolution with 8 input and 8*C output channels, whose weights are the 3^3 kernel placed at
# offset s inside a 4^3 window (zeros elsewhere). Then a max over the 8 sub-positions, + bias, ReLU.
# The 8*C-channel convolution runs 2.2x faster in oneDNN than the 1-channel one despite its zeros,
# and the backward needs only the (small) phase tensor and a uint8 argmax instead of the
# 32^3 x C activation: weight gradient = one convolution-backward-weight, folded back through the
# differentiable weight expansion.

def _phase_index(device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    s = torch.arange(2, device=device).view(2, 1, 1)
    d = torch.arange(2, device=device).view(1, 2, 1)
    k = torch.arange(2, device=device).view(1, 1, 2)
    i1 = 2 * k + d - s + 1                      # (s, d, K) -> index into the kernel padded to 5
    iz = i1.view(2, 1, 1, 2, 1, 1, 2, 1, 1)
    iy = i1.view(1, 2, 1, 1, 2, 1, 1, 2, 1)
    ix = i1.view(1, 1, 2, 1, 1, 2, 1, 1, 2)
    return iz, iy, ix


def expand_weight(weight: torch.Tensor) -> torch.Tensor:
    """(C, 1, 3, 3, 3) kernel -> (8C, 8, 2, 2, 2) space-to-depth kernel (differentiable)."""
    c = weight.shape[0]
    wp = F.pad(weight.reshape(c, 3, 3, 3), (1, 1, 1, 1, 1, 1))       # (C, 5, 5, 5)
    iz, iy, ix = _phase_index(weight.device)
    w = wp[:, iz, iy, ix]                       # (C, sz, sy, sx, dz, dy, dx, Kz, Ky, Kx)
    return w.reshape(c * 8, 8, 2, 2, 2)


def space_to_depth(x: torch.Tensor) -> torch.Tensor:
    """(B, 1, D, H, W) even sizes -> zero-pad 1 -> (B, 8, D/2+1, H/2+1, W/2+1), channels_last_3d."""
    b, _, d, h, w = x.shape
    xp = F.pad(x, (1, 1, 1, 1, 1, 1))
    d2, h2, w2 = (d + 2) // 2, (h + 2) // 2, (w + 2) // 2
    xs = xp.reshape(b, d2, 2, h2, 2, w2, 2).permute(0, 1, 3, 5, 2, 4, 6).reshape(b, d2, h2, w2, 8)
    return xs.permute(0, 4, 1, 2, 3)           # logical (B, 8, ...), physical channels-last


class _S2DConvPool(torch.autograd.Function):
    """max over the 8 sub-positions of conv3d(xs, w80); grads for w80 only (xs is data).

    Works on the physical channels-last layout throughout: y is (B, d, h, w, C, 8) in memory, the
    max is an ``amax`` over the innermost 8, and the argmax is kept as a one-hot byte mask (the
    *first* maximal sub-position, as ``max_pool3d`` picks it: equal values are common on real grids,
    whose large constant regions give bit-identical convolution outputs). The 8 bytes of a window's
    equality mask read as one little-endian int64, ``v & -v`` keeps its lowest set byte, whose
    position is log2(.) / 8 (exact in float64).
    """

    @staticmethod
    def forward(ctx, xs: torch.Tensor, w80: torch.Tensor):
        y = F.conv3d(xs, w80)                   # (B, 8C, d, h, w), channels-last in memory
        b, c8, d, h, w = y.shape
        c = c8 // 8
        yp = y.permute(0, 2, 3, 4, 1)
        if not yp.is_contiguous():
            yp = yp.contiguous()
        yv = yp.view(b, d, h, w, c, 8)
        m = yv.amax(-1)                         # (B, d, h, w, C) contiguous
        if ctx.needs_input_grad[1]:
            eq = (yv == m.unsqueeze(-1)).view(torch.int64)      # (B, d, h, w, C, 1)
            first = (eq & eq.neg()).to(torch.float64)           # exactly 2 ** (8 k)
            k = first.log2_().div_(8).to(torch.uint8)           # k: first maximal sub-position
            ctx.save_for_backward(xs, w80, k)
        return m.permute(0, 4, 1, 2, 3)         # logical (B, C, d, h, w), channels-last

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        xs, w80, k = ctx.saved_tensors
        b, d, h, w, c, _ = k.shape
        gp = g.permute(0, 2, 3, 4, 1).reshape(b, d, h, w, c, 1)   # no copy if channels-last
        gy = torch.zeros((b, d, h, w, c, 8), dtype=g.dtype, device=g.device)
        gy.scatter_(5, k.long(), gp)            # the first maximal sub-position gets the grad
        gy = gy.view(b, d, h, w, c * 8).permute(0, 4, 1, 2, 3)
        # under autocast the forward convolved bf16 copies: the backward does likewise
        _, gw, _ = torch.ops.aten.convolution_backward(
            gy, xs.to(gy.dtype), w80.to(gy.dtype), None, [1, 1, 1], [0, 0, 0], [1, 1, 1], False,
            [0, 0, 0], 1, [False, True, False])
        return None, gw.to(w80.dtype)


def act_dropout(x: torch.Tensor, drop: nn.Dropout, slope: float = 0.0,
                fast: bool = True) -> torch.Tensor:
    """``drop(leaky_relu(x, slope))`` (``slope=0``: ReLU). In training mode, for float32 or
    bfloat16 CPU activations that need a gradient, one fused pass of the C kernel in
    :mod:`nbv.train_kernels` (PyTorch's ``bernoulli_`` mask alone costs ~1/5 of a VoxNet step)."""
    if fast and drop.training and 0.0 < drop.p < 1.0 and x.device.type == "cpu" \
            and x.dtype in (torch.float32, torch.bfloat16) and x.requires_grad:
        from . import train_kernels

        if train_kernels.dropout_available():
            return train_kernels.LeakyDropout.apply(x, drop.p, slope)
    return drop(F.leaky_relu(x, slope) if slope else F.relu(x))


def conv(x: torch.Tensor, layer: nn.Conv3d) -> torch.Tensor:
    """``layer(x)``; for small inference batches on the CPU it calls oneDNN directly (PyTorch's
    heuristic sends batch-1 3-D convolutions to its slow im2col kernel: 1.7 ms against 0.4 ms for
    NBV-Net's second layer). Same operator as ``F.conv3d`` uses for large batches."""
    if x.shape[0] < 16 and not torch.is_grad_enabled() and x.device.type == "cpu" \
            and x.dtype == torch.float32 and torch.backends.mkldnn.is_available() \
            and not torch.is_autocast_enabled("cpu") and layer.padding_mode == "zeros" \
            and layer.groups == 1:
        return torch.ops.aten.mkldnn_convolution(
            x, layer.weight, layer.bias, list(layer.padding), list(layer.stride),
            list(layer.dilation), 1)
    return layer(x)


def conv1_pool_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                    kernel: str = "auto") -> torch.Tensor:
    """relu(max_pool3d(conv3d(x, weight, bias, padding=1), 2)) for one input channel, fused.

    ``kernel``: ``auto`` uses the C kernel of :mod:`nbv.train_kernels` for float32 CPU tensors of
    width 32 when it can be built, else the space-to-depth PyTorch path (``s2d``, any dtype and
    device). Returns a channels-last (B, C, D/2, H/2, W/2) tensor.
    """
    if kernel == "auto" and x.device.type == "cpu" and x.dtype == torch.float32 \
            and weight.dtype == torch.float32 and x.shape[-1] == 32 and weight.shape[0] <= 64 \
            and not torch.is_autocast_enabled("cpu"):
        from . import train_kernels

        if train_kernels.available():
            return train_kernels.Fused1.apply(x, weight, bias)
    xs = space_to_depth(x)
    m = _S2DConvPool.apply(xs, expand_weight(weight))
    return torch.relu(m + bias.view(1, -1, 1, 1, 1))


class Conv1PoolReLU(nn.Module):
    """Drop-in for ``relu(pool(conv(x)))`` of a 1-channel Conv3d(k3, s1, p1) + MaxPool3d(2)."""

    def __init__(self, conv: nn.Conv3d):
        super().__init__()
        self.conv = conv

    def forward(self, x):
        if x.shape[1] != 1 or x.requires_grad or any(s % 2 for s in x.shape[2:]):
            return F.relu(F.max_pool3d(self.conv(x), 2))
        return conv1_pool_relu(x, self.conv.weight, self.conv.bias)


# --------------------------------------------------------------------------------------------
# NBV-Net
# --------------------------------------------------------------------------------------------

class NBVNet(nn.Module):
    """NBV-Net (Mendoza et al.).

    ``stride=1`` (default): the authors' released network, Conv3d(k3, stride 1, pad 1) x3 each
    followed by ReLU and MaxPool(2): 32 -> 16 -> 8 -> 4, flatten 8 * 4^3 = 512.
    ``stride=2``: the paper's text C(10,3,2)-P(2)-C(12,3,2)-P(2)-C(8,3,2)-P(2) (pad 1):
    32 -> 16 -> 8 -> 4 -> 2 -> 1 -> the last 2x2x2 pool sees a 1^3 map, so it uses
    ``ceil_mode=True`` (a 1^3 max is the identity), flatten 8.
    Then FC 1500 -> 500 -> 100 -> 50 -> 14 with ReLU and dropout after every FC layer but the last,
    and dropout after the last convolutional block (the paper's text; ``conv_dropout``).
    """

    def __init__(self, stride: int = 1, dropout: float = 0.3, conv_dropout: bool = True,
                 init: str = "trunc_normal", num_classes: int = NUM_CLASSES, fast: bool = True):
        super().__init__()
        if stride not in (1, 2):
            raise NBVError(f"model.stride={stride}: NBV-Net is defined for stride 1 or 2")
        self.stride, self.fast = stride, fast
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

    def features(self, x: torch.Tensor) -> torch.Tensor:
        if not self.fast:
            x = self.pool(F.relu(self.conv1(x)))
            x = self.pool(F.relu(self.conv2(x)))
            x = self.pool(F.relu(self.conv3(x)))
        else:
            if self.stride == 1 and x.shape[1] == 1 and not x.requires_grad \
                    and not any(s % 2 for s in x.shape[2:]):
                x = conv1_pool_relu(x, self.conv1.weight, self.conv1.bias)
            else:
                x = F.relu(self.pool(conv(x, self.conv1)))
            x = F.relu(self.pool(conv(x, self.conv2)))
            x = F.relu(self.pool(conv(x, self.conv3)))
        return self.conv_drop(x)

    def _one_grid_kernel(self, x: torch.Tensor) -> bool:
        """Whether this call is a single-grid CPU prediction the C inference kernel can run."""
        if not (self.fast and self.stride == 1 and not self.training
                and tuple(x.shape) == (1, 1, GRID, GRID, GRID) and x.dtype == torch.float32
                and x.device.type == "cpu" and not torch.is_grad_enabled()
                and not torch.is_autocast_enabled("cpu")):
            return False
        from . import infer_kernels

        return infer_kernels.available()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self._one_grid_kernel(x):
            from . import infer_kernels

            return infer_kernels.nbvnet_forward(self, x)
        x = self.features(x).flatten(1)
        for fc in (self.fc1, self.fc2, self.fc3, self.fc4):
            x = act_dropout(fc(x), self.drop, fast=self.fast)
        return self.fc5(x)


def nbvnet_stride2(**kw) -> NBVNet:
    kw.pop("stride", None)
    return NBVNet(stride=2, **kw)


# --------------------------------------------------------------------------------------------
# VoxNet (Maturana & Scherer, IROS 2015)
# --------------------------------------------------------------------------------------------

class VoxNet(nn.Module):
    """Conv3d(32, k5, s2) -> LeakyReLU(0.1) -> Dropout(0.2) -> Conv3d(32, k3, s1) -> LeakyReLU(0.1)
    -> MaxPool(2) -> Dropout(0.3) -> FC 128 -> ReLU -> Dropout(0.4) -> FC 14 (VoxNet's published
    layout and rates). 32 -> 14 -> 12 -> 6: flatten 32 * 6^3 = 6912."""

    def __init__(self, dropout: tuple[float, float, float] | list[float] = (0.2, 0.3, 0.4),
                 init: str = "trunc_normal", num_classes: int = NUM_CLASSES, fast: bool = True,
                 negative_slope: float = 0.1):
        super().__init__()
        if isinstance(dropout, (int, float)):
            dropout = (dropout,) * 3
        if len(dropout) != 3:
            raise NBVError(f"model.dropout={dropout}: VoxNet takes one rate or three")
        self.fast, self.slope = fast, negative_slope
        self.conv1 = nn.Conv3d(1, 32, 5, stride=2)
        self.conv2 = nn.Conv3d(32, 32, 3, stride=1)
        self.pool = nn.MaxPool3d(2)
        self.drop1, self.drop2, self.drop3 = (nn.Dropout(float(p)) for p in dropout)
        self.fc1 = nn.Linear(32 * 6 ** 3, 128)
        self.fc2 = nn.Linear(128, num_classes)
        init_conv(self, init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fast:
            x = act_dropout(conv(x, self.conv1), self.drop1, self.slope)
            x = act_dropout(self.pool(conv(x, self.conv2)), self.drop2, self.slope).flatten(1)
            x = act_dropout(self.fc1(x), self.drop3)
        else:
            x = self.drop1(F.leaky_relu(self.conv1(x), self.slope))
            x = self.pool(F.leaky_relu(self.conv2(x), self.slope))
            x = self.drop2(x).flatten(1)
            x = self.drop3(F.relu(self.fc1(x)))
        return self.fc2(x)


# --------------------------------------------------------------------------------------------
# Fully connected baseline
# --------------------------------------------------------------------------------------------

class FCNet(nn.Module):
    """Flatten 32^3 -> FC 1500 -> 750 -> 100 -> 50 -> 14, ReLU + dropout after each hidden layer."""

    def __init__(self, dropout: float = 0.3, num_classes: int = NUM_CLASSES,
                 init: str = "default", fast: bool = True, hidden=(1500, 750, 100, 50)):
        super().__init__()
        if init not in ("default", "trunc_normal"):
            raise NBVError(f"model.init={init!r}: expected 'trunc_normal' or 'default'")
        sizes = [GRID ** 3, *hidden]
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.out = nn.Linear(sizes[-1], num_classes)
        self.drop = nn.Dropout(dropout)
        self.fast = fast

    def bf16_shadow_weights(self) -> list[nn.Parameter]:
        """Weights worth a bfloat16 shadow under ``train.precision=bf16`` (see
        :mod:`nbv.optim`): the 32768 x 1500 first layer, 97% of the parameters."""
        return [self.hidden[0].weight]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.flatten(1)
        for i, fc in enumerate(self.hidden):
            sh = None
            if i == 0 and self.fast and self.training and not x.requires_grad \
                    and torch.is_autocast_enabled("cpu") \
                    and torch.get_autocast_dtype("cpu") == torch.bfloat16:
                from .optim import ShadowLinear, shadow_of

                sh = shadow_of(fc.weight)
                if sh is not None:
                    y = ShadowLinear.apply(x, fc.weight, fc.bias, sh)
            if sh is None:
                y = fc(x)
            x = act_dropout(y, self.drop, fast=self.fast)
        return self.out(x)


MODELS = {"nbvnet": NBVNet, "nbvnet_stride2": nbvnet_stride2, "voxnet": VoxNet, "fc": FCNet}


def build(name: str, **kw) -> nn.Module:
    """Build a model by name (the Hydra configs use ``_target_`` instead)."""
    if name not in MODELS:
        raise NBVError(f"unknown model {name!r}: choose one of {', '.join(MODELS)}")
    return MODELS[name](**kw)


def loss_fn(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Plain cross-entropy on logits (mean over the batch)."""
    return F.cross_entropy(logits, labels)


__all__ = ["NBVNet", "VoxNet", "FCNet", "nbvnet_stride2", "build", "loss_fn", "count_parameters",
           "act_dropout", "conv1_pool_relu", "expand_weight", "space_to_depth", "MODELS"]
