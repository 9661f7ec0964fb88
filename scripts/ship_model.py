"""Ship a trained NBV-Net as the package's default planner model.

    .venv/bin/python scripts/ship_model.py [results/paper/train/example/nbvnet]

Copies the training folder's ``best.pt`` (state dict and its config only) to
``nbv/data/nbvnet_paper.pt`` and the same float16 weights to ``nbv/data/nbvnet_paper.npz`` (what
``nbv plan`` reads without importing PyTorch), writes the model card ``nbv/data/MODEL_CARD.md`` from its
``metrics.json`` and the dataset index, and records the model's choices on a few stored grids in
``tests/data/shipped_choices.npz`` (checked by tests/test_plan.py).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from nbv.planning.base import State  # noqa: E402
from nbv.planning.network import load_network  # noqa: E402
from nbv.networks import SHIPPED_MODEL, SHIPPED_WEIGHTS  # noqa: E402
from nbv.shards import read_index  # noqa: E402


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.strip()


def export_npz(pt: Path, npz: Path) -> None:
    """The state dict of checkpoint ``pt`` as arrays in ``npz`` (no pickle)."""
    ck = torch.load(pt, map_location="cpu", weights_only=True)
    tmp = npz.with_name(npz.stem + ".tmp.npz")
    np.savez(tmp, **{k: v.numpy() for k, v in ck["model"].items()})
    tmp.replace(npz)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder", nargs="?", default="results/paper/train/example/nbvnet")
    ap.add_argument("--grids", type=int, default=12, help="stored grids whose choices are recorded")
    a = ap.parse_args()
    folder = REPO / a.folder
    ck = torch.load(folder / "best.pt", map_location="cpu", weights_only=True)
    m = json.loads((folder / "metrics.json").read_text())
    keep = {k: ck[k] for k in ("format", "model", "model_name", "config", "epoch") if k in ck}
    # float16 on disk (half the size; load_state_dict casts back to the float32 parameters); the
    # recorded choices below are those of these rounded weights
    keep["model"] = {k: v.half() if v.is_floating_point() else v for k, v in keep["model"].items()}
    SHIPPED_MODEL.parent.mkdir(parents=True, exist_ok=True)
    tmp = SHIPPED_MODEL.with_suffix(".tmp")
    torch.save(keep, tmp)
    tmp.replace(SHIPPED_MODEL)
    export_npz(SHIPPED_MODEL, SHIPPED_WEIGHTS)

    index_path = REPO / "results" / m["preset"] / "dataset" / "index.json"
    index = read_index(index_path)
    shards = [index_path.parent / s["path"] for s in index["shards"]]
    # the recorded grids: spread over the held-out evaluation objects' neighbours in the index
    grids = []
    for sp in shards[:: max(1, len(shards) // 4)][:4]:
        with np.load(sp) as z:
            g = z["grids"]
            grids += [g[i] for i in np.linspace(0, len(g) - 1, a.grids // 4).astype(int)]
    grids = np.stack(grids)
    from nbv import kernels

    with kernels.switched(False):                 # the recorded choices: the plain module's
        net = load_network(SHIPPED_MODEL, "nbvnet")
        scores = [net.scores(State(g / 254.0, (), 0, None, False)) for g in grids]
    out = REPO / "tests" / "data" / "shipped_choices.npz"
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, grids=grids, choices=np.array([int(np.argmax(s)) for s in scores]),
                        scores0=scores[0])

    best, sp = m["best"], m["split"]
    cfg = json.loads(ck["config"])
    tr = cfg.get("train", {})
    epochs_run = m.get("epochs_run")
    from nbv.workflow import compose_preset

    s_cov = compose_preset(m["preset"], {"preset": m["preset"], "hydra": [], "meshes": None}
                           ).oracle.s_cov if m["preset"] in ("quick", "paper") else "see conf/"
    card = f"""# Model card: the shipped NBV-Net (`nbv/data/nbvnet_paper.pt`)

The planner `nbv plan` and `nbv reconstruct` use when no `--model` is given. A state dict (weights
stored in float16, rounded from the float32 training; loaded into float32) with its model config (`torch.load(path, weights_only=True)`; `nbv.planning.network.load_network`).
The same weights as plain arrays in `nbv/data/nbvnet_paper.npz`, which `nbv plan` runs in NumPy
(`nbv.planning.numpy_net`, the same scores to float32 rounding) so that it needs no PyTorch.

- **Network**: NBV-Net (`conf/model/nbvnet.yaml`), {m.get("n_params", 0):,} parameters; input a
  32³ occupancy-probability grid of the object's cube, output scores of the 14 views of the
  `even` view sphere (radius 0.4 m, upper hemisphere, looking at the cube's centre).
- **Data**: results folder `{m["preset"]}` ({index["n_examples"]:,} examples from
  {len(index["shards"])} YCB objects, Algorithm 1 labels, S_cov {s_cov}),
  {sp.get("kind")} split: {sp.get("n_train")} train / {sp.get("n_test")} test examples;
  validation objects (chosen on, never trained on): {", ".join(sp.get("val_objects") or []) or "none"}.
- **Training**: {tr.get("optimizer", "adam")}, lr {tr.get("lr")}, batch {tr.get("batch_size")},
  target `{tr.get("target", "hard")}`, {epochs_run} epochs run (checkpoint epoch
  {best.get("epoch")}, chosen on the {m.get("selected_on", "test set")}).
- **Test accuracy** (example-split test set, chosen checkpoint): top-1 {best.get("test_acc", float("nan")):.3f},
  top-3 {best.get("test_top3", float("nan")):.3f}; validation objects top-1
  {best.get("val_acc", float("nan")):.3f}. Coverage on the held-out objects: `results/{m["preset"]}/REPORT.md`.
- **Made by** commit `{git("rev-parse", "--short", "HEAD")}` on {datetime.now(timezone.utc):%Y-%m-%d}
  ({platform.processor() or platform.machine()}), from `{a.folder}`.
- **Reproduce**: `.venv/bin/snakemake reproduce_paper --config epochs={epochs_run}` and then
  `.venv/bin/python scripts/ship_model.py`; the same seed gives the same weights on the same
  machine and build (kernels on).
- **Limits**: trained in simulation on {len(shards)} YCB objects at the paper's sensor (640×480, fx 525 px,
  0.4 m); a grid of another scale, resolution or view sphere is outside what it learned.
"""
    (SHIPPED_MODEL.parent / "MODEL_CARD.md").write_text(card)
    print(f"shipped {folder / 'best.pt'} -> {SHIPPED_MODEL} ({SHIPPED_MODEL.stat().st_size:,} bytes); "
          f"{len(grids)} recorded choices -> {out}; epochs run {epochs_run}")


if __name__ == "__main__":
    main()
