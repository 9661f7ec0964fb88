"""PyTorch access to the shards: grids stay uint8 in memory and are converted per batch."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..io import NBVError
from ..shards import GRID_SCALE, index_shard_paths, read_shard


TARGETS = ("hard", "soft")
SOFT_CANDIDATES = ("valid", "all", "teacher")


def soft_targets(gain: np.ndarray, valid: np.ndarray, temperature: float) -> np.ndarray:
    """Training distributions (N, C) over the valid candidates from their coverage gains:
    q_c = exp(g_c / (T g*)) / sum_{valid j} exp(g_j / (T g*)) for valid c, 0 otherwise, with g* the
    example's largest valid gain and T the temperature (relative to g*: a candidate gaining
    (1 - T) g* weighs 1/e of the best). The label (the best valid candidate) has the largest q."""
    g = np.asarray(gain, np.float64)
    ok = np.asarray(valid, bool)
    if not ok.any(axis=1).all():
        raise NBVError("soft targets: an example has no valid candidate")
    if not temperature > 0:
        raise NBVError(f"train.soft_temperature={temperature}: must be > 0")
    gmax = np.where(ok, g, -np.inf).max(axis=1, keepdims=True)
    z = np.where(ok, (g - gmax) / (temperature * np.maximum(gmax, 1e-12)), -np.inf)
    q = np.exp(z)
    return (q / q.sum(axis=1, keepdims=True)).astype(np.float32)


class NBVDataset(Dataset):
    """Examples (grid, label) from a dataset index or a list of shard files; with
    ``target="soft"``, also each example's distribution over the candidates (:func:`soft_targets`):
    over the oracle's valid ones (``candidates="valid"``: those meeting the overlap and keypoint
    constraints) or over all of them (``"all"``: the gains alone, as the unconstrained oracle
    ``oracle_free`` chooses), or from a lookahead teacher's values of the unvisited candidates
    (``"teacher"``: the shards' ``class_value``, labelled with ``oracle.teacher``).

    ``self.grids`` is a uint8 tensor (N, R, R, R), ``self.labels`` int64 (N,), ``self.objects``
    the object name of each example. ``dataset[i]`` gives (float32 (1, R, R, R) probabilities,
    label); for speed, train with :meth:`batch` on index tensors instead of per-example access.
    """

    def __init__(self, source: str | os.PathLike | Sequence[str | os.PathLike],
                 resolution: int | None = 32, target: str = "hard", temperature: float = 0.25,
                 candidates: str = "valid"):
        if isinstance(source, (str, os.PathLike)) and str(source).endswith(".json") \
                and Path(source).name == "index.json":
            paths = index_shard_paths(source)
        elif isinstance(source, (str, os.PathLike)):
            paths = [Path(source)]
        else:
            paths = [Path(p) for p in source]
        if not paths:
            raise NBVError(f"dataset {source}: no shards")
        if target not in TARGETS:
            raise NBVError(f"train.target={target!r}: expected {' or '.join(TARGETS)}")
        if candidates not in SOFT_CANDIDATES:
            raise NBVError(f"train.soft_candidates={candidates!r}: expected "
                           f"{' or '.join(SOFT_CANDIDATES)}")
        self.resolution, self.target = resolution, target
        self.temperature, self.candidates = temperature, candidates
        # a shard of 0 examples (an object the oracle labelled none of) is checked, then left out
        shards = [s for s in (read_shard(p, resolution=resolution) for p in paths) if s.n]
        if not shards:
            raise NBVError(f"dataset {source}: the shards hold no examples")
        self.shards = shards
        grids, labels, objects, gains, soft = self._arrays(shards)
        self.grids, self.labels, self.objects = grids, labels, objects
        # (N, C) float32 coverage gain of every candidate (schema /2): what choosing it would add
        self.gains = gains
        self.soft = soft          # (N, C) float32 training distributions for train.target=soft

    def _arrays(self, shards):
        grids = torch.from_numpy(np.concatenate([s.grids for s in shards]))
        labels = torch.from_numpy(np.concatenate([s.labels for s in shards]).astype(np.int64))
        objects = np.concatenate([[s.meta["object"]] * s.n for s in shards]).astype(str) \
            if shards else np.array([], dtype=str)
        gain = np.concatenate([s.fields["class_gain"] for s in shards])
        soft = None
        if self.target == "soft" and len(labels) and self.candidates == "teacher":
            missing = [str(s.path) for s in shards if "class_value" not in s.fields]
            if missing:
                raise NBVError(f"train.soft_candidates=teacher: shard {missing[0]} has no teacher "
                               "values (class_value); label the data with oracle.teacher=NAME "
                               "(e.g. lookahead_free_sum)")
            value = np.concatenate([s.fields["class_value"] for s in shards])
            soft = torch.from_numpy(soft_targets(value, value >= 0, self.temperature))
        elif self.target == "soft" and len(labels):
            valid = np.concatenate([s.fields["class_valid"] for s in shards])
            if self.candidates == "all":
                valid = np.ones_like(valid, dtype=bool)
            soft = torch.from_numpy(soft_targets(gain, valid, self.temperature))
        return grids, labels, objects, torch.from_numpy(gain.astype(np.float32)), soft

    def add_shards(self, paths: Sequence[str | os.PathLike]) -> torch.Tensor:
        """Append the examples of more shards (read, checked and targeted as the first ones);
        returns their indices."""
        shards = [s for s in (read_shard(p, resolution=self.resolution) for p in paths) if s.n]
        n0 = len(self)
        if not shards or sum(s.n for s in shards) == 0:
            return torch.arange(n0, n0)
        grids, labels, objects, gains, soft = self._arrays(shards)
        self.shards = self.shards + shards
        self.grids = torch.cat([self.grids, grids])
        self.labels = torch.cat([self.labels, labels])
        self.objects = np.concatenate([self.objects, objects])
        self.gains = torch.cat([self.gains, gains])
        if self.soft is not None:
            self.soft = torch.cat([self.soft, soft])
        return torch.arange(n0, len(self))

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def __getitem__(self, i: int):
        return self.grids[i].unsqueeze(0).float() / GRID_SCALE, self.labels[i]

    def batch(self, idx: torch.Tensor, device: torch.device | str = "cpu",
              memory_format=torch.contiguous_format):
        """A whole batch at once: (float32 (B, 1, R, R, R) on ``device``, int64 labels)."""
        g = self.grids.index_select(0, idx).to(device, non_blocking=True)
        x = g.unsqueeze(1).to(torch.float32).div_(GRID_SCALE)
        if memory_format is not torch.contiguous_format:
            x = x.contiguous(memory_format=memory_format)
        return x, self.labels.index_select(0, idx).to(device, non_blocking=True)

    def targets(self, idx: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """What the loss compares against: the labels (hard) or their soft distributions."""
        if self.soft is None:
            return labels
        return self.soft.index_select(0, idx).to(labels.device, non_blocking=True)
