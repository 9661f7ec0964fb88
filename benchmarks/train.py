"""Training speed and prediction latency of NBV-Net, VoxNet and FC on this machine.

    .venv/bin/python benchmarks/train.py                       # 15,000 examples, batch 200, 2 threads
    .venv/bin/python benchmarks/train.py --precision bf16_onednn --models voxnet,fc
    .venv/bin/python benchmarks/train.py --baseline-steps 5    # also the naive fp32 reference
    .venv/bin/python benchmarks/train.py --models nbvnet --examples 3763 --batch 32 --ema 0.99
                                                               # + the cost of train.ema (quick data)
    .venv/bin/python benchmarks/train.py --models nbvnet,viewnet --examples 3763 --batch 32 \
        --name train_viewnet                                   # ViewNet beside NBV-Net

One epoch per network through the training code itself (:func:`nbv.learn.loop.train_epoch`: uint8
grids converted per batch, fused Adam, the accelerated forward of :func:`nbv.kernels.accelerate`), on synthetic grids shaped like the real
ones (0.5 background, occupied and free blobs). Then the latency of one prediction (a single grid ->
class; median of many). Each epoch is also stated as a ratio to this machine's compute floor (the
network's training FLOPs at the measured 2048^3 GEMM rate), measured in the same run. The figures
go to ``benchmarks/results/train.md`` (:mod:`record`; ``--name`` names the file, ``--out`` the
folder); the last line printed is their JSON.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from nbv.learn.dataset import NBVDataset  # noqa: E402
from nbv.app import model_names  # noqa: E402
from nbv.models import build, count_parameters  # noqa: E402
from nbv.workflow import dag_models  # noqa: E402
from nbv import kernels  # noqa: E402
from nbv.learn.loop import (Stepper, make_optimizer, precision_ctx,  # noqa: E402
                            retain_freed_memory, train_epoch)

import record  # noqa: E402

BUILD = {name: functools.partial(build, name) for name in model_names()}


def synthetic(n: int, seed: int = 0) -> NBVDataset:
    """n uint8 grids: 127 (unknown) background, an occupied blob and a free region per grid."""
    rng = np.random.default_rng(seed)
    g = np.full((n, 32, 32, 32), 127, np.uint8)
    lo = rng.integers(4, 20, (n, 3))
    size = rng.integers(6, 12, (n, 3))
    for i in range(n):
        (a, b, c), (p, q, r) = lo[i], size[i]
        g[i, a:a + p, b:b + q, c:c + r] = 247
        g[i, :a, :, :] = 30
    ds = NBVDataset.__new__(NBVDataset)
    ds.grids = torch.from_numpy(g)
    ds.labels = torch.from_numpy(rng.integers(0, 14, n).astype(np.int64))
    ds.objects = np.array(["synthetic"] * n)
    ds.paths = []
    ds.soft = None                  # hard targets (the paper's loss)
    ds.weights = None               # every example weighs 1 (train.example_weight=uniform)
    ds.gains = torch.zeros(n, 14)
    return ds


def optimizer(model, precision: str, fused: bool = True, fast=None):
    """The training code's optimizer (Adam, lr 1e-3; ShadowAdam for FC under bf16)."""
    from nbv.learn.job import TrainSpec

    t = TrainSpec(optimizer="adam", lr=1e-3, weight_decay=0.0, fused_adam=fused,
                  precision=precision)
    return make_optimizer(model, t, fast)


def epoch_seconds(name: str, data: NBVDataset, batch: int, precision: str, fast: bool = True,
                  steps: int | None = None, fused: bool = True,
                  ema: float | None = None) -> tuple[float, float]:
    """Wall and process-CPU seconds of one epoch (or of ``steps`` steps scaled to a full epoch).
    CPU seconds are what the epoch costs when other processes share the cores; on an idle
    machine wall ~ CPU / threads. ``ema``: also update the weight average of ``train.ema``
    after every step, as the training stage does."""
    from nbv.learn.averaging import weight_average

    torch.manual_seed(0)
    model = BUILD[name]()
    acc = kernels.accelerate(model) if fast else None
    opt = optimizer(model, precision, fused, acc)
    avg = weight_average(model, ema)
    after = avg.update_parameters if avg is not None else None
    dev = torch.device("cpu")
    n = len(data)
    idx = torch.arange(n)
    # warm-up: oneDNN primitive creation, first-touch of the optimiser state
    stepper = Stepper(acc or model, opt, batch, 0, dev, precision, after_step=after)
    train_epoch(stepper, data, idx[:batch * 2], 0)
    scale = 1.0 if steps is None else n / (batch * steps)
    sub = idx if steps is None else idx[:batch * steps]
    t0, c0 = time.perf_counter(), time.process_time()
    train_epoch(stepper, data, sub, 1)
    return (time.perf_counter() - t0) * scale, (time.process_time() - c0) * scale


