"""PyTorch access to the shards: grids stay uint8 in memory and are converted per batch."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..io import NBVError, read_json
from ..shards import GRID_SCALE, index_shard_paths, read_shard, sidecar_path


TARGETS = ("hard", "soft")
SOFT_CANDIDATES = ("valid", "all", "teacher")
WEIGHTINGS = ("uniform", "stake")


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


def stakes(value: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """(N,) float64: what each example's choice puts at stake, its best candidate's value less
    the mean value of its candidates (``value`` (N, C): the coverage gains or a teacher's values,
    fractions of the object's surface; ``candidates`` (N, C) bool, the ones the target is over;
    a row with none, over all). 0 where every candidate is worth the same (any choice is as
    good), near the best gain where one view gains much and the others little."""
    v = np.asarray(value, np.float64)
    ok = np.asarray(candidates, bool)
    ok = ok | ~ok.any(axis=1, keepdims=True)
    n = ok.sum(axis=1)
    best = np.where(ok, v, -np.inf).max(axis=1)
    return np.maximum(best - np.where(ok, v, 0.0).sum(axis=1) / n, 0.0)   # >= 0 but for rounding


def stake_scales(stake: np.ndarray, iteration: np.ndarray) -> dict[int, float]:
    """The mean stake of the examples at each iteration (the count of views of the episode the
    state follows): what :func:`stake_weights` divides by."""
    it = np.asarray(iteration)
    return {int(k): float(np.mean(stake[it == k])) for k in np.unique(it)}


def stake_weights(stake: np.ndarray, iteration: np.ndarray,
                  scales: dict[int, float]) -> np.ndarray:
    """(N,) float32 loss weights of ``train.example_weight=stake``: an example's stake over the
    mean stake of its iteration (``scales``, :func:`stake_scales`; an iteration they lack: its
    examples' own mean). Each iteration's examples keep their total weight (the states after 1
    view and after 4 weigh as before against each other); within one, a state where the choice
    decides many points of coverage weighs more than one where every view is nearly as good.
    An iteration whose every stake is 0 gets weight 1 (nothing to rank them by)."""
    it = np.asarray(iteration)
    scales = dict(scales)
    for k in np.unique(it):
        scales.setdefault(int(k), float(np.mean(stake[it == k])))
    den = np.array([scales[int(k)] for k in it], np.float64)
    w = np.where(den > 0, stake / np.where(den > 0, den, 1.0), 1.0)
    return w.astype(np.float32)


class NBVDataset(Dataset):
    """Examples (grid, label) from a dataset index or a list of shard files; with
    ``target="soft"``, also each example's distribution over the candidates (:func:`soft_targets`):
    over the oracle's valid ones (``candidates="valid"``: those meeting the overlap and keypoint
    constraints) or over all of them (``"all"``: the gains alone, as the unconstrained oracle
    ``oracle_free`` chooses), or from a lookahead teacher's values of the unvisited candidates
    (``"teacher"``: the shards' ``class_value``, labelled with ``oracle.teacher``).

    ``weighting="stake"`` gives every example a loss weight (``self.weights``, :func:`stake_weights`:
    its stake over the mean of its iteration's, the first shards' means kept for those
    :meth:`add_shards` appends), from the values the target ranks (the teacher's with
    ``candidates="teacher"``, else the gains of the valid candidates, or of all with ``"all"``);
    ``"uniform"``: none (``self.weights`` is None, every example weighs 1).

    ``self.grids`` is a uint8 tensor (N, R, R, R), ``self.labels`` int64 (N,), ``self.objects``
    the object name of each example. ``dataset[i]`` gives (float32 (1, R, R, R) probabilities,
    label); for speed, train with :meth:`batch` on index tensors instead of per-example access.
    """

    def __init__(self, source: str | os.PathLike | Sequence[str | os.PathLike],
                 resolution: int | None = 32, target: str = "hard", temperature: float = 0.25,
                 candidates: str = "valid", weighting: str = "uniform"):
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
        if weighting not in WEIGHTINGS:
            raise NBVError(f"train.example_weight={weighting!r}: expected "
                           f"{' or '.join(WEIGHTINGS)}")
        self.resolution, self.target = resolution, target
        self.temperature, self.candidates, self.weighting = temperature, candidates, weighting
        self.grids = torch.empty((0,), dtype=torch.uint8)
        # a shard of 0 examples (an object the oracle labelled none of) is checked, then left out
        shards = self._read(paths)
        if not shards:
            raise NBVError(f"dataset {source}: the shards hold no examples")
        self.paths = [s.path for s in shards]
        labels, objects, gains, soft, stake, iteration = self._arrays(shards)
        self.labels, self.objects = labels, objects
        # (N, C) float32 coverage gain of every candidate (schema /2): what choosing it would add
        self.gains = gains
        self.soft = soft          # (N, C) float32 training distributions for train.target=soft
        self.weights = None       # (N,) float32 loss weights for train.example_weight=stake
        if weighting == "stake":
            self.stake_scales = stake_scales(stake, iteration)
            self.weights = torch.from_numpy(stake_weights(stake, iteration, self.stake_scales))

    def _read(self, paths: Sequence[Path]) -> list:
        """Read ``paths`` one at a time (checked by :func:`~nbv.shards.read_shard`), copying each
        one's grids into ``self.grids``, grown once to the sidecars' example count, after the
        examples held so far, and dropping them from the shard: the grids are held once, never
        beside a concatenated copy (which a 576-shape training with a DAgger round could not
        afford in 24 GiB). Returns the shards that hold examples, without their grids (their
        labels and fields)."""
        paths = [Path(p) for p in paths]
        sides = [read_json(sidecar_path(p), what="shard sidecar") for p in paths]
        n0 = int(self.grids.shape[0])
        total = n0 + sum(int(d.get("n_examples") or 0) for d in sides)
        if total == n0:
            return [s for s in (read_shard(p, resolution=self.resolution) for p in paths) if s.n]
        r = int(self.resolution or next(d["resolution"] for d in sides if d.get("n_examples")))
        buf = torch.empty((total, r, r, r), dtype=torch.uint8)
        if n0:
            buf[:n0].copy_(self.grids)
        at, shards = n0, []
        for p in paths:
            s = read_shard(p, resolution=self.resolution)
            if not s.n:
                continue
            if tuple(s.grids.shape[1:]) != tuple(buf.shape[1:]) or at + s.n > buf.shape[0]:
                raise NBVError(f"shard {p}: grids {tuple(s.grids.shape)} do not fit the "
                               f"dataset's {tuple(buf.shape[1:])} after {at - n0} examples")
            buf[at:at + s.n].copy_(torch.from_numpy(s.grids))
            at += s.n
            s.grids = None
            shards.append(s)
        self.grids = buf[:at]
        return shards

    def _arrays(self, shards):
        labels = torch.from_numpy(np.concatenate([s.labels for s in shards]).astype(np.int64))
        objects = np.concatenate([[s.meta["object"]] * s.n for s in shards]).astype(str) \
            if shards else np.array([], dtype=str)
        gain = np.concatenate([s.fields["class_gain"] for s in shards])
        soft = stake = iteration = None
        if len(labels) and (self.target == "soft" or self.weighting == "stake"):
            value, ok = self._ranked(shards, gain)
            if self.target == "soft":
                soft = torch.from_numpy(soft_targets(value, ok, self.temperature))
            if self.weighting == "stake":
                stake = stakes(value, ok)
                iteration = np.concatenate([s.fields["iteration"] for s in shards])
        return labels, objects, torch.from_numpy(gain.astype(np.float32)), soft, stake, iteration

    def _ranked(self, shards, gain: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The values the target ranks and the candidates it ranks them over: the teacher's
        values of the unvisited classes (``candidates="teacher"``), else the coverage gains of the
        valid candidates (of all with ``"all"``)."""
        if self.candidates == "teacher":
            missing = [str(s.path) for s in shards if "class_value" not in s.fields]
            if missing:
                raise NBVError(f"train.soft_candidates=teacher: shard {missing[0]} has no teacher "
                               "values (class_value); label the data with oracle.teacher=NAME "
                               "(e.g. lookahead_free_sum)")
            value = np.concatenate([s.fields["class_value"] for s in shards])
            return value, value >= 0
        if self.candidates == "all":
            return gain, np.ones_like(gain, dtype=bool)
        return gain, np.concatenate([s.fields["class_valid"] for s in shards])

    def add_shards(self, paths: Sequence[str | os.PathLike]) -> torch.Tensor:
        """Append the examples of more shards (read, checked and targeted as the first ones);
        returns their indices."""
        n0 = len(self)
        shards = self._read(paths)
        if not shards:
            return torch.arange(n0, n0)
        labels, objects, gains, soft, stake, iteration = self._arrays(shards)
        self.paths = self.paths + [s.path for s in shards]
        self.labels = torch.cat([self.labels, labels])
        self.objects = np.concatenate([self.objects, objects])
        self.gains = torch.cat([self.gains, gains])
        if self.soft is not None:
            self.soft = torch.cat([self.soft, soft])
        if self.weights is not None:
            self.weights = torch.cat([self.weights, torch.from_numpy(
                stake_weights(stake, iteration, self.stake_scales))])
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

    def example_weights(self, idx: torch.Tensor, device) -> torch.Tensor | None:
        """The loss weights of the examples ``idx`` (``weighting="stake"``), or None (uniform)."""
        if self.weights is None:
            return None
        return self.weights.index_select(0, idx).to(device, non_blocking=True)
