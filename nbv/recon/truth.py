"""The ground truth of one object, shared by labelling (Algorithm 1) and evaluation.

From every view's perceived points (world frame, metres) and the surface sample W_obj: each view
as lattice cells (the density filter), its coverage and "within gap" bit masks
(:func:`.coverage.view_masks`), the reference W (``observable``: the points any view sees, or
``whole``), and the class views' ISS keypoint cells: everything the candidate test
(:class:`.oracle.Candidates`) and the coverage measure read.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, NamedTuple

import numpy as np

from ..runtime import Timer
from ..io import NBVError
from .coverage import ViewMasks, pack, popcount, snap_counts, view_masks
from .grid import GridSpec
from .oracle import Candidates, OracleInputs, OracleParams, iss_keypoint_cells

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

    def inputs(self, codes: np.ndarray, spec: GridSpec) -> OracleInputs:
        """What Algorithm 1 reads (:func:`.oracle.run_oracle`), with the views' grid updates."""
        return OracleInputs(self.masks, self.ref, codes, spec, self.candidates)


def with_reference(gt: GroundTruth, reference: str) -> GroundTruth:
    """The same ground truth measured against another reference (only ``ref`` and the
    candidates' seen masks change; masks, keypoints and point weights are reused)."""
    ref = reference_bits(gt.masks, reference)
    cand = replace(gt.candidates, seen=gt.masks.seen[:gt.n_classes] & ref)
    return GroundTruth(gt.masks, ref, cand, gt.n_classes)


class ViewCells(NamedTuple):
    """Each view's points snapped to the ``leaf`` lattice (:func:`.coverage.snap_counts`), the
    class views first: ``cells`` (int64 (N_v, 3) each) and ``counts`` (the points in each cell)."""

    cells: list[np.ndarray]
    counts: list[np.ndarray]


def view_cells(points_of: Callable[[int], np.ndarray], n_views: int, leaf: float) -> ViewCells:
    """Each view's points (``points_of(v)``) snapped to the ``leaf`` lattice."""
    out = [snap_counts(points_of(v), leaf) for v in range(n_views)]
    return ViewCells([c for c, _ in out], [n for _, n in out])


def build_truth(views: ViewCells, W: np.ndarray, n_classes: int, p: OracleParams,
                timer: Timer | None = None, reuse: GroundTruth | None = None) -> GroundTruth:
    """The ground truth against the reference ``p.reference`` from each view's lattice cells
    (:func:`view_cells`, class views first), whose point counts ``p.overlap == "points"`` reads.
    ``reuse``: the ground truth of an earlier call on the same cells, whose masks and keypoint
    bits are taken as they are."""
    t = timer or Timer()
    cells, counts = views
    if not 0 < p.leaf < p.gap:
        raise NBVError(f"oracle.leaf={p.leaf}: must be in (0, gap={p.gap})")
    if reuse is not None:
        masks, kp = reuse.masks, reuse.candidates.kp
    else:
        with t("masks"):
            masks = view_masks(cells, W, p.leaf, p.gap)
        with t("keypoints"):
            kp = np.stack([masks.cell_bits(iss_keypoint_cells(cells[j], p))
                           for j in range(n_classes)])
    ref = reference_bits(masks, p.reference)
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
