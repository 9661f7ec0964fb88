"""Oracle-labelled dataset shards: one ``.npz`` per object plus a JSON sidecar with its checksum.

Schema ``nbv-shard/2`` (NumPy/pandas alone read it; no pickle anywhere):

``<object>.npz`` arrays, N examples:

* ``grids``  uint8 (N, R, R, R), occupancy probability = value / 254 (0.5 is exactly 127;
  quantisation error at most 1/508 ~ 0.002). Axis order (x, y, z) of the world frame.
* ``labels`` int64 (N,), the next-best-view class 0..13.
* ``initial_view`` int32 (N,), index of the initial view the reconstruction started from.
* ``iteration`` int32 (N,), 0-based iteration of Algorithm 1 that saved the example.
* ``coverage_before``, ``coverage_after``, ``gain``, ``overlap`` float32 (N,): coverage of P_acu
  before and after adding z(v*), their difference, and overlap(z(v*), P_acu), all fractions of the
  reference cloud named by ``reference`` in the sidecar.
* ``n_keypoints`` int32 (N,), ISS keypoints of z(v*) inside the overlap.
* ``visited`` int16 (N, max_iter), view ids visited before the decision, padded with -1; a view id
  is the class index 0..13, or 14 + k for initial view k.
* ``rollout`` int16 (N,): 0 for Algorithm 1's own path, k >= 1 for exploration rollout k
  (``oracle.explore``); shards without it read as all 0.
* What the oracle knew of every candidate at that state, (N, C) each: ``class_gain`` float32 (the
  coverage each class view would add, a fraction of the reference), ``class_overlap`` float32
  (overlap(z', P_acu)), ``class_keypoints`` int32 (ISS keypoints in the overlap), ``class_valid``
  bool (the candidate passed the overlap and keypoint constraints and gains something); the label
  is the valid class of largest gain (ties: lowest index). With ``oracle.teacher`` (a lookahead
  teacher, :mod:`nbv.planning.lookahead`), also ``class_value`` float32: the teacher's value of
  each class as the first step (a fraction of the reference; summed over the steps for ``_sum``),
  -1 for a visited class.

Schema ``nbv-shard/1`` (no per-class arrays) is refused with the command that rebuilds it.

``<object>.json`` sidecar: ``schema``, ``object``, ``n_examples``, ``resolution``, ``grid_scale``
(254), ``grid_origin`` (world metres of the grid's min corner), ``voxel_size`` (metres),
``num_classes``, ``reference``, ``sha256`` of the ``.npz`` bytes, and free-form ``stats``; a
shard of 0 examples (its object's oracle labelled none) has ``reason``, why: it is valid, and the
dataset index, the summary and the training leave it out (:func:`write_index`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import NUM_CLASSES
from .io import NBVError, load_npz, read_json, save_npz, sha256_file, write_json

SCHEMA = "nbv-shard/2"
OLD_SCHEMAS = ("nbv-shard/1",)
GRID_SCALE = 254
PER_EXAMPLE = {
    "labels": np.int64,
    "initial_view": np.int32,
    "iteration": np.int32,
    "coverage_before": np.float32,
    "coverage_after": np.float32,
    "gain": np.float32,
    "overlap": np.float32,
    "n_keypoints": np.int32,
}
OPTIONAL = {"rollout": np.int16}
"""Per-example arrays written always, read as zeros from shards written before they existed."""
PER_CLASS = {
    "class_gain": np.float32,
    "class_overlap": np.float32,
    "class_keypoints": np.int32,
    "class_valid": np.bool_,
}
"""Per-example, per-candidate arrays (N, C) of schema /2."""
PER_CLASS_OPTIONAL = {"class_value": np.float32}
"""Per-candidate arrays written only where the oracle computes them (``class_value``: a lookahead
teacher's value of each first step, ``oracle.teacher``); absent from other shards."""


def quantise(prob: np.ndarray) -> np.ndarray:
    """Occupancy probabilities in [0, 1] -> uint8 codes (p * 254, rounded)."""
    return np.rint(np.clip(prob, 0.0, 1.0) * GRID_SCALE).astype(np.uint8)


def dequantise(q: np.ndarray) -> np.ndarray:
    """uint8 codes -> float32 probabilities."""
    return q.astype(np.float32) / GRID_SCALE


def sidecar_path(shard: str | os.PathLike) -> Path:
    return Path(shard).with_suffix(".json")


def write_shard(path: str | os.PathLike, grids: np.ndarray, fields: dict[str, np.ndarray],
                visited: np.ndarray, meta: dict[str, Any]) -> dict[str, Any]:
    """Write a shard and its sidecar atomically; return the sidecar dict.

    ``grids`` uint8 (N, R, R, R); ``fields`` the per-example arrays of :data:`PER_EXAMPLE` and
    :data:`PER_CLASS` ((N, C) each); ``visited`` int (N, max_iter); ``meta`` goes into the
    sidecar (``object`` required).
    """
    grids = np.ascontiguousarray(grids, dtype=np.uint8)
    n = grids.shape[0]
    if grids.ndim != 4 or len(set(grids.shape[1:])) != 1:
        raise NBVError(f"shard {path}: grids must be (N, R, R, R), got {grids.shape}")
    v = np.asarray(visited, dtype=np.int16)
    arrays = {"grids": grids, "visited": v.reshape(n, -1) if n else v.reshape(0, v.shape[-1] if
                                                                            v.ndim == 2 else 0)}
    for k, dt in PER_EXAMPLE.items():
        a = np.asarray(fields[k], dtype=dt)
        if a.shape != (n,):
            raise NBVError(f"shard {path}: field {k!r} has shape {a.shape}, expected ({n},)")
        arrays[k] = a
    for k, dt in OPTIONAL.items():
        a = np.asarray(fields.get(k, np.zeros(n)), dtype=dt)
        if a.shape != (n,):
            raise NBVError(f"shard {path}: field {k!r} has shape {a.shape}, expected ({n},)")
        arrays[k] = a
    per_class = {**PER_CLASS, **{k: dt for k, dt in PER_CLASS_OPTIONAL.items() if k in fields}}
    for k, dt in per_class.items():
        a = np.asarray(fields[k], dtype=dt).reshape(n, -1) if n else \
            np.zeros((0, NUM_CLASSES), dtype=dt)
        if a.shape != (n, NUM_CLASSES):
            raise NBVError(f"shard {path}: field {k!r} has shape {a.shape}, expected ({n}, "
                           f"{NUM_CLASSES})")
        arrays[k] = a
    if n and (arrays["labels"].min() < 0 or arrays["labels"].max() >= NUM_CLASSES):
        raise NBVError(f"shard {path}: labels outside 0..{NUM_CLASSES - 1}")
    digest = save_npz(path, compress=True, **arrays)
    side = {"schema": SCHEMA, "n_examples": int(n), "resolution": int(grids.shape[1]) if grids.ndim == 4 else 0,
            "grid_scale": GRID_SCALE, "num_classes": NUM_CLASSES, "sha256": digest, **meta}
    write_json(sidecar_path(path), side)
    return side


@dataclass
class Shard:
    """A loaded, verified shard."""

    path: Path
    meta: dict[str, Any]
    grids: np.ndarray
    labels: np.ndarray
    fields: dict[str, np.ndarray]
    visited: np.ndarray

    @property
    def n(self) -> int:
        return int(self.labels.shape[0])


def read_shard(path: str | os.PathLike, resolution: int | None = None,
               verify: bool = True) -> Shard:
    """Load a shard, checking its sidecar, checksum, shapes and label range.

    Raises :class:`NBVError` naming the file and the problem for a missing, truncated, corrupt or
    inconsistent shard, grids of the wrong resolution, or labels outside the class count.
    """
    path = Path(path)
    side = read_json(sidecar_path(path), what="shard sidecar")
    if side.get("schema") in OLD_SCHEMAS:
        raise NBVError(f"shard {path}: schema {side['schema']} lacks the per-class candidate data "
                       f"of {SCHEMA}; rebuild it: delete it and its .json and rerun the workflow "
                       "(snakemake regenerates it), or `python -m nbv.stages.label` for that object")
    if side.get("schema") != SCHEMA:
        raise NBVError(f"shard {path}: schema {side.get('schema')!r}, expected {SCHEMA!r}")
    if not path.is_file():
        raise NBVError(f"shard {path}: file not found")
    if verify:
        digest = sha256_file(path)
        if digest != side.get("sha256"):
            raise NBVError(f"shard {path}: checksum mismatch (file {digest[:12]}…, sidecar "
                           f"{str(side.get('sha256'))[:12]}…): truncated or modified; regenerate it")
    z = load_npz(path, what="shard")
    for k in ["grids", "visited", *PER_EXAMPLE, *PER_CLASS]:
        if k not in z:
            raise NBVError(f"shard {path}: array {k!r} missing")
    grids, labels = z["grids"], z["labels"]
    n = labels.shape[0]
    if grids.dtype != np.uint8 or grids.ndim != 4 or grids.shape[0] != n:
        raise NBVError(f"shard {path}: grids are {grids.dtype}{grids.shape}, expected uint8 ({n}, R, R, R)")
    if resolution is not None and grids.shape[1:] != (resolution,) * 3:
        raise NBVError(f"shard {path}: grids are {grids.shape[1:]}, expected {(resolution,) * 3}")
    if n and (labels.min() < 0 or labels.max() >= side.get("num_classes", NUM_CLASSES)):
        raise NBVError(f"shard {path}: labels span {labels.min()}..{labels.max()}, outside "
                       f"0..{side.get('num_classes', NUM_CLASSES) - 1}")
    if n != side.get("n_examples"):
        raise NBVError(f"shard {path}: holds {n} examples, sidecar says {side.get('n_examples')}")
    for k in PER_CLASS:
        if z[k].shape != (n, side.get("num_classes", NUM_CLASSES)):
            raise NBVError(f"shard {path}: {k} is {z[k].shape}, expected ({n}, C)")
    fields = {k: z[k] for k in [*PER_EXAMPLE, *PER_CLASS] if k != "labels"}
    for k, dt in OPTIONAL.items():
        fields[k] = z[k] if k in z else np.zeros(n, dtype=dt)
        if fields[k].shape != (n,):
            raise NBVError(f"shard {path}: {k} is {fields[k].shape}, expected ({n},)")
    for k in PER_CLASS_OPTIONAL:
        if k in z:
            if z[k].shape != (n, side.get("num_classes", NUM_CLASSES)):
                raise NBVError(f"shard {path}: {k} is {z[k].shape}, expected ({n}, C)")
            fields[k] = z[k]
    return Shard(path, side, grids, labels, fields, z["visited"])


def read_index(path: str | os.PathLike) -> dict[str, Any]:
    """Read a dataset index (``dataset/index.json``): ``{"shards": [{"object", "path", "sha256",
    "n_examples"}...], ...}``; shard paths are relative to the index's folder."""
    idx = read_json(path, what="dataset index")
    if "shards" not in idx:
        raise NBVError(f"dataset index {path}: no 'shards' list")
    return idx


def index_shard_paths(path: str | os.PathLike) -> list[Path]:
    base = Path(path).parent
    return [(base / s["path"]).resolve() for s in read_index(path)["shards"]]


def refused_meshes(screen: str | os.PathLike | None) -> dict[str, str] | None:
    """Mesh name -> why, of the meshes a user's folder's screening (``screen.json``) refused;
    None without a screening (a preset's objects)."""
    if not screen:
        return None
    return dict(read_json(screen, what="mesh screening").get("refused") or {})


def no_example_objects(sides: list[dict[str, Any]]) -> dict[str, str]:
    """Object -> why, of the sidecars of shards with 0 examples (the label stage writes one, with
    its ``reason``, for an object whose oracle labelled no example)."""
    return {str(s["object"]): str(s.get("reason") or "the oracle labelled no example")
            for s in sides if not s.get("n_examples")}


def no_dataset_error(empty: dict[str, str]) -> NBVError:
    """The error of a dataset all of whose objects gave 0 examples, naming each with its reason."""
    return NBVError(f"no dataset: none of the {len(empty)} objects yields an example; "
                    + "; ".join(f"{n}: {why}" for n, why in sorted(empty.items())))


def write_index(path: str | os.PathLike, shards: list[Path], extra: dict[str, Any] | None = None) -> dict:
    """Write a dataset index over shard files (paths stored relative to the index's folder).

    Shards of 0 examples are not listed: their objects go under ``refused_meshes`` with the
    reason in their sidecar (beside the meshes a user's folder's screening refused); all of
    them empty is an error naming each."""
    base = Path(path).parent.resolve()
    rows, sides = [], []
    for s in shards:
        side = read_json(sidecar_path(s), what="shard sidecar")
        sides.append(side)
        if not side["n_examples"]:
            continue
        rows.append({"object": side["object"], "path": os.path.relpath(Path(s).resolve(), base),
                     "sha256": side["sha256"], "n_examples": side["n_examples"]})
    empty = no_example_objects(sides)
    if sides and not rows:
        raise no_dataset_error(empty)
    extra = dict(extra or {})
    if empty:
        extra["refused_meshes"] = {**(extra.get("refused_meshes") or {}), **empty}
    idx = {"schema": "nbv-index/1", "shards": rows,
           "n_examples": int(sum(r["n_examples"] for r in rows)), **extra}
    write_json(path, idx)
    return idx
