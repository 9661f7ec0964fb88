"""Leaky ReLU (ReLU at slope 0) + dropout in one pass each way (``src/leaky_dropout.cpp``).

PyTorch's ``bernoulli_`` mask alone costs about a fifth of a VoxNet training step. The kernel
draws the mask from a counter-based generator (splitmix64 of a seed taken from PyTorch's generator
and the element's index), so ``torch.manual_seed`` fixes it whatever the thread count; it keeps
one byte per element for the backward. The masks differ from ``F.dropout``'s draws, so a training
run with the kernels on and one with them off are different samples of the same procedure.
"""

from __future__ import annotations

import ctypes

import torch
import torch.nn.functional as F
from torch import nn

from .build import LazyLibrary, element_chunks, run_parallel


def _declare_dropout(lib: ctypes.CDLL) -> None:
    P, L, F = ctypes.c_void_p, ctypes.c_long, ctypes.c_float
    lib.leaky_dropout_forward.argtypes = [P, L, L, ctypes.c_uint64, ctypes.c_uint32, F, F, P, P]
    lib.leaky_dropout_backward.argtypes = [P, P, L, L, F, F, P]
    lib.leaky_dropout_forward_bf16.argtypes = lib.leaky_dropout_forward.argtypes
    lib.leaky_dropout_backward_bf16.argtypes = lib.leaky_dropout_backward.argtypes


_DROPOUT = LazyLibrary("leaky_dropout", _declare_dropout, "fused activation + dropout kernel")


def dropout_available() -> bool:
    """Whether the fused leaky-ReLU + dropout kernel is built (building it on the first call)."""
    return _DROPOUT.get() is not None


class LeakyDropout(torch.autograd.Function):
    """dropout(leaky_relu(x, slope), p) in training mode, one pass each way: the mask is drawn by
    a counter-based generator seeded from PyTorch's (so ``torch.manual_seed`` fixes it, whatever
    the thread count), each element kept with probability 1 - thr/65536 (thr = round(p * 65536)),
    kept values scaled by 1 / (1 - p) as ``F.dropout`` does. float32 or bfloat16 (autocast) CPU
    tensors; bfloat16 values are computed in float and rounded once."""

    @staticmethod
    def forward(ctx, x, p: float, slope: float):
        xc = x.contiguous() if not x.is_contiguous(memory_format=torch.channels_last_3d) else x
        y = torch.empty_like(xc)
        code = torch.empty_like(xc, dtype=torch.uint8)
        seed = int(torch.randint(0, 2 ** 62, (1,)).item())
        thr = min(65536, max(0, round(p * 65536)))
        scale = 1.0 / (1.0 - p)
        n = xc.numel()
        xp, yp, cp = xc.data_ptr(), y.data_ptr(), code.data_ptr()
        lib = _DROPOUT.get()
        fn = lib.leaky_dropout_forward_bf16 if xc.dtype == torch.bfloat16 \
            else lib.leaky_dropout_forward
        run_parallel(lambda a, b: fn(xp, a, b, seed, thr, scale, slope, yp, cp), element_chunks(n))
        ctx.save_for_backward(code)
        ctx.scale, ctx.slope = scale, slope
        return y

    @staticmethod
    def backward(ctx, g):
        (code,) = ctx.saved_tensors
        gc = g if g.stride() == code.stride() else g.contiguous(memory_format=_format_of(code))
        gin = torch.empty_like(gc)
        gp, cp, ip = gc.data_ptr(), code.data_ptr(), gin.data_ptr()
        lib = _DROPOUT.get()
        fn = lib.leaky_dropout_backward_bf16 if gc.dtype == torch.bfloat16 \
            else lib.leaky_dropout_backward
        run_parallel(lambda a, b: fn(gp, cp, a, b, ctx.scale, ctx.slope, ip), element_chunks(code.numel()))
        return gin, None, None


def _format_of(t: torch.Tensor):
    if t.dim() == 5 and t.is_contiguous(memory_format=torch.channels_last_3d) \
            and not t.is_contiguous():
        return torch.channels_last_3d
    return torch.contiguous_format


def act_dropout(x: torch.Tensor, drop: nn.Dropout, slope: float = 0.0) -> torch.Tensor:
    """``drop(leaky_relu(x, slope))`` (``slope=0``: ReLU): the fused kernel in training mode for
    float32 / bfloat16 CPU activations that need a gradient, else the stock operators."""
    if drop.training and 0.0 < drop.p < 1.0 and x.device.type == "cpu" \
            and x.dtype in (torch.float32, torch.bfloat16) and x.requires_grad \
            and dropout_available():
        return LeakyDropout.apply(x, drop.p, slope)
    return drop(F.leaky_relu(x, slope) if slope else F.relu(x))
