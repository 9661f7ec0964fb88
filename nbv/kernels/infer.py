"""One-grid NBV-Net inference in one C call: the whole stride-1 network (3 x conv + pool + ReLU,
5 FC layers) on a single 32^3 grid, for the planner's decision and the benchmark's prediction.

Why: at batch 1 the eager network is dominated by per-operator overhead and by PyTorch sending
batch-1 3-D convolutions to its slow im2col kernel (``aten::slow_conv3d_forward``: about 70 % of
the plain forward). Here every convolution is computed straight from a zero-padded planar buffer
in register tiles of output channels x vectors of x positions (weights broadcast), sized by the
vector width the machine has: 16 floats with AVX-512, 8 with AVX2 (``nbvnet_lanes``; the tiles
are chosen so that the accumulators fit the 32 or 16 vector registers). The 4 conv rows of a
pooling window are max-pooled, biased and ReLU'd into the next layer's padded buffer. The FC
layers read their input as the list of its nonzero entries (after a ReLU most are exactly 0,
whose products add exactly nothing) against weights packed input by input in chunks of 8
vectors of outputs, so a decision reads only the weight columns it needs. The work of each layer
is split over the threads (one extra ``std::thread`` per call, spin barriers between layers);
every output is computed by one thread in one order, so 1 and 2 threads give the same bytes, and
so do the 8- and 16-lane builds.

Exactly the module's maths in eval mode (dropout off): conv value = 27·C products + bias,
``max_pool3d(2)``, ReLU, ``Linear`` = W x + b; only the order of floating-point additions differs
(max and bias commute exactly). The tests check it against the plain module.

Source ``src/nbvnet_infer.cpp``, built by :mod:`nbv.kernels.build`; without a compiler, or with the
kernels switched off, :func:`available` is False.
"""

from __future__ import annotations

import ctypes
import threading

import numpy as np
import torch
from torch.utils.weak import WeakIdKeyDictionary

from .build import LazyLibrary


def _declare(lib: ctypes.CDLL) -> None:
    lib.nbvnet_forward.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_int]
    lib.nbvnet_forward_prob.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_int]
    lib.nbvnet_lanes.restype = ctypes.c_int


_LIB = LazyLibrary("nbvnet_infer", _declare, "NBV-Net inference kernel")


def available() -> bool:
    """Whether the inference kernel is built (building it on the first call)."""
    return _LIB.get() is not None


def lanes() -> int | None:
    """Float lanes of the vectors the built kernel uses (16: AVX-512, 8: AVX2 or generic), the
    machine's part of the rule; None where it is not built."""
    lib = _LIB.get()
    return None if lib is None else int(lib.nbvnet_lanes())


class _Net(ctypes.Structure):
    _fields_ = ([(n, ctypes.c_void_p) for n in ("w1", "b1", "w2", "b2", "w3", "b3")]
                + [("fw", ctypes.c_void_p * 5), ("fb", ctypes.c_void_p * 5),
                   ("fin", ctypes.c_int * 5), ("fout", ctypes.c_int * 5)]
                + [(n, ctypes.c_void_p) for n in ("p1", "p2", "p3", "feat")]
                + [("h", ctypes.c_void_p * 4)])


def _chunks(n: int, ch: int) -> int:
    return (n + ch - 1) // ch


