"""Train/test splits: the paper's 80/20 split of examples, and an object-level split.

An example split of 14 objects puts grids of the same object (often from neighbouring initial
views) on both sides, so it measures in-distribution accuracy only; the object split holds whole
objects out and measures generalisation to unseen shapes. Both are fixed by ``split_seed``,
independently of the training seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..geometry.poses import base_name
from ..geometry.sources import check_not_test
from ..io import NBVError


def example_split(n: int, test_fraction: float = 0.2, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random ``1 - test_fraction`` / ``test_fraction`` split of ``n`` examples (sorted indices)."""
    if not 0.0 < test_fraction < 1.0:
        raise NBVError(f"train.test_fraction={test_fraction}: must be between 0 and 1")
    n_test = int(round(n * test_fraction))
    if n_test < 1 or n_test >= n:
        raise NBVError(f"example split: {n} examples cannot be split {1 - test_fraction:.0%}/"
                       f"{test_fraction:.0%} (needs at least one example on each side)")
    g = torch.Generator().manual_seed(int(seed))
    perm = torch.randperm(n, generator=g)
    return perm[n_test:].sort().values, perm[:n_test].sort().values


def object_split(objects: Sequence[str] | np.ndarray, test_fraction: float = 0.2, seed: int = 0,
                 test_objects: Sequence[str] | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """Hold whole objects out: ``test_objects`` if given, else ``round(test_fraction * K)`` (at
    least one) of the K objects, drawn with ``seed``. Returns (train idx, test idx, test objects)."""
    objects = np.asarray(objects).astype(str)
    names = sorted(set(objects.tolist()))
    if len(names) < 2:
        raise NBVError(f"object split: needs at least two objects, the dataset has {names}")
    if test_objects:
        held = sorted({str(o) for o in test_objects})
        unknown = [o for o in held if o not in names]
        if unknown:
            raise NBVError(f"train.test_objects: {unknown} not in the dataset (objects: {names})")
        if len(held) == len(names):
            raise NBVError("train.test_objects: holds every object out, nothing left to train on")
    else:
        k = min(max(1, int(round(len(names) * test_fraction))), len(names) - 1)
        g = torch.Generator().manual_seed(int(seed))
        perm = torch.randperm(len(names), generator=g).tolist()
        held = sorted(names[i] for i in perm[:k])
    is_test = torch.from_numpy(np.isin(objects, held))
    idx = torch.arange(len(objects))
    return idx[~is_test], idx[is_test], held


def pick_objects(names: list[str], fraction: float, seed: int, explicit=None,
                 what: str = "train.val_objects") -> list[str]:
    """``explicit`` (checked against ``names``) or ``round(fraction * K)`` of the K ``names`` (at
    least one when the fraction is > 0, never all), drawn with ``seed``."""
    if explicit:
        held = sorted({str(o) for o in explicit})
        unknown = [o for o in held if o not in names]
        if unknown:
            raise NBVError(f"{what}: {unknown} not among the objects left for it ({names})")
    elif fraction > 0:
        k = min(max(1, int(round(len(names) * fraction))), len(names) - 1)
        perm = torch.randperm(len(names), generator=torch.Generator().manual_seed(int(seed))).tolist()
        held = sorted(names[i] for i in perm[:k])
    else:
        return []
    if len(held) >= len(names):
        raise NBVError(f"{what}: would hold every object out, nothing left to train on")
    return held


@dataclass(frozen=True)
class SplitSpec:
    """How the examples are split (``train.split``, ``test_fraction``, ``split_seed``,
    ``test_objects``, ``val_fraction``, ``val_objects``): ``kind`` = ``example`` | ``object``."""

    kind: str = "example"
    test_fraction: float = 0.2
    seed: int = 0
    test_objects: Sequence[str] | None = None
    val_fraction: float = 0.0
    val_objects: Sequence[str] | None = None


def make_split(objects, spec: SplitSpec = SplitSpec()
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """The examples of ``objects`` (each example's object) split per ``spec``: (train idx, test
    idx, validation idx, description for metrics.json). The validation set holds whole objects
    out of training and testing (``val_objects``, else ``round(val_fraction * K)`` of the objects
    the test split leaves), for choosing checkpoints and hyperparameters on shapes the network
    never trained on."""
    kind, test_fraction, seed = spec.kind, spec.test_fraction, spec.seed
    test_objects, val_fraction, val_objects = spec.test_objects, spec.val_fraction, spec.val_objects
    # every pose of an object (``<object>.pose<k>``) stays on its object's side
    objects = np.array([base_name(o) for o in np.asarray(objects).astype(str)], dtype=str)
    idx = torch.arange(len(objects))
    if kind == "object":
        tr, te, held = object_split(objects, test_fraction, seed, test_objects)
        info = {"kind": "object", "test_objects": held, "seed": seed}
    elif kind != "example":
        raise NBVError(f"train.split={kind!r}: expected 'example' or 'object'")
    else:
        info = {"kind": "example", "test_fraction": test_fraction, "seed": seed}
        held = []
    left = sorted(set(objects.tolist()) - set(held))
    val = pick_objects(left, float(val_fraction), int(seed) + 1, val_objects)
    is_val = torch.from_numpy(np.isin(objects, val))
    va = idx[is_val]
    if kind == "example":
        rest = idx[~is_val]
        a, b = example_split(len(rest), test_fraction, seed)
        tr, te = rest[a], rest[b]
    else:
        tr = tr[~is_val[tr]]
    # the benchmark's roles (nbv.geometry.sources): a development object may only choose (the
    # validation objects), a test object never enters at all
    fitted = sorted(set(objects[tr.numpy()].tolist()) | set(objects[te.numpy()].tolist()))
    check_not_test(fitted, "the training and test split's objects (not train.val_objects)",
                   also_dev=True)
    check_not_test(val, "train.val_objects")
    info.update(n_train=int(len(tr)), n_test=int(len(te)), val_objects=val, n_val=int(len(va)))
    return tr, te, va, info


def selection_objects(given: Sequence[str] | None, metric: str | None, dataset_objects,
                      held_out: Sequence[str] = ()) -> list[str]:
    """``train.select_objects`` (``given``): whole objects outside the dataset whose fixed-budget
    episodes join the validation objects' in choosing the checkpoint (``select_metric``,
    ``metric``: ``coverage`` only). Refused by name when one is in the dataset (trained on or
    tested: every pose counts as its object) or is one of the preset's held-out evaluation
    objects (``objects.test``, ``held_out``)."""
    if not given:
        return []
    if isinstance(given, str) or not all(isinstance(o, str) and o for o in given):
        raise NBVError(f"train.select_objects={_listed(given)!r}: expected a list of object names")
    names = list(dict.fromkeys(str(o) for o in given))
    if str(metric or "gain") != "coverage":
        raise NBVError(f"train.select_objects={names}: only train.select_metric=coverage plans "
                       "on whole objects (set it, or leave select_objects null)")
    inside = sorted({base_name(o) for o in np.asarray(dataset_objects).astype(str)} & set(names))
    if inside:
        raise NBVError(f"train.select_objects: {inside} in the dataset; an object that chooses "
                       "the checkpoint must be neither trained on nor tested")
    held = sorted(set(names) & {str(o) for o in (held_out or [])})
    if held:
        raise NBVError(f"train.select_objects: {held} are held out for the evaluation "
                       "(objects.test): never choose on them")
    return names


def _listed(value):
    """A spec's tuple as the config's list read (for messages)."""
    return list(value) if isinstance(value, tuple) else value
