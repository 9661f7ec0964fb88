"""The ground truth of one object, shared by labelling (Algorithm 1) and evaluation.

From every view's perceived points (world frame, metres) and the surface sample W_obj: each view
as lattice cells (the density filter), its coverage and "within gap" bit masks
(:func:`.coverage.view_masks`), the reference W (``observable``: the points any view sees, or
``whole``), and the class views' ISS keypoint cells: everything the candidate test
(:class:`.oracle.Candidates`) and the coverage measure read.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..app import Timer
from ..io import NBVError
from .coverage import ViewMasks, pack, popcount, snap_counts, view_masks
from .oracle import Candidates, OracleParams, iss_keypoint_cells

REFERENCES = ("observable", "whole")


def reference_bits(masks: ViewMasks, kind: str) -> np.ndarray:
    """Packed reference mask over W: ``whole`` (every point) or ``observable`` (seen by any view)."""
    if kind == "whole":
        return pack(np.ones(masks.n_ref, dtype=bool))
    if kind == "observable":
        return np.bitwise_or.reduce(masks.seen, axis=0)
    raise NBVError(f"oracle.reference={kind!r}: expected 'observable' or 'whole'")


@dataclass
class GroundTruth:
    """``masks`` rows are the views (the ``n_classes`` class views first); ``ref`` the packed
    reference; ``candidates`` the class views' data for the candidate test."""

    masks: ViewMasks
    ref: np.ndarray
    candidates: Candidates
    n_classes: int

    @property
    def n_ref(self) -> int:
        return int(popcount(self.ref))

    @property
    def observable_fraction(self) -> float:
        """Fraction of W_obj that any view sees."""
        return float(popcount(np.bitwise_or.reduce(self.masks.seen, axis=0))) / self.masks.n_ref


def with_reference(gt: GroundTruth, reference: str) -> GroundTruth:
    """The same ground truth measured against another reference (only ``ref`` and the
    candidates' seen masks change; masks, keypoints and point weights are reused)."""
    ref = reference_bits(gt.masks, reference)
    cand = replace(gt.candidates, seen=gt.masks.seen[:gt.n_classes] & ref)
    return GroundTruth(gt.masks, ref, cand, gt.n_classes)


def view_cells(points_of: Callable[[int], np.ndarray], n_views: int,
               leaf: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Each view's points (``points_of(v)``) snapped to the ``leaf`` lattice: (cells, counts)."""
    out = [snap_counts(points_of(v), leaf) for v in range(n_views)]
    return [c for c, _ in out], [n for _, n in out]


def build_truth(cells: list[np.ndarray], W: np.ndarray, n_classes: int, p: OracleParams,
                reference: str, timer: Timer | None = None,
                counts: list[np.ndarray] | None = None, masks: ViewMasks | None = None,
                kp: np.ndarray | None = None) -> GroundTruth:
    """The ground truth from each view's lattice cells (:func:`view_cells`, class views first)
    and, for ``p.overlap == "points"``, the class views' per-cell point counts. ``masks`` and
    ``kp`` (the keypoint bits) of an earlier call on the same cells may be passed to reuse them."""
    t = timer or Timer()
    if not 0 < p.leaf < p.gap:
        raise NBVError(f"oracle.leaf={p.leaf}: must be in (0, gap={p.gap})")
    if masks is None:
        with t("masks"):
            masks = view_masks(cells, W, p.leaf, p.gap)
    if kp is None:
        with t("keypoints"):
            kp = np.stack([masks.cell_bits(iss_keypoint_cells(cells[j], p))
                           for j in range(n_classes)])
    ref = reference_bits(masks, reference)
    planes = n_points = None
    if p.overlap == "points":
        if counts is None:
            raise NBVError("oracle.overlap=points needs each view's point counts")
        n_planes = max(1, int(max((int(n.max()) for n in counts[:n_classes] if len(n)),
                                  default=1)).bit_length())
        planes = np.stack([masks.weight_planes(cells[j], counts[j], n_planes)
                           for j in range(n_classes)], axis=1)
        n_points = np.array([int(n.sum()) for n in counts[:n_classes]], dtype=np.int64)
    cand = Candidates(masks.seen[:n_classes] & ref, masks.cells[:n_classes],
                      masks.n_cells[:n_classes], kp, planes, n_points)
    return GroundTruth(masks, ref, cand, n_classes)
