"""Matplotlib figures (headless Agg backend): voxel grids, histograms."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .io import atomic_path  # noqa: E402

OCCUPIED = (0.12, 0.35, 0.85, 0.9)   # blue, as in the paper's figures
UNKNOWN = (0.98, 0.80, 0.10, 0.10)   # yellow, translucent


def save(fig, path) -> None:
    """Save a figure atomically (PNG, fixed metadata so the bytes do not carry a timestamp)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png", metadata={"Software": None})
    plt.close(fig)


def draw_grid(ax, prob: np.ndarray, title: str = "", unknown_tol: float = 0.01) -> None:
    """Voxels of a probability grid [x, y, z]: occupied (p > 0.5) blue, unknown (p = 0.5) yellow."""
    occ = prob > 0.5 + unknown_tol
    unk = np.abs(prob - 0.5) <= unknown_tol
    # occupied voxels as cubes; unknown ones (many, interior) as translucent markers at their centres
    ax.voxels(occ, facecolors=OCCUPIED, edgecolor=(0.05, 0.15, 0.4, 0.6), linewidth=0.2)
    u = np.argwhere(unk) + 0.5
    ax.scatter(u[:, 0], u[:, 1], u[:, 2], s=3, c=[UNKNOWN[:3]], alpha=0.2, marker="s", linewidths=0)
    r = prob.shape[0]
    ax.set_xlim(0, r)
    ax.set_ylim(0, r)
    ax.set_zlim(0, r)
    ax.set_title(title, fontsize=8)
    ax.set_axis_off()
    ax.view_init(elev=25, azim=-60)


def grid_panel(grids: list[np.ndarray], titles: list[str], path, cols: int = 4) -> None:
    rows = int(np.ceil(len(grids) / cols))
    fig = plt.figure(figsize=(3 * cols, 3 * rows))
    for i, (g, t) in enumerate(zip(grids, titles)):
        draw_grid(fig.add_subplot(rows, cols, i + 1, projection="3d"), g, t)
    save(fig, path)