def one_step(model, opt, x: torch.Tensor, y: torch.Tensor, precision: str) -> float:
    """One training step of ``model`` (a forward callable) as :func:`nbv.learn.loop.train_epoch`
    takes it; returns the loss."""
    import torch.nn.functional as F

    opt.zero_grad(set_to_none=True)
    with precision_ctx(precision, torch.device("cpu")):
        out = model(x)
    loss = F.cross_entropy(out.float(), y)
    loss.backward()
    opt.step()
    return loss.item()


def fastest_step_s(name: str, data: NBVDataset, batch: int, precision: str, steps: int) -> float:
    """The fastest of ``steps`` individually timed training steps (same operations as
    :func:`nbv.learn.loop.train_epoch`). On shared cores it approximates an uncontended step."""
    torch.manual_seed(0)
    model = BUILD[name]().train()
    acc = kernels.accelerate(model)
    opt = optimizer(model, precision, fast=acc)
    mem = acc.memory_format if acc is not None else torch.contiguous_format
    fwd = acc or model
    best = float("inf")
    for i in range(steps + 1):
        t0 = time.perf_counter()
        x, y = data.batch(torch.arange(i * batch, (i + 1) * batch) % len(data), "cpu", mem)
        one_step(fwd, opt, x, y, precision)
        if i:                                   # the first step warms up
            best = min(best, time.perf_counter() - t0)
    return best


def loss_equivalence(name: str, data: NBVDataset, batch: int, precision: str,
                     steps: int) -> dict:
    """Train ``steps`` steps in fp32 and in ``precision`` from the same weights, batches and
    dropout masks; return both loss curves and their largest difference."""
    curves = {}
    for prec in ("fp32", precision):
        torch.manual_seed(0)
        model = BUILD[name]()
        acc = kernels.accelerate(model)
        opt = optimizer(model, prec, fast=acc)
        mem = acc.memory_format if acc is not None else torch.contiguous_format
        losses = []
        for i in range(steps):
            x, y = data.batch(torch.arange(i * batch, (i + 1) * batch) % len(data), "cpu", mem)
            torch.manual_seed(1000 + i)
            losses.append(round(one_step(acc or model, opt, x, y, prec), 5))
        curves[prec] = losses
    diff = max(abs(a - b) for a, b in zip(curves["fp32"], curves[precision]))
    return {"steps": steps, "max_abs_loss_diff": round(diff, 5), "curves": curves}


def latency_ms(name: str, precision: str, runs: int, fast: bool = True) -> float:
    torch.manual_seed(0)
    net = BUILD[name]().eval()
    model = (kernels.accelerate(net) if fast else None) or net
    x = torch.rand(1, 1, 32, 32, 32)
    dev = torch.device("cpu")
    with torch.no_grad(), precision_ctx(precision, dev):
        for _ in range(20):
            model(x).argmax(1)
        ts = []
        for _ in range(runs):
            t0 = time.perf_counter()
            int(model(x).argmax(1))
            ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1000


def training_flops(name: str) -> float:
    """Floating-point operations of one training example (forward + backward) of the network's
    convolutions and linear layers: 2 x MACs for the forward, the weight gradient and the input
    gradient (none for the first layer, whose input is data). Counted with forward hooks."""
    model = BUILD[name]().eval()
    macs: list[tuple[bool, float]] = []

    def hook(mod, inp, out):
        k = mod.weight[0].numel()            # in_channels x kernel volume, or in_features
        macs.append((len(macs) == 0, float(out[0].numel() * k)))

    hs = [m.register_forward_hook(hook) for m in model.modules()
          if isinstance(m, (torch.nn.Conv3d, torch.nn.Linear))]
    with torch.no_grad():
        model(torch.zeros(1, 1, 32, 32, 32))
    for h in hs:
        h.remove()
    return sum(2.0 * m * (2 if first else 3) for first, m in macs)


