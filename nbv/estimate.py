"""How long `reproduce_paper` will train on this machine, printed before it starts
(``python -m nbv.estimate reproduce_paper [--threads N]``; `bash scripts/run.sh reproduce_paper`
runs it first).

Each network's training step (batch ``train.batch_size``, random 32^3 grids, the same operations
as a training epoch, the kernels when on) is timed here, on ``threads`` threads, fastest of a few:
seconds per epoch = steps per epoch x that step. The paper preset trains every network of its
``train.dag_models`` on each of its ``train.dag_splits`` for at most ``train.epochs`` (the cap) and
stops after ``train.early_stopping`` epochs without a better selection metric on the validation
objects: a training lasts between ``early_stopping + 1`` epochs and the cap. The data stages and
the evaluation come on top (about a quarter of an hour on 2 cores, docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

PAPER_EXAMPLES = 12147
"""Examples of the paper preset's dataset (docs/experiments.md, row D1), used before it exists."""


def step_seconds(name: str, batch: int, steps: int = 3, seed: int = 0) -> float:
    """The fastest of ``steps`` timed training steps of network ``name`` at ``batch`` (seconds)."""
    import torch
    import torch.nn.functional as F

    from . import kernels
    from .models import build

    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = build(name).train()
    acc = kernels.accelerate(model)
    fwd = acc or model
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)    # the accelerated path trains these
    mem = acc.memory_format if acc is not None else torch.contiguous_format
    x = torch.rand(batch, 1, 32, 32, 32, generator=g).contiguous(memory_format=mem)
    y = torch.randint(0, 14, (batch,), generator=g)
    best = float("inf")
    for i in range(steps + 1):                 # the first step warms up
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        F.cross_entropy(fwd(x).float(), y).backward()
        opt.step()
        if i:
            best = min(best, time.perf_counter() - t0)
    return best


def train_examples(index: Path, test_fraction: float, val_fraction: float) -> tuple[int, str]:
    """(examples a training epoch goes over, where the count comes from)."""
    if index.is_file():
        n, src = int(json.loads(index.read_text()).get("n_examples", PAPER_EXAMPLES)), str(index)
    else:
        n, src = PAPER_EXAMPLES, "docs/experiments.md D1 (the dataset is not built yet)"
    return int(round(n * (1 - test_fraction) * (1 - val_fraction))), src


def estimate(cfg, threads: int, steps: int = 3, index: Path | None = None) -> dict:
    """Per network: seconds per epoch, and the trainings' shortest and longest time (seconds)."""
    import torch

    torch.set_num_threads(max(1, int(threads)))
    t = cfg.train
    n, src = train_examples(index or Path("results/paper/dataset/index.json"),
                            float(t.test_fraction), float(t.val_fraction or 0.0))
    per_epoch = -(-n // int(t.batch_size))
    splits = list(t.dag_splits)
    cap, patience = int(t.epochs), t.early_stopping
    least = cap if patience is None else min(cap, int(patience) + 1)
    out = {"examples": n, "examples_from": src, "steps_per_epoch": per_epoch, "splits": splits,
           "epochs_cap": cap, "early_stopping": patience, "threads": int(threads), "networks": {}}
    for m in t.dag_models:
        s = step_seconds(str(m), int(t.batch_size), steps) * per_epoch
        out["networks"][str(m)] = {"epoch_s": round(s, 2), "least_s": round(s * least, 1),
                                   "most_s": round(s * cap, 1)}
    trainings = [v for v in out["networks"].values() for _ in splits]
    out["least_s"] = round(sum(v["least_s"] for v in trainings), 1)
    out["most_s"] = round(sum(v["most_s"] for v in trainings), 1)
    return out


def hours(s: float) -> str:
    return f"{s / 3600:.1f} h" if s >= 5400 else f"{s / 60:.0f} min"


def report(e: dict, lanes: int) -> str:
    """The estimate as lines of text; ``lanes``: trainings that run at once (cores / threads)."""
    lines = [f"reproduce_paper: {len(e['networks'])} networks x {len(e['splits'])} splits, "
             f"{e['examples']} training examples ({e['steps_per_epoch']} steps per epoch; "
             f"{e['examples_from']}), {e['threads']} thread(s) per training"]
    for m, v in e["networks"].items():
        lines.append(f"  {m:8s} {v['epoch_s']:7.1f} s per epoch")
    stop = (f"early stopping after {e['early_stopping']} epochs without gain"
            if e["early_stopping"] is not None else "no early stopping")
    lines.append(f"training: at least {hours(e['least_s'] / lanes)}, at most "
                 f"{hours(e['most_s'] / lanes)} ({e['epochs_cap']} epochs cap, {stop}; "
                 f"{lanes} training(s) at once), plus the data stages and the evaluation")
    return "\n".join(lines)


def main(argv=None) -> None:
    import os

    from .cli import compose_cfg

    p = argparse.ArgumentParser(prog="python -m nbv.estimate", description=__doc__.split("\n")[0])
    p.add_argument("targets", nargs="*", help="Snakemake's arguments: prints only when they name "
                   "reproduce_paper; threads_train=N among them sets --threads")
    p.add_argument("--threads", type=int, default=2,
                   help="threads per training (the workflow's threads_train)")
    p.add_argument("--cores", type=int, default=os.cpu_count() or 1)
    p.add_argument("--steps", type=int, default=3, help="timed steps per network")
    a, rest = p.parse_known_args(argv)
    words = list(a.targets) + list(rest)
    if "reproduce_paper" not in words:
        return
    for w in words:                   # Snakemake's `--config threads_train=N`, as run.sh gets it
        if w.startswith("threads_train=") and w.split("=", 1)[1].isdigit():
            a.threads = int(w.split("=", 1)[1])
    cfg = compose_cfg("paper", [])
    e = estimate(cfg, a.threads, a.steps)
    print(report(e, max(1, a.cores // max(1, a.threads))), flush=True)


if __name__ == "__main__":
    main()
