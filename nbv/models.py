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
entered through :func:`nbv.kernels.accelerate`; nothing here imports it. Beside this file,
:mod:`nbv.models_numpy` runs the stride-1 NBV-Net's forward in NumPy from these modules' weights
(for ``nbv plan``, which does not import PyTorch).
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
    """Flatten 32^3 -> FC 1500 -> 750 -> 100 -> 50 -> 14, ReLU + dropout after each hidden layer.

    ``init`` sets the other networks' conv layers and has nothing to act on here: it is checked
    and accepted, so that one ``model.init=`` override applies to a sweep over every network;
    ``fc_init`` sets these layers."""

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


def view_rotations(classes: str = "even", n_classes: int = NUM_CLASSES) -> torch.Tensor:
    """(V, 3, 3) camera -> world rotations of the class views (columns: camera x, y, z in world),
    as :func:`nbv.geometry.viewsphere.look_at` gives them; the radius does not change them."""
    from .geometry.viewsphere import class_positions, poses

    _, rot = poses(class_positions(classes, int(n_classes), 1.0))
    return torch.as_tensor(rot, dtype=torch.float32)


class ViewNet(nn.Module):
    """Scores each candidate view from the grid *as that view sees it*: one shared network for all
    views, so what it learns about one direction holds for every other (NBV-Net and VoxNet must
    learn each class's direction from examples of that class).

    1. World frame (once per grid): Conv3d(1 -> ``width``, k3, pad 1) -> ReLU -> MaxPool(2):
       local surface features on a 16^3 map (arrays [x, y, z], centred on the object, which every
       view looks at).
    2. For each class view v the feature map is resampled (nearest cell) into v's camera frame:
       axes (depth along the optical axis, image y, image x), the same cube rotated, cells outside
       it zero. Columns along depth are parallel rays from the view (an orthographic
       approximation of the camera).
    3. Shared per view: Conv3d(k3, s2) x2 (``2 width`` channels) -> FC ``hidden`` -> FC 1, with
       the view's height above the ground (z of its unit direction: what a rotation about the
       vertical does not change) joining the FC input (``height=False`` leaves it out: the
       views then differ only by what their frames show).

    Output: (B, V) logits, like the other networks. Rotations come from the view sphere's class
    positions (``classes``, ``n_classes``: the data's ``viewsphere`` settings).
    """

    def __init__(self, classes: str = "even", n_classes: int = NUM_CLASSES, width: int = 8,
                 hidden: int = 128, dropout: float = 0.1, num_classes: int = NUM_CLASSES,
                 init: str = "default", fc_init: str = "default", height: bool = True):
        """One parameter per key of ``conf/model/viewnet.yaml`` (``instantiate`` passes them by
        name), hence nine parameters."""
        super().__init__()
        if int(n_classes) != int(num_classes):
            raise NBVError(f"model.n_classes={n_classes}: the networks have {num_classes} classes")
        rot = view_rotations(classes, n_classes)
        self.register_buffer("rot", rot, persistent=False)
        self.register_buffer("height", rot[:, 2, 2].neg().clone(), persistent=False)  # -zc.z
        w = int(width)
        self.conv0 = nn.Conv3d(1, w, 3, padding=1)
        self.pool = nn.MaxPool3d(2)
        self.conv1 = nn.Conv3d(w, 2 * w, 3, stride=2, padding=1)
        self.conv2 = nn.Conv3d(2 * w, 4 * w, 3, stride=2, padding=1)
        self.use_height = bool(height)
        self.fc1 = nn.Linear(4 * w * (GRID // 8) ** 3 + int(self.use_height), int(hidden))
        self.fc2 = nn.Linear(int(hidden), 1)
        self.drop = nn.Dropout(dropout)
        init_conv(self, init)
        init_fc(self, fc_init)
        self._index_cache: dict = {}

    def view_index(self, size: int, device) -> torch.Tensor:
        """(V, S^3) flat index into a map of side S (C order over [x, y, z]) for every cell
        (depth, y, x) of every view frame: the world cell nearest to R_v (x, y, depth), in
        normalised coordinates; S^3 (one past the map) where that point lies outside the cube."""
        key = (size, str(device))
        if key not in self._index_cache:
            t = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2 - 1
            d, yy, xx = torch.meshgrid(t, t, t, indexing="ij")
            cam = torch.stack([xx, yy, d], -1).reshape(-1, 3)                  # (S^3, 3)
            world = torch.einsum("vij,nj->vni", self.rot.double(), cam)        # (V, S^3, 3)
            ijk = torch.floor((world + 1) / 2 * size).long()
            inside = ((ijk >= 0) & (ijk < size)).all(-1)
            flat = (ijk[..., 0] * size + ijk[..., 1]) * size + ijk[..., 2]
            self._index_cache[key] = torch.where(inside, flat, size ** 3).to(device)
        return self._index_cache[key]

    def views(self, f: torch.Tensor) -> torch.Tensor:
        """(B, C, S, S, S) world-frame maps -> (B * V, C, S, S, S) the same in the view frames
        (nearest cell, zero outside the cube), view-major within each example."""
        b, c, s = f.shape[0], f.shape[1], f.shape[-1]
        idx = self.view_index(s, f.device)
        src = F.pad(f.reshape(b, c, -1), (0, 1))
        out = src[:, :, idx]                                                   # (B, C, V, S^3)
        return out.transpose(1, 2).reshape(b * idx.shape[0], c, s, s, s)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        f = self.pool(F.relu(self.conv0(x - 0.5)))
        y = self.views(f)
        y = F.relu(self.conv1(y))
        y = F.relu(self.conv2(y)).flatten(1)
        if self.use_height:
            y = torch.cat([y, self.height.to(y.dtype).repeat(b)[:, None]], 1)
        y = self.drop(F.relu(self.fc1(y)))
        return self.fc2(y).view(b, -1)


MODELS = {"nbvnet": NBVNet, "nbvnet_stride2": nbvnet_stride2, "voxnet": VoxNet, "fc": FCNet,
          "viewnet": ViewNet}
"""Network name (``model.name`` of ``conf/model/<name>.yaml``) -> constructor: one per entry of the
registry :data:`nbv.networks.NETWORKS` (tests/test_models.py checks the two agree)."""


def build(name: str, **kw) -> nn.Module:
    """Build a model by name (the Hydra configs use ``_target_`` instead). ``fast``, a key of
    checkpoints written before the speed code moved to :mod:`nbv.kernels`, is ignored."""
    if name not in MODELS:
        raise NBVError(f"unknown model {name!r}: choose one of {', '.join(MODELS)}")
    kw.pop("fast", None)
    return MODELS[name](**kw)


__all__ = ["NBVNet", "VoxNet", "FCNet", "ViewNet", "nbvnet_stride2", "build", "count_parameters",
           "MODELS"]
