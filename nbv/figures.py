"""Matplotlib figures (headless Agg backend): voxel grids, coverage curves (Fig. 6), grid
snapshots (Fig. 7), the dataset's histograms, training curves (Fig. 5), the confusion matrix.

Every figure is written by :func:`save`, which records in the PNG what the figure drew, read
from its own artists (:func:`drawn`: titles, axis labels, legend entries, stacked bars, each
panel's row and column), and any text that is clipped or overlaps a title; :func:`figure_labels`
reads it back, so that a caption can be checked against the figure it describes."""

from __future__ import annotations

import json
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


# 30 colours for the objects of a figure, pairwise at least 20 apart in CIELAB (CIE76 ΔE):
# tab10, then the colours of matplotlib's qualitative maps chosen one at a time farthest from
# those already taken (none lighter than L* 88, so that none vanishes on white)
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf", "#fdc086", "#a1d99b", "#fccde5", "#f0027f",
           "#637939", "#a6761d", "#fb8072", "#1b9e77", "#393b79", "#e6ab02", "#9e9ac8",
           "#a6cee3", "#bf5b17", "#b3de69", "#7b4173", "#e7969c", "#dbdb8d", "#8dd3c7",
           "#ad494a", "#de9ed6")
HATCHES = ("", "//", "\\\\", "xx")     # from the 31st object on, the colours repeat hatched


