"""Matplotlib figures (headless Agg backend): voxel grids, coverage curves (Fig. 6), grid
snapshots (Fig. 7)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import NUM_CLASSES  # noqa: E402
from .io import atomic_path, load_npz, write_text  # noqa: E402
from .networks import NETWORKS, network_label  # noqa: E402
from .planning.utilities import CLASSIC  # noqa: E402
from .shards import dequantise  # noqa: E402
from .tables import curves, read_csv  # noqa: E402

OCCUPIED = (0.12, 0.35, 0.85, 0.9)   # blue, as in the paper's figures
UNKNOWN = (0.93, 0.62, 0.0, 0.35)    # orange, translucent
COLORS = {"oracle": "#111111", "oracle_free": "#6b3fa0", "lookahead_free_sum": "#8c564b",
          "random": "#c9b400",
          "unknown_voxels": "#2a9d3a", "entropy_ig": "#d62728",
          **{n.name: n.color for n in NETWORKS.values()}}
# the networks are drawn last, thicker and with markers, so that one equal to a baseline (or to
# another network) stays visible
MARKERS = {n.name: n.marker for n in NETWORKS.values()}


def save(fig, path) -> None:
    """Save a figure atomically (PNG, fixed metadata so the bytes do not carry a timestamp)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png", metadata={"Software": None})
    plt.close(fig)


def voxel_faces(mask: np.ndarray) -> np.ndarray:
    """The visible faces of a voxel mask [x, y, z]: quads (F, 4, 3) in voxel units (voxel (i, j, k)
    spans [i, i+1] x [j, j+1] x [k, k+1]), one per face of a True voxel whose neighbour across it
    is False or outside the grid. (What ``Axes3D.voxels`` draws, as one array.)"""
    m = np.pad(np.asarray(mask, bool), 1)
    quads = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for side in (0, 1):
            exposed = m & ~np.roll(m, -1 if side else 1, axis=a)
            idx = np.argwhere(exposed[1:-1, 1:-1, 1:-1]).astype(float)
            corner = np.zeros((4, 3))
            corner[:, a] = side
            corner[:, b] = (0, 1, 1, 0)
            corner[:, c] = (0, 0, 1, 1)
            quads.append(idx[:, None, :] + corner[None])
    return np.concatenate(quads)


def draw_grid(ax, prob: np.ndarray, title: str = "", unknown_tol: float = 0.01) -> None:
    """Voxels of a probability grid [x, y, z]: occupied (p > 0.5) blue, unknown (p = 0.5) yellow."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    occ = prob > 0.5 + unknown_tol
    unk = np.abs(prob - 0.5) <= unknown_tol
    # occupied voxels as cubes (their visible faces, one collection: ``ax.voxels`` makes one per
    # voxel and took ~5 s a grid); unknown ones (many, interior) as translucent markers at their
    # centres
    ax.add_collection3d(Poly3DCollection(voxel_faces(occ), facecolors=OCCUPIED, shade=True,
                                         edgecolors=(0.05, 0.15, 0.4, 0.6), linewidths=0.2))
    u = np.argwhere(unk) + 0.5
    ax.scatter(u[:, 0], u[:, 1], u[:, 2], s=5, c=[UNKNOWN[:3]], alpha=UNKNOWN[3], marker="s",
               linewidths=0)
    r = prob.shape[0]
    ax.set_xlim(0, r)
    ax.set_ylim(0, r)
    ax.set_zlim(0, r)
    ax.set_title(title, fontsize=8)
    ax.set_axis_off()
    ax.view_init(elev=25, azim=-60)


def grid_legend(fig) -> None:
    """The figure-level legend of :func:`draw_grid`'s colours (free voxels are not drawn)."""
    from matplotlib.patches import Patch

    fig.legend(handles=[Patch(facecolor=OCCUPIED, edgecolor=(0.05, 0.15, 0.4), label="occupied (p > 0.5)"),
                        Patch(facecolor=UNKNOWN[:3], alpha=0.6, label="unknown (p = 0.5)"),
                        Patch(facecolor="white", edgecolor="0.6", label="free (not drawn)")],
               loc="lower center", ncol=3, fontsize=8, frameon=False)


def grid_panel(grids: list[np.ndarray], titles: list[str], path, cols: int = 4,
               suptitle: str | None = None) -> None:
    """Occupancy grids [x, y, z] (32^3 voxels over the object's cube) side by side, with the
    colour legend and an optional figure title."""
    rows = int(np.ceil(len(grids) / cols))
    fig = plt.figure(figsize=(3 * cols, 3 * rows + 0.7))
    for i, (g, t) in enumerate(zip(grids, titles)):
        draw_grid(fig.add_subplot(rows, cols, i + 1, projection="3d"), g, t)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    grid_legend(fig)
    save(fig, path)


