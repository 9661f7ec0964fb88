"""A convolutional block relu(max_pool3d(conv3d(x, k3, s1, p1), 2)) whose backward starts from the
pooling positions (``src/pool_conv_backward.cpp``): NBV-Net's second and third blocks.

Stock autograd scatters the pooled gradient into a dense B x C x D x H x W tensor and runs
oneDNN's dense convolution backward over it, though at most one conv output in eight (the
window's maximum, and only where the pooled value is positive) carries a gradient. The kernel
visits just those outputs: for each, the weight gradient gains its gradient times the 3^3 x Cin
input patch and the input gradient gains it times the filter (8x fewer FLOPs than the dense
backward, more where ReLU zeroes a window). The forward is the stock one (oneDNN convolution,
``max_pool3d`` with its indices, ReLU: the same bits as the plain block), so only the order of the
backward's additions differs from stock autograd (the tests check ~1e-6 agreement). The batch is
split over ``torch.get_num_threads()`` threads; their float64 weight-gradient partials are summed
in a fixed order; each example's input gradient is computed by one thread alone.
"""

from __future__ import annotations

import ctypes

import torch
import torch.nn.functional as F

from .build import LazyLibrary, batch_chunks, run_parallel


def _declare(lib: ctypes.CDLL) -> None:
    P, I = ctypes.c_void_p, ctypes.c_int
    lib.pcb_vector_width.argtypes = []
    lib.pcb_vector_width.restype = I
    lib.pcb_backward.argtypes = [P, I, I, I, I, I, P, I, I, P, P, P, P, P, P]
    lib.pcb_backward.restype = I


_LIB = LazyLibrary("pool_conv_backward", _declare, "NBV-Net sparse block backward kernel")
MAX_VECTORS = 8


def available() -> bool:
    """Whether the C kernel is built (building it on the first call)."""
    return _LIB.get() is not None


def _is_pool2(pool: torch.nn.MaxPool3d) -> bool:
    """Whether ``pool`` is ``max_pool3d(., 2)``: 2^3 windows, stride 2, no padding, floor mode."""
    def three(v):
        return tuple(v) if isinstance(v, (tuple, list)) else (v,) * 3
    return (three(pool.kernel_size), three(pool.stride or pool.kernel_size), three(pool.padding),
            three(pool.dilation), pool.ceil_mode) == ((2,) * 3, (2,) * 3, (0,) * 3, (1,) * 3, False)


def applies(x: torch.Tensor, layer: torch.nn.Conv3d, pool: torch.nn.MaxPool3d | None = None) -> bool:
    """Whether :class:`ConvPoolReLU` computes ``relu(pool(layer(x)))`` (``pool`` default
    ``max_pool3d(., 2)``) for this input: a float32 CPU training step (gradients wanted, no
    autocast) through a 3^3 stride-1 padding-1 convolution with even spatial sizes and a 2^3
    stride-2 pool, and the kernel built."""
    if pool is not None and not _is_pool2(pool):
        return False
    w = layer.weight
    if not (torch.is_grad_enabled() and (x.requires_grad or w.requires_grad)):
        return False
    if x.device.type != "cpu" or x.dtype != torch.float32 or w.dtype != torch.float32 \
            or torch.is_autocast_enabled("cpu") or x.dim() != 5 or layer.groups != 1:
        return False
    if tuple(layer.kernel_size) != (3, 3, 3) or tuple(layer.stride) != (1, 1, 1) \
            or tuple(layer.padding) != (1, 1, 1) or tuple(layer.dilation) != (1, 1, 1) \
            or layer.padding_mode != "zeros" or layer.bias is None:
        return False
    if any(s % 2 for s in x.shape[2:]) or not available():
        return False
    return -(-3 * x.shape[1] // _LIB.get().pcb_vector_width()) <= MAX_VECTORS


def backward(x: torch.Tensor, weight: torch.Tensor, g: torch.Tensor, out: torch.Tensor,
             idx: torch.Tensor, want_dx: bool):
    """x (B, D, H, W, Cin) float32; g, out (B, D/2, H/2, W/2, Cout) float32, idx the same int64.
    -> (dx (B, D, H, W, Cin) float32 or None, dw (Cout, Cin, 3, 3, 3) float32, db (Cout))."""
    lib = _LIB.get()
    nb, d, h, w, cin = x.shape
    cout = weight.shape[0]
    vw = lib.pcb_vector_width()
    nv = -(-3 * cin // vw)
    rp = nv * vw
    wt = torch.zeros(cout, 9, rp, dtype=torch.float32)
    wt[:, :, :3 * cin] = weight.detach().permute(0, 2, 3, 4, 1).reshape(cout, 9, 3 * cin)
    dx = torch.empty_like(x) if want_dx else None
    chunks = batch_chunks(nb)
    parts = [(torch.zeros(cout, 9, rp, dtype=torch.float64),
              torch.zeros(cout, dtype=torch.float64)) for _ in chunks]
    xs, gs = d * h * w * cin * 4, (d // 2) * (h // 2) * (w // 2) * cout

    def part(k: int, a: int, b: int):
        dw, db = parts[k]
        rc = lib.pcb_backward(x.data_ptr() + a * xs, b - a, d, h, w, cin, wt.data_ptr(), cout, nv,
                              g.data_ptr() + a * gs * 4, out.data_ptr() + a * gs * 4,
                              idx.data_ptr() + a * gs * 8,
                              dx.data_ptr() + a * xs if dx is not None else None,
                              dw.data_ptr(), db.data_ptr())
        if rc != 0:
            raise RuntimeError(f"pool_conv_backward: {nv} vectors per row unsupported")

    run_parallel(part, [(k, a, b) for k, (a, b) in enumerate(chunks)])
    dw, db = parts[0]
    for pw, pb in parts[1:]:
        dw += pw
        db += pb
    dw = dw[:, :, :3 * cin].reshape(cout, 3, 3, 3, cin).permute(0, 4, 1, 2, 3)
    return dx, dw.to(torch.float32).contiguous(), db.to(torch.float32)


def _channels_last(t: torch.Tensor) -> torch.Tensor:
    """(B, C, D, H, W) -> its (B, D, H, W, C) contiguous view or copy."""
    return t.permute(0, 2, 3, 4, 1).contiguous()


class ConvPoolReLU(torch.autograd.Function):
    """relu(max_pool3d(conv3d(x, weight, bias, padding=1), 2)) for x (B, Cin, D, H, W) float32
    CPU; gradients for x, weight and bias by the sparse kernel. The output keeps the layout the
    stock operators give it (channels-last for a channels-last x)."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        y = F.conv3d(x, weight, bias, padding=1)
        pooled, idx = F.max_pool3d(y, 2, return_indices=True)
        out = F.relu(pooled)
        ctx.save_for_backward(x, weight, idx, out)
        return out

    @staticmethod
    def backward(ctx, g):
        x, weight, idx, out = ctx.saved_tensors
        dx, dw, db = backward(_channels_last(x), weight, _channels_last(g), _channels_last(out),
                              _channels_last(idx), ctx.needs_input_grad[0])
        dxl = dx.permute(0, 4, 1, 2, 3) if dx is not None else None
        return dxl, dw, db