def object_style(k: int) -> tuple[str, str]:
    """(colour, hatch) of the ``k``-th object of a figure: distinct for the first
    ``len(PALETTE) * len(HATCHES)`` objects (a hatch only after the 30 colours)."""
    return PALETTE[k % len(PALETTE)], HATCHES[(k // len(PALETTE)) % len(HATCHES)]


def _hex(c) -> str | None:
    from matplotlib.colors import to_hex

    try:
        return to_hex(c, keep_alpha=False)
    except (ValueError, TypeError):
        return None


def _entry(handle, text) -> dict:
    """A legend entry: its label and what its handle shows (colour, line style, hatch)."""
    from matplotlib.lines import Line2D

    if isinstance(handle, Line2D):
        return {"label": text.get_text(), "color": _hex(handle.get_color()),
                "linestyle": handle.get_linestyle(), "marker": str(handle.get_marker())}
    face = handle.get_facecolor() if hasattr(handle, "get_facecolor") else None
    return {"label": text.get_text(), "color": _hex(face),
            "hatch": handle.get_hatch() if hasattr(handle, "get_hatch") else None}


def _legend(leg) -> dict | None:
    if leg is None:
        return None
    return {"title": leg.get_title().get_text(),
            "entries": [_entry(h, t) for h, t in zip(leg.legend_handles, leg.get_texts())]}


def _bars(ax) -> dict | None:
    """The axes' bar series: their labels, colours and hatches, and whether each stands on the
    ones before it (a stacked bar chart: every series but the first starts at their sum)."""
    from matplotlib.container import BarContainer

    series = [c for c in ax.containers if isinstance(c, BarContainer)]
    if not series:
        return None
    base = np.zeros(len(series[0].patches))
    stacked = True
    for c in series:
        ys = np.array([r.get_y() for r in c.patches])
        hs = np.array([r.get_height() for r in c.patches])
        if len(ys) != len(base) or not np.allclose(ys, base):
            stacked = False
            break
        base = base + hs
    return {"series": [{"label": c.get_label(), "color": _hex(c.patches[0].get_facecolor()),
                        "hatch": c.patches[0].get_hatch() or ""} for c in series if c.patches],
            "stacked": stacked and len(series) > 1}


def _range(y) -> list[float] | None:
    y = np.asarray(y, dtype=np.float64).ravel()
    y = y[np.isfinite(y)]
    return [round(float(y.min()), 6), round(float(y.max()), 6)] if y.size else None


def _panel(ax) -> dict:
    ss = ax.get_subplotspec()
    kind = "3d" if ax.name == "3d" else ("colorbar" if hasattr(ax, "_colorbar") else "2d")
    out = {"kind": kind, "row": ss.rowspan.start if ss is not None else None,
           "col": ss.colspan.start if ss is not None else None, "title": ax.get_title(),
           "xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(), "legend": _legend(ax.get_legend())}
    if kind == "2d":
        out["xticks"] = [t.get_text() for t in ax.get_xticklabels()]
        out["lines"] = [{"label": ln.get_label(), "color": _hex(ln.get_color()),
                         "linestyle": ln.get_linestyle(), "y_range": _range(ln.get_ydata())}
                        for ln in ax.get_lines() if not ln.get_label().startswith("_")]
        out["bars"] = _bars(ax)
    return out


def _texts(fig) -> list[tuple[str, object, object]]:
    """(role, text artist, its axes or None): every title, axis label, legend text and figure
    text that the figure shows."""
    out = []
    if fig._suptitle is not None and fig._suptitle.get_text():
        out.append(("suptitle", fig._suptitle, None))
    out += [("figure text", t, None) for t in fig.texts if t is not fig._suptitle]
    for leg in fig.legends:
        out += [("legend", t, None) for t in [leg.get_title(), *leg.get_texts()]]
    for ax in fig.axes:
        out += [("title", t, ax) for t in (ax._left_title, ax.title, ax._right_title)]
        if ax.name != "3d":
            out += [("xlabel", ax.xaxis.label, ax), ("ylabel", ax.yaxis.label, ax)]
        if ax.get_legend() is not None:
            leg = ax.get_legend()
            out += [("legend", t, ax) for t in [leg.get_title(), *leg.get_texts()]]
    return [(r, t, a) for r, t, a in out if t.get_visible() and t.get_text().strip()]


def _problems(fig, renderer, area) -> list[str]:
    """Texts outside ``area`` (the saved region, display units: clipped in the PNG), two texts
    that overlap, and a title or axis label over another panel's plotting area."""
    texts = [(r, t, a, t.get_window_extent(renderer)) for r, t, a in _texts(fig)]
    out = []
    for r, t, a, bb in texts:
        if (bb.x0 < area.x0 - 1 or bb.y0 < area.y0 - 1 or bb.x1 > area.x1 + 1
                or bb.y1 > area.y1 + 1):
            out.append(f"clipped {r}: {t.get_text()!r}")
    for i, (r1, t1, _, b1) in enumerate(texts):
        for r2, t2, _, b2 in texts[i + 1:]:
            if b1.overlaps(b2) and not (r1 == r2 == "legend"):
                out.append(f"{r1} {t1.get_text()!r} overlaps {r2} {t2.get_text()!r}")
    for r, t, a, bb in texts:
        if r not in ("title", "suptitle", "xlabel", "ylabel"):
            continue
        for ax in fig.axes:
            if ax is a or ax.name == "3d" or not ax.get_visible():
                continue
            if bb.overlaps(ax.get_window_extent(renderer)):
                out.append(f"{r} {t.get_text()!r} overlaps a panel")
    return out


def drawn(fig, tight: bool = True) -> dict:
    """What ``fig`` shows, from its own artists: its title, each panel (kind, row and column,
    title, axis labels, x tick labels, labelled lines, bar series and whether they are stacked,
    legend) and the figure legends (title, entries with colour, line style or hatch); and
    ``problems``, every text clipped in the saved image (``tight``: saved with
    ``bbox_inches="tight"``) or overlapping another text or another panel."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    if tight:
        pad = 0.1 * fig.dpi          # savefig's pad_inches
        area = fig.get_tightbbox(renderer).transformed(fig.dpi_scale_trans).padded(pad)
    else:
        area = fig.bbox
    sup = fig._suptitle.get_text() if fig._suptitle is not None else ""
    return {"suptitle": sup, "panels": [_panel(ax) for ax in fig.axes],
            "legends": [_legend(leg) for leg in fig.legends],
            "problems": _problems(fig, renderer, area)}


LABELS_KEY = "nbv:labels"     # the PNG text chunk that holds :func:`drawn`


def save(fig, path, dpi: int = 110) -> dict:
    """Save a figure atomically as PNG (``bbox_inches="tight"``, fixed metadata so the bytes do
    not carry a timestamp), with what it drew (:func:`drawn`) in its ``nbv:labels`` text chunk;
    returns that."""
    labels = drawn(fig)
    meta = {"Software": None, LABELS_KEY: json.dumps(labels, sort_keys=True, ensure_ascii=True)}
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png", metadata=meta)
    plt.close(fig)
    return labels


def figure_labels(path) -> dict:
    """What the PNG at ``path`` drew, as :func:`save` recorded it (:func:`drawn`)."""
    from PIL import Image

    with Image.open(path) as im:
        text = im.text.get(LABELS_KEY)
    if text is None:
        raise ValueError(f"{path}: no {LABELS_KEY} record (not written by nbv.figures.save)")
    return json.loads(text)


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
    """Voxels of a probability grid [x, y, z]: occupied (p > 0.5) blue, unknown (p = 0.5)
    orange, free not drawn."""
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
    """``out/confusion.csv`` and ``out/confusion.png``: the counts (true class by row) and the
    row-normalised matrix with its counts, ``title`` above it (wrapped to the figure's width)."""
    import textwrap

    lines = ["true\\pred," + ",".join(str(c) for c in range(conf.shape[1]))]
    lines += [f"{i}," + ",".join(str(int(v)) for v in row) for i, row in enumerate(conf)]
    write_text(out / "confusion.csv", "\n".join(lines) + "\n")
    rown = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(6.4, 5.6), layout="constrained")
    im = ax.imshow(rown, cmap="Blues", vmin=0, vmax=1)
    for i in range(conf.shape[0]):
        for j in range(conf.shape[1]):
            if conf[i, j]:
                ax.text(j, i, int(conf[i, j]), ha="center", va="center", fontsize=6,
                        color="white" if rown[i, j] > 0.5 else "black")
    ax.set(xlabel="predicted class", ylabel="true class (oracle NBV)",
           xticks=range(conf.shape[1]), yticks=range(conf.shape[0]))
    # above the matrix and its colour bar both (an axes title runs over the colour bar)
    fig.suptitle(textwrap.fill(title, 72), fontsize=10)
    fig.colorbar(im, ax=ax, label="fraction of the true class")
    save(fig, out / "confusion.png", dpi=120)


def dataset_figures(shards, tabs, out: Path, n_grids: int = 4, preset: str = "") -> list[Path]:
    """The dataset summary's figures: the class histogram stacked by object, the reconstruction
    lengths and the first grid of ``n_grids`` objects (PNG files in ``out``)."""
    paths = []
    hist = tabs["class_histogram"].set_index("object").drop(index="TOTAL")
    fig, ax = plt.subplots(figsize=(8, 3.5))
    bottom = np.zeros(NUM_CLASSES)
    for k, (obj, row) in enumerate(hist.iterrows()):
        color, hatch = object_style(k)
        ax.bar(range(NUM_CLASSES), row.values, bottom=bottom, label=obj, color=color,
               hatch=hatch or None, edgecolor="white" if hatch else None, linewidth=0)
        bottom += row.values
    ax.set_xlabel("NBV class (oracle label)")
    ax.set_ylabel("examples")
    ax.set_xticks(range(NUM_CLASSES))
    ax.set_title(f"Oracle labels per class, stacked by object ({preset} preset)")
    # the legend lists the objects from the top of the stacks down
    handles, names = ax.get_legend_handles_labels()
    ax.legend(handles[::-1], names[::-1], fontsize=6, ncol=1 + (len(hist) > 15), title="object",
              title_fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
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
    colour per training (:data:`PALETTE`), as ``out/curves.png``."""
    from .tables import seeded

    fig, ax = plt.subplots(figsize=(7, 4.5))
    with_seed = seeded(metrics)
    for i, m in enumerate(metrics):
        h, c = m["history"], object_style(i)[0]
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
    save(fig, out / "curves.png", dpi=130)
