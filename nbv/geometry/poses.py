"""Pose diversity: one object placed in several seeded orientations, each its own instance.

Instance ``<object>.pose<k>`` (k = 1 .. N-1; k = 0 is the object as its file has it, under its own
name) is the mesh rotated about its bounding-box centre by a yaw drawn uniformly in [0, 2 pi)
about the world z axis (up), after, with ``faces``, first turning one of its six axis-aligned
faces down (so it rests on another side). The rotation depends only on (seed, object, k).
Splits group instances by :func:`base_name`, so every pose of an object stays on one side.
"""

from __future__ import annotations

import re
import zlib

import numpy as np

from ..io import NBVError
from .mesh import CleanMesh

POSE_RE = re.compile(r"^(?P<base>.+)\.pose(?P<k>[1-9][0-9]*)$")

# the six ways to turn a face down: rotations taking +z, -z, +x, -x, +y, -y to -z (resting face)
_FACES = [np.eye(3),
          np.diag([1.0, -1.0, -1.0]),
          np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
          np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
          np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
          np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])]


def split_pose(name: str) -> tuple[str, int]:
    """``"025_mug.pose3"`` -> ("025_mug", 3); a plain name -> (name, 0)."""
    m = POSE_RE.match(str(name))
    return (m["base"], int(m["k"])) if m else (str(name), 0)


def base_name(name: str) -> str:
    return split_pose(name)[0]


def instances(objects: list[str], n_poses: int) -> list[str]:
    """Every object followed by its ``n_poses - 1`` posed instances."""
    if int(n_poses) < 1:
        raise NBVError(f"objects.poses={n_poses}: must be >= 1")
    return [f"{o}.pose{k}" if k else o for o in objects for k in range(int(n_poses))]


def shape_poses(objects) -> int:
    """``objects.shapes_poses`` of an objects config (1 where the set has no such option)."""
    return int(objects.get("shapes_poses", 1) or 1)


def pose_instances(objects: list[str], cfg_objects) -> list[str]:
    """The instances of training objects ``objects`` under an objects config: each in
    ``objects.poses`` instances, a procedural shape (:mod:`nbv.geometry.shapes`) in
    ``objects.shapes_poses`` when that is above 1 (its posed instances rest on another face:
    :func:`turns_face`)."""
    from .shapes import is_shape

    n, ns = int(cfg_objects.get("poses", 1)), shape_poses(cfg_objects)
    return [i for o in objects for i in instances([o], ns if ns > 1 and is_shape(o) else n)]


def turns_face(name: str, cfg_objects) -> bool:
    """Whether posed instance ``name`` turns a face down: ``objects.pose_faces``, or a procedural
    shape's instance under ``objects.shapes_poses`` above 1."""
    from .shapes import is_shape

    return bool(cfg_objects.get("pose_faces", False)) or (
        shape_poses(cfg_objects) > 1 and is_shape(base_name(name)))


def pose_rotation(name: str, seed: int, faces: bool = False) -> np.ndarray:
    """World rotation (3, 3) of instance ``name`` (identity for k = 0)."""
    base, k = split_pose(name)
    if k == 0:
        return np.eye(3)
    rng = np.random.default_rng([int(seed), zlib.crc32(base.encode()), k, 7919])
    down = _FACES[int(rng.integers(6))] if faces else np.eye(3)
    a = float(rng.uniform(0.0, 2 * np.pi))
    yaw = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return yaw @ down


def posed(mesh: CleanMesh, rotation: np.ndarray) -> tuple[CleanMesh, np.ndarray]:
    """The mesh rotated about its bounding-box centre, re-centred; and that last shift (metres).
    Canonical frame of the instance = rotation @ (file frame + mesh.offset) + shift."""
    v = mesh.vertices @ np.asarray(rotation, np.float64).T
    shift = -(v.max(0) + v.min(0)) / 2
    return CleanMesh(v + shift, mesh.triangles, mesh.watertight, mesh.removed_components,
                     mesh.removed_faces, mesh.offset), shift
