"""The training loop's pieces: device and memory set-up, precision, the optimizer, one epoch,
the test pass, and the model built from its spec (``_target_`` of ``conf/model/``).

The epoch and the test pass take one ``forward``: the plain model or its accelerated forward
(:func:`nbv.kernels.accelerate`, which reads the same parameters and names the batch memory format
it prefers). Shuffling and dropout of epoch e depend only on (seed, e).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import torch
import torch.nn.functional as F

from .. import NUM_CLASSES
from ..io import NBVError
from .dataset import NBVDataset
from .job import ModelSpec, TrainSpec

if TYPE_CHECKING:
    from ..kernels import Accelerated


def retain_freed_memory() -> bool:
    """Make glibc keep freed large blocks for reuse instead of unmapping them.

    By default a block above the mmap threshold (32 MB at most) is ``mmap``-ed on allocation and
    returned to the OS when freed, so every training step page-faults its big activations and
    gradients in again (FC's 196 MB weight gradient, VoxNet's 70 MB activations): a third of an
    FC step, a third of a VoxNet step here. Raising the mmap and trim thresholds makes freed
    memory reusable at once; the process keeps its peak footprint. Returns whether it applied
    (False off glibc)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(mallopt(M_TRIM_THRESHOLD, 2 ** 31 - 1))


def select_device(name: str = "auto", threads: int | None = None) -> torch.device:
    """CUDA when present (``auto``), else CPU with ``threads`` (default: the usable cores, <= 16)."""
    if name == "auto":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        dev = torch.device(name)
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise NBVError(f"train.device={name}: CUDA is not available here")
    if dev.type == "cpu":
        n = threads or min(16, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                           else (os.cpu_count() or 1))
        torch.set_num_threads(int(n))
    return dev


def build_model(spec: ModelSpec) -> torch.nn.Module:
    """The network of ``spec`` (:meth:`ModelSpec.build`)."""
    return spec.build()


@contextlib.contextmanager
def precision_ctx(precision: str, device: torch.device):
    """``fp32`` (nothing), ``bf16`` (autocast), ``bf16_onednn`` (oneDNN bf16 fp32-precision for
    convolutions and matmuls: the weights stay fp32, no re-cast per step)."""
    if precision == "fp32":
        yield
    elif precision == "bf16":
        with torch.autocast(device.type, dtype=torch.bfloat16):
            yield
    elif precision == "bf16_onednn":
        mk = torch.backends.mkldnn
        old = (mk.matmul.fp32_precision, mk.conv.fp32_precision)
        mk.matmul.fp32_precision = mk.conv.fp32_precision = "bf16"
        try:
            yield
        finally:
            mk.matmul.fp32_precision, mk.conv.fp32_precision = old
    else:
        raise NBVError(f"train.precision={precision!r}: expected fp32, bf16 or bf16_onednn")


def make_optimizer(model: torch.nn.Module, t: TrainSpec,
                   fast: Accelerated | None) -> torch.optim.Optimizer:
    """Adam (the paper's), from the plain model's parameters, per ``t`` (its ``optimizer``,
    ``lr``, ``weight_decay``, ``fused_adam`` and ``precision``); the accelerated path's factory
    gives the same update (under bf16 with a bfloat16 weight shadow, :mod:`nbv.kernels.optim`)."""
    if t.optimizer != "adam":
        raise NBVError(f"train.optimizer={t.optimizer!r}: only 'adam' (the paper's) is provided")
    kw = dict(lr=float(t.lr), weight_decay=float(t.weight_decay), fused=bool(t.fused_adam) or None)
    if fast is not None:
        return fast.optimizer(str(t.precision), **kw)
    return torch.optim.Adam(model.parameters(), **kw)


def topk_correct(logits: torch.Tensor, labels: torch.Tensor) -> tuple[int, int]:
    top3 = logits.topk(min(3, logits.shape[1]), dim=1).indices
    hit = top3 == labels.unsqueeze(1)
    return int(hit[:, 0].sum()), int(hit.any(1).sum())


# ------------------------------------------------------------------------------ the loops

def module_of(forward) -> tuple[torch.nn.Module, torch.memory_format]:
    """(plain module, batch memory format) of a forward: a model itself (contiguous batches) or
    its :class:`nbv.kernels.Accelerated` (the module it reads, the format it prefers)."""
    from ..kernels import Accelerated

    if isinstance(forward, Accelerated):
        return forward.model, forward.memory_format
    return forward, torch.contiguous_format


