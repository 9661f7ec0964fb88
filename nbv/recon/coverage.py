"""Coverage, overlap and the density filter, as exact bit-mask algebra.

Definitions (metres, world frame):

* ``DownsizeFiltering`` snaps every point to the centre of its cubic lattice cell of side
  ``leaf`` and keeps one point per cell. Unlike a centroid voxel filter it commutes with union:
  filter(A ∪ B) = filter(A) ∪ filter(B), so P_acu is exactly the union of the filtered
  perceptions and never depends on the order they arrived in. A point moves by at most
  ``leaf * sqrt(3) / 2``.
* ``Coverage(A, W)`` = fraction of the reference points W with a point of A within ``gap``.
* ``overlap(z', P_acu)`` = fraction of the points of z' within ``gap`` of P_acu, each point at its
  lattice cell's centre: ``points`` counts every point (pixel) of the perception, the paper's
  wording (a cell weighs as many points as fell in it); ``cells`` counts the filtered points (one
  per cell).

Fast form: let U be the union of all views' lattice cells. A view is a bit set over U. The
relation "within gap" is precomputed once as two sparse matrices, W x U (``H``) and U x U
(``G``), by KD-tree. Then ``seen_v = H S_v > 0`` (the W points covered by view v) and
``near_v = G S_v > 0`` (the cells within gap of view v) are bit masks, and for any set of
visited views, Coverage = popcount(OR seen) / |W| and overlap(z_j) = popcount(S_j AND OR near)
/ |S_j|, because "within gap of a union" is the OR of "within gap of each part". With point
weights, view j's per-cell point counts n are stored as bit planes B_k (bit k of n), and
overlap(z_j) = sum_k 2^k popcount(B_k AND OR near) / sum n: still exact integer arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree


def snap(points: np.ndarray, leaf: float) -> np.ndarray:
    """Unique lattice cells (int64 (N, 3), sorted) of the points."""
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    c = np.floor(np.asarray(points, np.float64) / leaf).astype(np.int64)
    return _unkeys(np.unique(_keys(c)))


def snap_counts(points: np.ndarray, leaf: float) -> tuple[np.ndarray, np.ndarray]:
    """Unique lattice cells (as :func:`snap`) and the number of points in each (int64)."""
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64)
    c = np.floor(np.asarray(points, np.float64) / leaf).astype(np.int64)
    k, n = np.unique(_keys(c), return_counts=True)
    return _unkeys(k), n.astype(np.int64)


def cell_centres(cells: np.ndarray, leaf: float) -> np.ndarray:
    return (cells.astype(np.float64) + 0.5) * leaf


def popcount(bits: np.ndarray, axis: int = -1) -> np.ndarray:
    """Number of set bits of packed uint8 masks along ``axis``."""
    return np.bitwise_count(bits).sum(axis=axis, dtype=np.int64)


def pack(mask: np.ndarray) -> np.ndarray:
    """Boolean (..., N) -> packed uint8 (..., ceil(N / 8))."""
    return np.packbits(mask, axis=-1)


@dataclass
class ViewMasks:
    """Per-view bit masks of one object (see module doc). Views are rows.

    ``seen`` (V, |W|/8): reference points within gap of the view; ``cells`` (V, |U|/8): the view's
    filtered points; ``near`` (V, |U|/8): cells within gap of the view; ``n_cells`` (V,).
    """

    seen: np.ndarray
    cells: np.ndarray
    near: np.ndarray
    n_cells: np.ndarray
    union_cells: np.ndarray   # (K, 3) int64 lattice cells of U
    n_ref: int

    def _positions(self, cells: np.ndarray) -> np.ndarray:
        """Indices in U of the given lattice cells (which must be in U)."""
        return np.searchsorted(_keys(self.union_cells), _keys(cells))

    def cell_bits(self, cells: np.ndarray) -> np.ndarray:
        """Packed mask over U of the given lattice cells (which must be in U)."""
        m = np.zeros(len(self.union_cells), dtype=bool)
        m[self._positions(cells)] = True
        return pack(m)

    def weight_planes(self, cells: np.ndarray, counts: np.ndarray, n_planes: int) -> np.ndarray:
        """(n_planes, |U|/8) bit planes of per-cell weights: plane k holds bit k of each given
        cell's count (cells must be in U, counts < 2^n_planes)."""
        pos = self._positions(cells)
        out = np.zeros((n_planes, len(self.union_cells)), dtype=bool)
        for k in range(n_planes):
            out[k, pos] = (np.asarray(counts) >> k) & 1
        return pack(out)


_OFF, _MASK = 1 << 20, (1 << 21) - 1


def _keys(cells: np.ndarray) -> np.ndarray:
    """Lattice cells -> sortable int64 keys (|coordinate| < 2^20 cells, i.e. 2 km at 2 mm)."""
    c = cells.astype(np.int64) + _OFF
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def _unkeys(k: np.ndarray) -> np.ndarray:
    return np.stack([(k >> 42) & _MASK, (k >> 21) & _MASK, k & _MASK], axis=1) - _OFF


def view_masks(view_cells: list[np.ndarray], reference: np.ndarray, leaf: float,
               gap: float) -> ViewMasks:
    """Build every view's masks from its lattice cells and the reference cloud W (N, 3)."""
    V = len(view_cells)
    allc = np.concatenate(view_cells) if V else np.zeros((0, 3), np.int64)
    keys_all = _keys(allc)
    ukeys, inv = np.unique(keys_all, return_inverse=True)
    K = len(ukeys)
    first = np.zeros(K, dtype=np.int64)
    first[inv[::-1]] = np.arange(len(inv))[::-1]
    union_cells = allc[first]
    cols = np.repeat(np.arange(V), [len(c) for c in view_cells])
    S = sp.csr_matrix((np.ones(len(inv), dtype=np.float32), (inv, cols)), shape=(K, V))
    centres = cell_centres(union_cells, leaf)
    tu = cKDTree(centres)
    pairs = tu.query_pairs(gap, output_type="ndarray")
    gi = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(K)])
    gj = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(K)])
    G = sp.csr_matrix((np.ones(len(gi), dtype=np.float32), (gi, gj)), shape=(K, K))
    tw = cKDTree(np.asarray(reference, np.float64))
    hw = tw.sparse_distance_matrix(tu, gap, output_type="ndarray")
    H = sp.csr_matrix((np.ones(len(hw), dtype=np.float32), (hw["i"], hw["j"])), shape=(len(reference), K))
    seen = (H @ S).toarray() > 0        # (|W|, V)
    near = (G @ S).toarray() > 0        # (K, V)
    member = S.toarray() > 0            # (K, V)
    return ViewMasks(pack(seen.T), pack(member.T), pack(near.T),
                     np.array([len(c) for c in view_cells], dtype=np.int64), union_cells,
                     len(reference))