def gemm_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    """Best-of rate (GFLOP/s) of an n x n x n matrix product at the current thread count: the
    practical arithmetic ceiling of this CPU for the dtype."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n ** 3 / best / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--examples", type=int, default=15000)
    ap.add_argument("--batch", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--models", default=",".join(dag_models()),
                    help="networks to time (default: the models: list of workflow/config.yaml)")
    ap.add_argument("--precision", default="fp32", help="fp32 | bf16 | bf16_onednn, or per model "
                    "as name=prec,... (e.g. voxnet=bf16,fc=bf16_onednn)")
    ap.add_argument("--steps", type=int, default=None,
                    help="time only this many steps and scale to a full epoch (quicker)")
    ap.add_argument("--baseline-steps", type=int, default=0,
                    help="also time the plain reference (fp32, nbv.models as written, plain Adam) over "
                         "this many steps, scaled to an epoch")
    ap.add_argument("--latency-runs", type=int, default=300)
    ap.add_argument("--fastest-of", type=int, default=15,
                    help="also time this many single steps and scale the fastest to an epoch "
                         "(0: off)")
    ap.add_argument("--latency-threads", type=int, default=None,
                    help="threads for the single-grid predictions (default: --threads)")
    ap.add_argument("--equivalence-steps", type=int, default=0,
                    help="for every network not in fp32: compare this many training steps' "
                         "losses against fp32")
    ap.add_argument("--ema", type=float, default=None,
                    help="also time epochs with the weight average of train.ema=D, alternating "
                         "with plain ones (--ema-reps each); the figures go to train_ema.md")
    ap.add_argument("--ema-reps", type=int, default=3)
    ap.add_argument("--name", default=None, help="the result file, benchmarks/results/<name>.md "
                    "(default: train, or train_ema with --ema)")
    ap.add_argument("--no-floor", action="store_true",
                    help="skip the GEMM-rate measurement and the compute floor per epoch")
    ap.add_argument("--no-record", action="store_true",
                    help="do not write benchmarks/results/train.md")
    record.add_out(ap)
    ap.add_argument("--no-retain", action="store_true",
                    help="leave glibc's malloc thresholds alone (what nbv.stages.train changes)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    retained = retain_freed_memory() if not a.no_retain else False
    models = [m for m in a.models.split(",") if m]
    if "=" in a.precision:
        prec = {m: "fp32" for m in models}
        prec.update(dict(kv.split("=") for kv in a.precision.split(",")))
    else:
        prec = {m: a.precision for m in models}
    from nbv.kernels import conv1

    c_kernel = conv1.available()
    log = record.Log()
    say = log.say

    say(f"torch {torch.__version__}, {a.threads} threads, {platform.processor() or platform.machine()}, "
          f"kernels: {'on' if kernels.enabled() else 'off'}, C++ kernels built: {'yes' if c_kernel else 'no'}")
    data = synthetic(a.examples)
    say(f"{a.examples} synthetic examples, batch {a.batch}, "
          f"{-(-a.examples // a.batch)} steps per epoch")
    res: dict = {"examples": a.examples, "batch": a.batch, "threads": a.threads,
                 "latency_threads": a.latency_threads or a.threads,
                 "torch": torch.__version__, "c_kernel": c_kernel, "precision": prec,
                 "epoch_s": {}, "epoch_extrapolated": bool(a.steps), "latency_ms": {},
                 "params": {}, "baseline_epoch_s": {}, "kernels": kernels.enabled(),
                 "load_avg_1min": os.getloadavg()[0], "retain_freed_memory": retained}
    if not a.no_floor:
        # the bf16 rate only where a network trains in bf16: without native bf16 (AVX512-BF16,
        # AMX) one 2048^3 bf16 product takes minutes
        rates = {"fp32": gemm_gflops(torch.float32)}
        if any(p != "fp32" for p in prec.values()):
            rates["bf16"] = gemm_gflops(torch.bfloat16)
        res["gemm_gflops"] = {k: round(v, 1) for k, v in rates.items()}
        say(f"matrix product 2048^3 at {a.threads} threads: "
            + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in rates.items()))
        for m in models:
            f = training_flops(m) * a.examples
            fl = {k: round(f / (r * 1e9), 3) for k, r in rates.items()}
            res.setdefault("train_tflop_per_epoch", {})[m] = round(f / 1e12, 2)
            res.setdefault("floor_epoch_s", {})[m] = fl
            say(f"  {m:13s} {f / 1e12:5.2f} TFLOP per epoch: no faster than "
                + ", ".join(f"{v:5.1f} s in {k}" for k, v in fl.items()) + " at those rates")
    for m in models:
        s, cpu = epoch_seconds(m, data, a.batch, prec[m], steps=a.steps)
        res.setdefault("epoch_cpu_s", {})[m] = round(cpu, 2)
        fs = fastest_step_s(m, data, a.batch, prec[m], a.fastest_of) if a.fastest_of else None
        steps_per_epoch = -(-a.examples // a.batch)
        if fs is not None:
            res.setdefault("fastest_step_epoch_s", {})[m] = round(fs * steps_per_epoch, 2)
        torch.set_num_threads(a.latency_threads or a.threads)
        lat = latency_ms(m, prec[m], a.latency_runs)
        torch.set_num_threads(a.threads)
        res["epoch_s"][m], res["latency_ms"][m] = round(s, 2), round(lat, 3)
        res["params"][m] = count_parameters(BUILD[m]())
        floor = (res.get("floor_epoch_s") or {}).get(m, {}).get("bf16" if prec[m] != "fp32" else "fp32")
        ratio = f" = {s / floor:.2f} x the {('bf16' if prec[m] != 'fp32' else 'fp32')} compute floor" if floor else ""
        if floor:
            res.setdefault("epoch_over_floor", {})[m] = round(s / floor, 3)
        say(f"{m:15s} {s:7.1f} s/epoch{' (scaled)' if a.steps else ''}{ratio}, CPU {cpu:6.1f} s"
            f"   prediction {lat:6.2f} ms  [{prec[m]}]"
            + (f"\n{'':15s} {fs * steps_per_epoch:7.1f} s/epoch from the fastest of "
               f"{a.fastest_of} steps" if fs is not None else ""))
        if a.equivalence_steps and prec[m] != "fp32":
            eq = loss_equivalence(m, data, a.batch, prec[m], a.equivalence_steps)
            res.setdefault("equivalence", {})[m] = eq
            say(f"  {m} {prec[m]} vs fp32 over {eq['steps']} steps: max |loss diff| "
                f"{eq['max_abs_loss_diff']:.4f} (fp32 {eq['curves']['fp32'][0]:.4f} -> "
                f"{eq['curves']['fp32'][-1]:.4f})")
        if a.ema is not None:
            plain, avg = [], []
            for _ in range(a.ema_reps):               # alternated: drift hits both alike
                plain.append(epoch_seconds(m, data, a.batch, prec[m], steps=a.steps)[0])
                avg.append(epoch_seconds(m, data, a.batch, prec[m], steps=a.steps, ema=a.ema)[0])
            p0, e0 = min(plain), min(avg)
            res.setdefault("ema", {})[m] = {"decay": a.ema, "plain_epoch_s": [round(x, 2) for x in plain],
                                            "ema_epoch_s": [round(x, 2) for x in avg],
                                            "overhead": round(e0 / p0 - 1, 4)}
            say(f"  {m} with train.ema={a.ema}: fastest of {a.ema_reps} epochs {e0:.2f} s against "
                f"{p0:.2f} s plain ({100 * (e0 / p0 - 1):+.1f} %); plain "
                f"{', '.join(f'{x:.2f}' for x in plain)}, averaged {', '.join(f'{x:.2f}' for x in avg)}")
        if a.baseline_steps:
            b, bcpu = epoch_seconds(m, data, a.batch, "fp32", fast=False,
                                    steps=a.baseline_steps, fused=False)
            res.setdefault("baseline_epoch_cpu_s", {})[m] = round(bcpu, 2)
            bl = latency_ms(m, "fp32", max(50, a.latency_runs // 3), fast=False)
            res["baseline_epoch_s"][m] = round(b, 2)
            res.setdefault("baseline_latency_ms", {})[m] = round(bl, 3)
            say(f"{'  plain ' + m:15s} {b:7.1f} s/epoch (scaled from {a.baseline_steps} steps), "
                f"CPU {bcpu:6.1f} s   prediction {bl:6.2f} ms")
    res["load_avg_1min_end"] = os.getloadavg()[0]
    if not a.no_record:
        name = a.name or ("train_ema" if a.ema is not None else "train")
        say(f"written to {log.write(name, res, a.out)}")
    print(json.dumps(res, sort_keys=True))


if __name__ == "__main__":
    main()