@dataclass
class Stepper:
    """What takes the optimizer steps of an epoch: ``forward`` (the model, or its accelerated
    forward: :func:`module_of`) and its optimizer ``opt``, batches of ``batch_size`` on
    ``device`` under ``precision`` (:func:`precision_ctx`), shuffled and dropped out by ``seed``
    and the epoch; a tqdm bar with ``progress``; ``after_step(model)`` after every optimizer step
    (the weight average of ``train.ema``)."""

    forward: Any
    opt: torch.optim.Optimizer
    batch_size: int
    seed: int
    device: torch.device
    precision: str = "fp32"
    progress: bool = False
    after_step: Callable[[torch.nn.Module], Any] | None = None


def train_epoch(steps: Stepper, data: NBVDataset, idx: torch.Tensor, epoch: int, desc: str = ""):
    """One epoch of ``steps.forward`` on the examples ``idx`` of ``data``; shuffling and dropout
    depend only on (seed, epoch). ``desc``: the progress bar's label."""
    forward, opt, batch_size, device = steps.forward, steps.opt, steps.batch_size, steps.device
    seed, precision, after_step = steps.seed, steps.precision, steps.after_step
    model, memory_format = module_of(forward)
    model.train()
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + epoch)
    torch.manual_seed(int(seed) * 1_000_033 + epoch)
    if device.type == "cuda":
        torch.cuda.manual_seed_all(int(seed) * 1_000_033 + epoch)
    order = idx[torch.randperm(len(idx), generator=g)]
    n_batches = math.ceil(len(order) / batch_size)
    tot_loss, c1, c3 = torch.zeros((), dtype=torch.float64), 0, 0
    bar = _bar(n_batches, desc, steps.progress)
    for b in range(n_batches):
        bi = order[b * batch_size:(b + 1) * batch_size]
        x, y = data.batch(bi, device, memory_format)
        opt.zero_grad(set_to_none=True)
        with precision_ctx(precision, device):
            logits = forward(x)
        w = data.example_weights(bi, device)     # train.example_weight=stake, else None
        if w is None:
            loss = F.cross_entropy(logits.float(), data.targets(bi, y))
        else:
            loss = (F.cross_entropy(logits.float(), data.targets(bi, y), reduction="none")
                    * w).mean()
        loss.backward()
        opt.step()
        if after_step is not None:
            after_step(model)
        with torch.no_grad():
            tot_loss += loss.detach().double().cpu() * len(y)
            a1, a3 = topk_correct(logits.detach(), y)
            c1, c3 = c1 + a1, c3 + a3
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
    if bar is not None:
        bar.close()
    n = len(order)
    return {"train_loss": float(tot_loss) / n, "train_acc": c1 / n, "train_top3": c3 / n}


@torch.no_grad()
def evaluate(forward, data: NBVDataset, idx: torch.Tensor, batch_size: int, device,
             precision: str):
    """Test loss, top-1, top-3, gain share and the confusion matrix (rows: true class, columns:
    predicted) of ``forward`` (the model or its accelerated forward: :func:`module_of`). The gain
    share is the mean of min(1, g(predicted) / g(label)): how much of the oracle's coverage gain
    the network's choice would give (1: as good as the label; near-ties between good views count
    as nearly right, unlike top-1)."""
    model, memory_format = module_of(forward)
    model.eval()
    tot_loss, c1, c3, share = 0.0, 0, 0, 0.0
    conf = torch.zeros(NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)
    for b in range(0, len(idx), batch_size):
        x, y = data.batch(idx[b:b + batch_size], device, memory_format)
        with precision_ctx(precision, device):
            logits = forward(x).float()
        tot_loss += float(F.cross_entropy(logits, y, reduction="sum"))
        a1, a3 = topk_correct(logits, y)
        c1, c3 = c1 + a1, c3 + a3
        pred = logits.argmax(1).cpu()
        g = data.gains.index_select(0, idx[b:b + batch_size])
        gy = g.gather(1, y.cpu()[:, None])[:, 0]
        gp = g.gather(1, pred[:, None])[:, 0]
        share += float(torch.clamp(gp / torch.clamp(gy, min=1e-12), max=1.0).sum())
        conf += torch.bincount(y.cpu() * NUM_CLASSES + pred, minlength=NUM_CLASSES ** 2).view(
            NUM_CLASSES, NUM_CLASSES)
    n = len(idx)
    return {"test_loss": tot_loss / n, "test_acc": c1 / n, "test_top3": c3 / n,
            "test_gain": share / n}, conf


def _bar(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True, mininterval=1.0)