def _draw_curves(ax, steps, planners, protocol, title, pad=None):
    """Mean coverage (%) +- one standard deviation against the views taken, one line per planner;
    the x axis ends at the protocol's longest episode (the budget, or the paper protocol's
    longest run)."""
    from matplotlib.ticker import MaxNLocator

    order = [p for p in planners if p not in MARKERS] + [p for p in planners if p in MARKERS]
    n = 0
    for k, p in enumerate(order):
        c = curves(steps, p, protocol, pad)
        if c.size == 0:
            continue
        n = max(n, c.shape[1])
        x = np.arange(c.shape[1])
        m, s = c.mean(0), c.std(0)
        col = COLORS.get(p)
        ls = "--" if p.startswith("oracle") else ("-." if p in CLASSIC else "-")
        net = p in MARKERS
        ax.plot(x, m, ls, color=col, label=p, lw=2.0 if net else 1.4, zorder=3 + k,
                marker=MARKERS.get(p), ms=4, markevery=1, markerfacecolor="white" if net else None)
        ax.fill_between(x, np.clip(m - s, 0, 100), np.clip(m + s, 0, 100), color=col, alpha=0.10,
                        zorder=1)
    ax.set(title=title, xlabel="next-best views after the initial view", ylabel="coverage (%)")
    ax.grid(alpha=0.3)
    ax.set_ylim(0, 100)
    if n > 1:
        ax.set_xlim(-0.3, n - 1 + 0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def plot_object_coverage(steps_csv: Path, out: Path, name: str) -> None:
    """One object: coverage against iteration per planner, budget and paper protocols."""
    steps = read_csv(steps_csv)
    planners = list(dict.fromkeys(r["planner"] for r in steps))
    protos = [p for p in ("budget", "paper") if any(r["protocol"] == p for r in steps)]
    fig, axes = plt.subplots(1, len(protos), figsize=(5.5 * len(protos), 4.6), squeeze=False)
    for ax, proto in zip(axes[0], protos):
        pad = _protocol_pad(steps, proto)
        label = PROTOCOLS.get(proto, proto)
        _draw_curves(ax, steps, planners, proto, f"{name}: {label}", pad)
    _shared_legend(fig, axes)
    save(fig, out)


PROTOCOLS = {"budget": "fixed budget (best unvisited view)",
             "paper": "paper protocol (stop on a repeat, carried forward)"}


def _protocol_pad(steps, protocol: str) -> int:
    """Points per curve of ``protocol``: its longest episode + 1."""
    return max((int(r["step"]) for r in steps if r["protocol"] == protocol), default=0) + 1


def _shared_legend(fig, axes) -> None:
    """One legend for every panel, below them."""
    handles, labels = {}, []
    for ax in np.ravel(axes):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in handles:
                handles[lab] = h
                labels.append(lab)
    fig.tight_layout(rect=(0, 0.07, 1, 0.95))
    fig.legend([handles[lab] for lab in labels], labels, loc="lower center",
               ncol=min(len(labels), 8), fontsize=8, frameon=False)


def plot_fig6(evals: list[dict], planners: list[str], out: Path, preset: str | None = None,
              split: str = "example") -> None:
    """The paper's Fig. 6: coverage of each held-out object against the views taken, every
    planner; top row the fixed budget, bottom row the paper protocol."""
    n = len(evals)
    fig, axes = plt.subplots(2, n, figsize=(4.6 * n, 8.4), squeeze=False)
    for j, ev in enumerate(evals):
        name = ev["summary"]["object"]
        for i, proto in enumerate(("budget", "paper")):
            _draw_curves(axes[i][j], ev["steps"], planners, proto,
                         f"{name}\n{PROTOCOLS[proto]}", _protocol_pad(ev["steps"], proto))
    where = f"{preset} preset, " if preset else ""
    fig.suptitle(f"Coverage of the held-out objects ({where}networks trained on the {split} "
                 "split; mean ± s.d. over the episodes)", fontsize=11)
    _shared_legend(fig, axes)
    save(fig, out)


def plot_fig7(ev: dict, planner: str, protocol: str, episode: int, out: Path,
              preset: str | None = None) -> str | None:
    rows = [r for r in ev["steps"] if r["planner"] == planner and r["protocol"] == protocol
            and int(r["episode"]) == episode]
    gpath = ev["dir"] / "grids.npz"
    if not rows or not gpath.is_file():
        return None
    grids = load_npz(gpath, what="evaluation grids")["grids"]
    rows = sorted(rows, key=lambda r: int(r["step"]))
    gs, titles = [], []
    for r in rows:
        gi = int(r["grid_index"])
        if gi < 0:
            return None
        gs.append(dequantise(grids[gi]))
        v = "initial" if int(r["view"]) < 0 else f"class {r['view']}"
        titles.append(f"view {r['step']} ({v}): coverage {100 * float(r['coverage']):.1f}%")
    what = f"{ev['summary']['object']}, {planner}, {protocol} protocol, episode {episode}"
    grid_panel(gs, titles, out, cols=min(4, len(gs)), suptitle=f"Reconstruction of {what}"
               f"{' (' + preset + ' preset)' if preset else ''}: the grid after each view")
    return what


def save_confusion(out: Path, conf: np.ndarray, title: str) -> None:
    lines = ["true\\pred," + ",".join(str(c) for c in range(conf.shape[1]))]
    lines += [f"{i}," + ",".join(str(int(v)) for v in row) for i, row in enumerate(conf)]
    write_text(out / "confusion.csv", "\n".join(lines) + "\n")
    rown = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    im = ax.imshow(rown, cmap="Blues", vmin=0, vmax=1)
    for i in range(conf.shape[0]):
        for j in range(conf.shape[1]):
            if conf[i, j]:
                ax.text(j, i, int(conf[i, j]), ha="center", va="center", fontsize=6,
                        color="white" if rown[i, j] > 0.5 else "black")
    ax.set(xlabel="predicted class", ylabel="true class (oracle NBV)", title=title,
           xticks=range(conf.shape[1]), yticks=range(conf.shape[0]))
    fig.colorbar(im, ax=ax, label="fraction of the true class")
    fig.tight_layout()
    with atomic_path(out / "confusion.png") as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def dataset_figures(shards, tabs, out: Path, n_grids: int = 4, preset: str = "") -> list[Path]:
    """The dataset summary's figures: the class histogram stacked by object, the reconstruction
    lengths and the first grid of ``n_grids`` objects (PNG files in ``out``)."""
    paths = []
    hist = tabs["class_histogram"].set_index("object").drop(index="TOTAL")
    fig, ax = plt.subplots(figsize=(8, 3.5))
    bottom = np.zeros(NUM_CLASSES)
    cmap = plt.get_cmap("tab20" if len(hist) > 10 else "tab10")
    for k, (obj, row) in enumerate(hist.iterrows()):
        ax.bar(range(NUM_CLASSES), row.values, bottom=bottom, label=obj, color=cmap(k % cmap.N))
        bottom += row.values
    ax.set_xlabel("NBV class (oracle label)")
    ax.set_ylabel("examples")
    ax.set_xticks(range(NUM_CLASSES))
    ax.set_title(f"Oracle labels per class, stacked by object ({preset} preset)")
    ax.legend(fontsize=6, ncol=2, title="object", title_fontsize=7, loc="upper left",
              bbox_to_anchor=(1.01, 1.0))
    save(fig, out / "class_histogram.png")
    paths.append(out / "class_histogram.png")
    it = tabs["iterations_histogram"]
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.bar(it["iterations"], it["reconstructions"])
    ax.set_xlabel("next-best views per reconstruction (examples it gives)")
    ax.set_ylabel("reconstructions")
    ax.set_title(f"Oracle reconstruction lengths ({preset} preset)", fontsize=9)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    save(fig, out / "iterations_histogram.png")
    paths.append(out / "iterations_histogram.png")
    grids, titles = [], []
    for s in shards:
        if len(grids) >= n_grids:
            break
        for i in range(min(1, s.n)):
            grids.append(dequantise(s.grids[i]))
            titles.append(f"{s.meta['object']} it{s.fields['iteration'][i]} -> v*={s.labels[i]}")
    if grids:
        grid_panel(grids[:n_grids], titles[:n_grids], out / "grids.png",
                   suptitle=f"First example of {min(n_grids, len(grids))} objects ({preset} "
                   "preset): the grid after the initial view, v* the oracle's label")
        paths.append(out / "grids.png")
    return paths


def plot_training_curves(metrics: list[dict], out: Path, preset: str | None = None) -> None:
    """The paper's Fig. 5: test accuracy (solid) and training accuracy (dashed) per epoch, one
    colour per training, as ``out/curves.png``."""
    from .tables import seeded

    fig, ax = plt.subplots(figsize=(7, 4.5))
    with_seed = seeded(metrics)
    for i, m in enumerate(metrics):
        h, c = m["history"], f"C{i % 10}"
        label = network_label(m["model"]) + (f" seed {m.get('seed')}" if with_seed else "")
        ax.plot(h["epoch"], h["test_acc"], color=c, lw=1.6, label=f"{label} test")
        ax.plot(h["epoch"], h["train_acc"], color=c, lw=1.0, ls="--", label=f"{label} train")
    splits = sorted({m["split"]["kind"] for m in metrics})
    where = f"{preset} preset, " if preset else ""
    ax.set(xlabel="epoch", ylabel="accuracy (top-1)", ylim=(0, 1),
           title=f"Training and test accuracy ({where}{'/'.join(splits)} split)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    with atomic_path(out / "curves.png") as tmp:
        fig.savefig(tmp, dpi=130, format="png")
    plt.close(fig)
