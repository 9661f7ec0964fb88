"""One NBV-Net decision (batch 1: a probability grid in, a class out) by every candidate path,
with its start-up, against the plain PyTorch forward and the compute floor.

    .venv/bin/python benchmarks/decision.py [--repeats 20] [--threads 1] [--model PT]
                                            [--torch-compile] [--no-cold-build]

The grids are the recorded ones of ``tests/data/shipped_choices.npz``, the network the shipped
NBV-Net (``nbv/data/nbvnet.pt``; ``--model``: another checkpoint). Every path is timed on
the same grids, interleaved grid by grid, each call a whole decision: quantise the grid as the
training data are, the forward, the argmax. The paths:

* ``torch``: the plain module under ``no_grad`` (the reference; what the planner ran with the
  kernels off before issue 32) and ``torch_inference`` under ``inference_mode`` (its path now);
* ``torch_mkldnn``: the PyTorch-level rewrites of :mod:`nbv.kernels.fast` (oneDNN's convolution
  called directly, pool before ReLU), what the kernels give NBV-Net where no C++ compiler is;
* ``jit_frozen``: ``torch.jit.trace`` + ``freeze`` + ``optimize_for_inference``;
* ``torch_compile`` (``--torch-compile``: its start-up is minutes on a small machine);
* ``numpy``: :class:`nbv.models_numpy.NumpyNBVNet`, the forward of ``nbv plan`` (no PyTorch);
* ``kernel``: the one-grid C++ kernel, the planner's path by the rule of :mod:`nbv.kernels`.

Start-up is what a process pays before its first decision: building the path (packing weights,
tracing, compiling) and the first call; for the kernel also, once per machine, compiling its
C++ source into the cache (``cold build``, timed in a fresh cache; ``--no-cold-build`` skips it).
The compute floor is the forward's FLOPs over this machine's float32 GEMM rate at ``--threads``
(best of 1024^3 products timed between the grids). Figures go to
``benchmarks/results/decision.md`` (``--out``: another folder); the last line printed is their
JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3


def paths(model, torch_compile: bool) -> dict:
    """name -> factory; a factory builds the path and returns ``scores(prob) -> (C,) float64``."""
    import torch
    import torch.nn.functional as F

    from nbv.shards import dequantise, quantise

    def tensor(prob):
        return torch.from_numpy(dequantise(quantise(prob)))[None, None]

    def plain():
        def scores(prob):
            with torch.no_grad():
                return model(tensor(prob))[0].double().numpy()
        return scores

    def inference():
        def scores(prob):
            with torch.inference_mode():
                return model(tensor(prob))[0].double().numpy()
        return scores

    def mkldnn():
        from nbv.kernels.fast import conv

        m = model

        def forward(x):
            for c in (m.conv1, m.conv2, m.conv3):
                x = F.relu(m.pool(conv(x, c)))
            x = x.flatten(1)
            for fc in (m.fc1, m.fc2, m.fc3, m.fc4):
                x = F.relu(fc(x))
            return m.fc5(x)

        def scores(prob):
            with torch.inference_mode():
                return forward(tensor(prob))[0].double().numpy()
        return scores

    def jit_frozen():
        with torch.no_grad():
            tr = torch.jit.optimize_for_inference(
                torch.jit.freeze(torch.jit.trace(model, torch.zeros(1, 1, 32, 32, 32))))

        def scores(prob):
            with torch.no_grad():
                return tr(tensor(prob))[0].double().numpy()
        return scores

    def compiled():
        cm = torch.compile(model)

        def scores(prob):
            with torch.no_grad():
                return cm(tensor(prob))[0].double().numpy()
        return scores

    def numpy_net():
        from nbv.models_numpy import NumpyNBVNet

        net = NumpyNBVNet.from_module(model)
        return lambda prob: net.logits(dequantise(quantise(prob))).astype(np.float64)

    def kernel():
        from nbv.planning.network import NetworkPlanner

        pl = NetworkPlanner(model, "nbvnet")
        if pl.path != "kernel":
            raise RuntimeError("kernels off or not built")
        return lambda prob: pl._one_grid(prob).astype(np.float64)

    out = {"torch": plain, "torch_inference": inference, "torch_mkldnn": mkldnn,
           "jit_frozen": jit_frozen}
    if torch_compile:
        out["torch_compile"] = compiled
    out.update({"numpy": numpy_net, "kernel": kernel})
    return out


def cold_build_s() -> float:
    """Seconds to compile the inference kernel's C++ source into an empty cache."""
    from nbv.kernels import build, infer

    with tempfile.TemporaryDirectory() as td:
        before = os.environ.get("XDG_CACHE_HOME")
        os.environ["XDG_CACHE_HOME"] = td
        try:
            t0 = time.perf_counter()
            build.compile_library("nbvnet_infer", infer._LIB.source)
            return time.perf_counter() - t0
        finally:
            if before is None:
                del os.environ["XDG_CACHE_HOME"]
            else:
                os.environ["XDG_CACHE_HOME"] = before


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=20, help="calls per grid and path")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--model", type=Path, default=REPO / "nbv" / "data" / "nbvnet.pt")
    ap.add_argument("--torch-compile", action="store_true", help="also time torch.compile")
    ap.add_argument("--no-cold-build", action="store_true",
                    help="do not time the kernel's compilation into an empty cache")
    import record

    record.add_out(ap)
    a = ap.parse_args()

    import torch

    from evaluate import forward_flops, gemm_seconds, path_of
    from nbv.planning.network import load_network

    torch.set_num_threads(a.threads)
    planner = load_network(a.model, "nbvnet")
    model = planner.model
    grids = np.load(REPO / "tests" / "data" / "shipped_choices.npz")["grids"] / 254.0
    build_s = None if a.no_cold_build else cold_build_s()

    made, start, failed = {}, {}, {}
    for name, factory in paths(model, a.torch_compile).items():
        try:
            fn, t_make = _timed(factory)
            _, t_first = _timed(lambda: fn(grids[0]))
        except Exception as e:             # a path this machine does not have
            failed[name] = f"{type(e).__name__}: {e}"
            continue
        made[name], start[name] = fn, t_make + t_first
    ref = {i: made["torch"](g) for i, g in enumerate(grids)}
    times = {k: [] for k in made}
    diff = {k: 0.0 for k in made}
    same = {k: True for k in made}
    gemm = []
    for i, g in enumerate(grids):
        gemm.append(gemm_seconds())
        for k, fn in made.items():
            s = fn(g)
            diff[k] = max(diff[k], float(np.abs(s - ref[i]).max()))
            same[k] &= int(np.argmax(s)) == int(np.argmax(ref[i]))
            for _ in range(a.repeats):
                t0 = time.perf_counter()
                int(np.argmax(fn(g)))
                times[k].append((time.perf_counter() - t0) * 1e3)
    med = {k: float(np.median(v)) for k, v in times.items()}
    gflops = 2 * 1024 ** 3 / min(gemm) / 1e9
    flops = forward_flops(model)
    floor_ms = flops / (gflops * 1e9) * 1e3
    scale = max(float(np.abs(r).max()) for r in ref.values())

    log = record.Log()
    say = log.say
    say(f"NBV-Net ({a.model.name}), {len(grids)} recorded grids x {a.repeats} calls per path, "
        f"{a.threads} thread(s), load avg {os.getloadavg()[0]:.2f}")
    say(f"forward {flops / 1e6:.1f} MFLOP; float32 GEMM {gflops:.1f} GFLOP/s (best of {len(gemm)}) "
        f"-> compute floor {floor_ms:.3f} ms")
    say(f"{'path':>16} {'decision ms':>12} {'x floor':>8} {'x kernel':>9} {'start-up ms':>12} "
        f"{'max |diff|':>11}  argmax")
    base = med.get("kernel")
    for k in made:
        rel = f"{med[k] / base:9.1f}" if base else f"{'-':>9}"
        say(f"{k:>16} {med[k]:12.3f} {med[k] / floor_ms:8.2f} {rel} {start[k]:12.1f} "
            f"{diff[k]:11.2e}  {'same' if same[k] else 'DIFFERENT'}")
    for k, why in failed.items():
        say(f"{k:>16}  not available here ({why})")
    if build_s is not None:
        say(f"kernel cold build (compiling its C++ into an empty cache, once per machine): "
            f"{build_s:.2f} s")
    fastest = min(med, key=med.get)
    say(f"the rule picks: {path_of(planner)}; fastest measured here: {fastest} "
        f"(max |diff| relative to the largest logit: {max(diff.values()) / scale:.1e})")
    figures = {"threads": a.threads, "grids": len(grids), "repeats": a.repeats,
               "model": str(a.model.relative_to(REPO)) if a.model.is_relative_to(REPO)
               else str(a.model),
               "median_decision_ms": med, "startup_ms": start, "max_abs_diff": diff,
               "same_argmax": same, "unavailable": failed, "cold_build_s": build_s,
               "forward_mflop": flops / 1e6, "gemm_gflops": gflops, "floor_ms": floor_ms,
               "decision_over_floor": {k: v / floor_ms for k, v in med.items()},
               "rule_path": path_of(planner), "fastest": fastest}
    say(f"written to {log.write('decision', figures, a.out)}")
    print(json.dumps(figures, sort_keys=True))


if __name__ == "__main__":
    main()
