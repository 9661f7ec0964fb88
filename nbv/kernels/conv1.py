"""NBV-Net's first layer on the CPU, fused: Conv3d(1 -> C, k3, s1, p1) + bias -> MaxPool3d(2) ->
ReLU, forward and weight/bias backward (``src/fused_conv1.cpp``).

The one-channel 3^3 convolution at 32^3 is NBV-Net's most expensive layer on a CPU, and stock
operators materialise a B x C x 32^3 activation (262 MB for a batch of 200). The kernel computes
the 8 conv outputs of every 2x2x2 pooling window in registers (one AVX-512 vector over 16 pooled
x positions, 10 channels at a time; with AVX2 two 8-float halves, so that the live vectors fit
its 16 registers: the forward takes both halves of 5 channels at once, each weight broadcast once
for the two, the backward each half alone, 4 channels at a time), keeps only the window maximum and
its position (uint8), and the backward accumulates the 27 weight gradients from the input rows
and that position. Every lane sees the same operations in the same order on both paths. The same maths as the reference:
the first maximal sub-position wins (as ``max_pool3d`` picks it); only the order of
floating-point additions differs (the tests check ~1e-6 agreement). The batch is split over
``torch.get_num_threads()`` threads; each chunk's float64 partial gradients are summed in a fixed
order, so results are deterministic for a given thread count.
"""

from __future__ import annotations

import ctypes

import torch

from .build import LazyLibrary, batch_chunks, run_parallel


def _declare_fused1(lib: ctypes.CDLL) -> None:
    P, I = ctypes.c_void_p, ctypes.c_int
    lib.fused1_forward.argtypes = [P, I, I, I, P, P, I, P, P, I, I]
    lib.fused1_backward.argtypes = [P, I, I, I, P, P, I, P, P]


_FUSED1 = LazyLibrary("fused_conv1", _declare_fused1, "NBV-Net fused first-layer kernel")


def available() -> bool:
    """Whether the C kernel is built (building it on the first call)."""
    return _FUSED1.get() is not None


def forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor):
    """x (B, D, H, W) float32 contiguous -> (out (B, D/2, H/2, W/2, C), idx uint8 same shape)."""
    nb, d, h, w = x.shape
    c = weight.shape[0]
    wt = weight.detach().reshape(c, 27).contiguous()
    bs = bias.detach().contiguous()
    out = torch.empty((nb, d // 2, h // 2, w // 2, c), dtype=torch.float32)
    idx = torch.empty((nb, d // 2, h // 2, w // 2, c), dtype=torch.uint8)
    per = (d // 2) * (h // 2) * (w // 2) * c

    def part(a: int, b: int, z0: int, z1: int):
        _FUSED1.get().fused1_forward(x.data_ptr() + a * d * h * w * 4, b - a, d, h, wt.data_ptr(),
                            bs.data_ptr(), c, out.data_ptr() + a * per * 4,
                            idx.data_ptr() + a * per, z0, z1)

    t = torch.get_num_threads()
    if nb >= t:
        run_parallel(part, [(a, b, 0, d // 2) for a, b in batch_chunks(nb)])
    else:   # a single grid (inference): split its z slabs over the threads
        edges = [round(i * (d // 2) / t) for i in range(t + 1)]
        run_parallel(part, [(a, a + 1, z0, z1) for a in range(nb)
                    for z0, z1 in zip(edges[:-1], edges[1:]) if z1 > z0])
    return out, idx


def backward(x: torch.Tensor, g: torch.Tensor, idx: torch.Tensor, c: int):
    """Weight (C, 27) and bias (C) gradients, float64, summed in a fixed order."""
    nb, d, h, w = x.shape
    per = (d // 2) * (h // 2) * (w // 2) * c
    chunks = batch_chunks(nb)
    parts = [(torch.zeros(c, 27, dtype=torch.float64), torch.zeros(c, dtype=torch.float64))
             for _ in chunks]

    def part(k: int, a: int, b: int):
        dw, db = parts[k]
        _FUSED1.get().fused1_backward(x.data_ptr() + a * d * h * w * 4, b - a, d, h,
                             g.data_ptr() + a * per * 4, idx.data_ptr() + a * per, c,
                             dw.data_ptr(), db.data_ptr())

    run_parallel(part, [(k, a, b) for k, (a, b) in enumerate(chunks)])
    dw, db = parts[0][0], parts[0][1]
    for pw, pb in parts[1:]:
        dw += pw
        db += pb
    return dw, db


class Fused1(torch.autograd.Function):
    """relu(max_pool3d(conv3d(x, weight, bias, padding=1), 2)), x (B, 1, D, H, W) float32 CPU.
    Output: logical (B, C, D/2, H/2, W/2) in channels-last memory. Gradients for weight and bias
    (x is data)."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        nb, _, d, h, w = x.shape
        xc = x.reshape(nb, d, h, w).contiguous()
        out, idx = forward(xc, weight, bias)
        ctx.save_for_backward(xc, idx)
        ctx.c, ctx.wshape = weight.shape[0], weight.shape
        return out.permute(0, 4, 1, 2, 3)

    @staticmethod
    def backward(ctx, g):
        xc, idx = ctx.saved_tensors
        gc = g.permute(0, 2, 3, 4, 1).contiguous()
        dw, db = backward(xc, gc, idx, ctx.c)
        return None, dw.to(torch.float32).view(ctx.wshape), db.to(torch.float32)
