"""Compare two results/<preset>/ trees of the same config: which outputs are the same.

    .venv/bin/python scripts/compare_results.py results/quick /elsewhere/results/quick

Bytes for data files that carry no timing (renders, surfaces, shards: deterministic .npz), values
for the rest with timing fields left out: JSON without keys that name seconds, milliseconds, run
ids or paths; CSV without timing columns; checkpoints tensor for tensor. Prints the count of equal
files and every file that differs or is missing; exits 1 when anything differs.
"""

from __future__ import annotations

import csv
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import torch

SKIP_KEYS = ("seconds", "_ms", "mlflow", "run_id", "timing", "checkpoints", "out", "index",
             "model_uri", "load_avg")


def strip(o):
    if isinstance(o, dict):
        return {k: strip(v) for k, v in o.items() if not any(t in k for t in SKIP_KEYS)}
    if isinstance(o, list):
        return [strip(v) for v in o]
    return o


def same(a: Path, b: Path, rel: Path) -> bool | None:
    if a.suffix == ".npz" and "eval" not in rel.parts:
        return hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()
    if a.suffix == ".npz":
        with np.load(a) as za, np.load(b) as zb:
            return za.files == zb.files and all(np.array_equal(za[k], zb[k]) for k in za.files)
    if a.suffix == ".json":
        return strip(json.loads(a.read_text())) == strip(json.loads(b.read_text()))
    if a.suffix == ".csv":
        def rows(p):
            with open(p, newline="") as f:
                return [{k: v for k, v in r.items() if "_ms" not in k and "second" not in k}
                        for r in csv.DictReader(f)]
        return rows(a) == rows(b)
    if a.suffix == ".pt":
        ca, cb = (torch.load(p, weights_only=True) for p in (a, b))
        return ca.keys() == cb.keys() and ca.get("epoch") == cb.get("epoch") and all(
            torch.equal(ca["model"][k], cb["model"][k]) for k in ca["model"])
    return None                                   # figures, logs, Markdown: not compared


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__)
        return 2
    A, B = map(Path, argv)
    n_same, bad = 0, []
    for a in sorted(A.rglob("*")):
        rel = a.relative_to(A)
        if a.is_dir() or {"logs", "benchmarks"} & set(rel.parts):
            continue
        b = B / rel
        if not b.exists():
            bad.append(f"missing in {B}: {rel}")
            continue
        r = same(a, b, rel)
        if r is True:
            n_same += 1
        elif r is False:
            bad.append(f"differs: {rel}")
    print(f"{n_same} files equal (bytes, or values without timings)")
    print("\n".join(bad) or "no differences")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
