"""Adam that keeps a bfloat16 copy of chosen weights current (for ``train.precision=bf16``).

Under bfloat16 autocast every step casts each weight to bfloat16 for the forward and casts the
bfloat16 weight gradient back to float32 for the optimizer: for FC's 32768 x 1500 layer that is
two passes over 196 MB per step (~17 ms of ~167). :class:`ShadowAdam` updates such a weight
from its bfloat16 gradient and writes the new bfloat16 copy in the same pass as Adam's update
(``src/adam_bf16_shadow.cpp``); the model's forward reads the copy
(:class:`ShadowLinear`). The maths is autocast's: the forward multiplies the round-to-nearest
bfloat16 weight, the gradient is the bfloat16 product, the update is Adam's in float32 on the
float32 master weight. The state dict is torch's Adam's, so runs resume either way.

The bookkeeping lives in a weak table keyed by the parameter (nothing is attached to the
parameter, so pickled models carry none of it), and it holds only while the optimizer lives.
"""

from __future__ import annotations

import ctypes
import math
import weakref

import torch
from torch.utils.weak import WeakIdKeyDictionary

from .build import LazyLibrary, element_chunks, run_parallel

def _declare_adam(lib: ctypes.CDLL) -> None:
    P, L, F = ctypes.c_void_p, ctypes.c_long, ctypes.c_float
    lib.adam_bf16_shadow.argtypes = [P] * 5 + [L, L] + [F] * 6


# sqrtf without errno (IEEE sqrt of v >= 0 either way) so the loop vectorises
_ADAM = LazyLibrary("adam_bf16_shadow", _declare_adam, "Adam bf16-shadow kernel",
                    ("-fno-math-errno",))


def adam_shadow_available() -> bool:
    """Whether the Adam + bfloat16-shadow kernel is built (building it on the first call)."""
    return _ADAM.get() is not None


def adam_shadow_step(p, g, m, v, shadow, beta1, beta2, step_size, bc2_sqrt, eps, wd):
    """In place over contiguous CPU tensors: p, m, v float32; g, shadow bfloat16. (Eleven
    parameters: the C kernel's own signature, passed through as it is.)"""
    args = [t.data_ptr() for t in (p, g, m, v, shadow)]
    f = [float(x) for x in (beta1, beta2, step_size, bc2_sqrt, eps, wd)]
    lib = _ADAM.get()
    run_parallel(lambda a, b: lib.adam_bf16_shadow(*args, a, b, *f), element_chunks(p.numel()))


_STATE = WeakIdKeyDictionary()     # parameter -> {"opt", "shadow", "version", "grad"}


def shadow_of(weight: torch.Tensor) -> torch.Tensor | None:
    """The current bfloat16 copy of ``weight`` when a live :class:`ShadowAdam` keeps one, else
    None. It is rebuilt when the weight was changed by anything else (its version moved)."""
    rec = _STATE.get(weight)
    if rec is None or rec["opt"]() is None:
        return None
    if rec["shadow"] is None or rec["version"] != weight._version:
        rec["shadow"] = weight.detach().to(torch.bfloat16)
        rec["version"] = weight._version
    return rec["shadow"]


class ShadowLinear(torch.autograd.Function):
    """``linear(x, W, b)`` under bfloat16 autocast from W's bfloat16 shadow. The weight gradient
    stays bfloat16 (as autocast's is before its cast) and goes to the optimizer through the weak
    table instead of ``W.grad``; x is data (no input gradient)."""

    @staticmethod
    def forward(ctx, x, weight, bias, shadow):
        xb = x.to(torch.bfloat16)
        ctx.save_for_backward(xb)
        ctx.weight = weight
        return torch.addmm(bias.to(torch.bfloat16), xb, shadow.t())

    @staticmethod
    def backward(ctx, g):
        (xb,) = ctx.saved_tensors
        gb = g.to(torch.bfloat16)
        gw = torch.mm(gb.t(), xb)
        rec = _STATE.get(ctx.weight)
        out = None
        if rec is not None and rec["grad"] is None and ctx.weight.grad is None:
            rec["grad"] = gw
        else:            # a second backward before the step: plain float32 gradient accumulation
            prev = rec["grad"] if rec is not None else None
            out = gw.float() if prev is None else prev.float() + gw.float()
            if rec is not None:
                rec["grad"] = None
        return None, out, gb.float().sum(0), None


class ShadowAdam(torch.optim.Adam):
    """``torch.optim.Adam`` (fused where asked) whose ``shadow`` parameters (float32 CPU) are
    updated from their bfloat16 gradient by the C kernel, which also writes their bfloat16
    copy. Without the kernel it is plain Adam (and the models take autocast's path)."""

    def __init__(self, params, shadow=(), **kw):
        super().__init__(params, **kw)
        if any(g.get("amsgrad") or g.get("maximize") for g in self.param_groups):
            raise ValueError("ShadowAdam: amsgrad and maximize are not supported")
        self.shadowed = list(shadow) if adam_shadow_available() else []
        me = weakref.ref(self)
        for p in self.shadowed:
            if p.dtype != torch.float32 or p.device.type != "cpu" or not p.is_contiguous():
                raise ValueError("ShadowAdam: shadow parameters must be contiguous float32 CPU")
            _STATE[p] = {"opt": me, "shadow": None, "version": None, "grad": None}

    def zero_grad(self, set_to_none: bool = True):
        super().zero_grad(set_to_none)
        for p in self.shadowed:
            _STATE[p]["grad"] = None

    @torch.no_grad()
    def step(self, closure=None):
        loss = super().step(closure)          # skips the shadowed ones (their .grad is None)
        for group in self.param_groups:
            ids = {id(p) for p in group["params"]}
            for p in self.shadowed:
                rec = _STATE[p]
                g = rec["grad"]
                if id(p) not in ids or g is None:
                    continue
                st = self.state[p]
                if not st:
                    st["step"] = torch.tensor(0.0)
                    st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["step"] += 1
                step = float(st["step"])
                b1, b2 = group["betas"]
                bc1, bc2 = 1 - b1 ** step, 1 - b2 ** step
                sh = rec["shadow"]
                if sh is None or sh.shape != p.shape:
                    sh = torch.empty_like(p, dtype=torch.bfloat16)
                adam_shadow_step(
                    p, g.contiguous(), st["exp_avg"], st["exp_avg_sq"], sh, b1, b2,
                    float(group["lr"]) / bc1, math.sqrt(bc2), group["eps"],
                    group["weight_decay"])
                rec.update(shadow=sh, version=p._version, grad=None)
        return loss