class PackedNBVNet:
    """A stride-1 NBV-Net's weights repacked for the kernel, with its workspaces.

    ``key`` identifies the weights it was packed from (parameter storage and version counters):
    :func:`nbvnet_forward` repacks when the module's weights have changed since.
    """

    def __init__(self, model, lib: ctypes.CDLL | None = None):
        """``lib``: another build of the kernel (the tests run the 16-lane build on any x86
        machine); by default the one :func:`available` built for this machine."""
        self.lib = lib or _LIB.get()
        convs = (model.conv1, model.conv2, model.conv3)
        want = ((1, 10), (10, 12), (12, 8))
        for c, (i, o) in zip(convs, want):
            if (c.in_channels, c.out_channels, c.kernel_size, c.stride, c.padding) != \
                    (i, o, (3, 3, 3), (1, 1, 1), (1, 1, 1)):
                raise ValueError("the kernel runs the stride-1 NBV-Net (10/12/8 channels) only")
        fcs = (model.fc1, model.fc2, model.fc3, model.fc4, model.fc5)
        if fcs[0].in_features != 512:
            raise ValueError("fc1 must read the 8 x 4^3 features")
        self.key = weights_key(model)
        keep = []

        def arr(a: np.ndarray) -> int:
            a = aligned(a)
            keep.append(a)
            return a.ctypes.data

        net = _Net()
        for k, c in enumerate(convs, 1):
            w = c.weight.detach().cpu().numpy()                       # (O, C, 3, 3, 3)
            setattr(net, f"w{k}", arr(w.reshape(w.shape[0], w.shape[1], 27).transpose(1, 2, 0)))
            setattr(net, f"b{k}", arr(c.bias.detach().cpu().numpy()))
        ch = 8 * self.lib.nbvnet_lanes()            # outputs per chunk of the FC weights
        if fcs[4].out_features > ch or max(f.in_features for f in fcs) > 2048:
            raise ValueError(f"the kernel runs at most {ch} classes and 2048 FC inputs")
        for i, f in enumerate(fcs):
            w = f.weight.detach().cpu().numpy()
            n_out, n_in = w.shape
            nc = _chunks(n_out, ch)
            wp = np.zeros((nc * ch, n_in), np.float32)
            wp[:n_out] = w
            bp = np.zeros(nc * ch, np.float32)
            bp[:n_out] = f.bias.detach().cpu().numpy()
            # [chunk][in][ch]: the weights of one input for one chunk of outputs are contiguous
            net.fw[i] = arr(wp.reshape(nc, ch, n_in).transpose(0, 2, 1))
            net.fb[i] = arr(bp)
            net.fin[i], net.fout[i] = n_in, n_out
        net.p1 = arr(np.zeros(34 ** 3, np.float32))
        net.p2 = arr(np.zeros(10 * 18 ** 3, np.float32))
        net.p3 = arr(np.zeros(12 * 10 ** 3, np.float32))
        net.feat = arr(np.zeros(512, np.float32))
        for i, f in enumerate(fcs[:4]):
            net.h[i] = arr(np.zeros(_chunks(f.out_features, ch) * ch, np.float32))
        self.n_classes = fcs[4].out_features
        self.net, self._keep, self.lock = net, keep, threading.Lock()
        self._ref = ctypes.byref(net)

    def __call__(self, grid: np.ndarray, threads: int | None = None) -> np.ndarray:
        """Logits (n_classes,) float32 of one (32, 32, 32) grid (z, y, x) of probabilities."""
        return self._forward(self.lib.nbvnet_forward, grid, np.float32, threads)

    def from_prob(self, prob: np.ndarray, threads: int | None = None) -> np.ndarray:
        """Logits of an occupancy-probability grid (float64), quantised as the training grids are
        (``dequantise(quantise(prob))``, bit for bit) while it is copied in."""
        return self._forward(self.lib.nbvnet_forward_prob, prob, np.float64, threads)

    def _forward(self, fn, grid: np.ndarray, dtype, threads: int | None) -> np.ndarray:
        g = np.ascontiguousarray(grid, dtype)
        if g.size != 32 ** 3:
            raise ValueError(f"grid of {g.size} values: expected 32^3")
        out = np.empty(self.n_classes, np.float32)
        t = torch.get_num_threads() if threads is None else threads
        with self.lock:
            fn(self._ref, g.__array_interface__["data"][0], out.__array_interface__["data"][0],
               int(t))
        return out


def aligned(a: np.ndarray, align: int = 64) -> np.ndarray:
    """A float32 C-contiguous copy of ``a`` whose data start on an ``align``-byte boundary (a
    cache line; NumPy aligns to 16)."""
    a = np.asarray(a, np.float32)
    raw = np.empty(a.size * 4 + align, np.uint8)
    off = -raw.ctypes.data % align
    out = raw[off:off + a.size * 4].view(np.float32).reshape(a.shape)
    out[...] = a
    return out


def weights_key(model) -> tuple:
    return tuple((p.data_ptr(), p._version) for p in model.parameters())


_PACKED = WeakIdKeyDictionary()     # model -> PackedNBVNet (kept off the module: it pickles)


def packed_for(model) -> PackedNBVNet:
    """The model's packed weights, repacked when its parameters changed since."""
    packed = _PACKED.get(model)
    if packed is None or packed.key != weights_key(model):
        packed = PackedNBVNet(model)
        _PACKED[model] = packed
    return packed


def nbvnet_forward(model, x: torch.Tensor) -> torch.Tensor:
    """Logits (1, n_classes) of ``model`` (a stride-1 NBV-Net in eval mode) on x (1, 1, 32^3)."""
    out = packed_for(model)(x.detach().reshape(32, 32, 32).contiguous().numpy())
    return torch.from_numpy(out)[None]
