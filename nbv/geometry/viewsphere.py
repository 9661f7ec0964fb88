"""View spheres: sensor poses on the upper hemisphere, all looking at the object centre (origin).

A pose is a position ``(3,)`` in metres (world) and a rotation ``(3, 3)`` whose columns are the
camera's x (right), y (down) and z (optical axis) in world coordinates (camera -> world).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..io import NBVError
from ..specs import known

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))  # radians, ~137.5 deg


def hemisphere_spiral(n: int, radius: float) -> np.ndarray:
    """``n`` near-uniform positions on the upper hemisphere (z > 0): an equal-area golden spiral.

    Heights z_i = radius * (1 - (i + 0.5) / n) split the hemisphere into bands of equal area
    (area is linear in z on a sphere); azimuths advance by the golden angle.
    """
    if n < 1:
        raise NBVError(f"view count {n}: must be >= 1")
    i = np.arange(n)
    z = 1.0 - (i + 0.5) / n
    r = np.sqrt(1.0 - z ** 2)
    phi = i * GOLDEN_ANGLE
    return radius * np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def authors_classes(radius: float = 0.4) -> np.ndarray:
    """The 14 class positions of the authors' released code: azimuth step 222.5 deg,
    z = 0.38 - 0.04 i (for radius 0.4; scaled with the radius)."""
    i = np.arange(14)
    z = (0.38 - 0.04 * i) * radius / 0.4
    r = np.sqrt(radius ** 2 - z ** 2)
    phi = np.deg2rad(222.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def look_at(position: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """Camera -> world rotation for a camera at ``position`` looking at ``target`` (origin).

    The camera's y (down in the image) is aligned with world -z as far as possible; a camera
    straight above the target uses world -y as its image-up fallback.
    """
    target = np.zeros(3) if target is None else np.asarray(target, float)
    zc = target - np.asarray(position, float)
    zc = zc / np.linalg.norm(zc)
    up = np.array([0.0, 0.0, 1.0])
    if abs(zc @ up) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    xc = np.cross(zc, up)
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    return np.stack([xc, yc, zc], axis=1)


def poses(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions (N, 3), rotations (N, 3, 3)) for views looking at the origin."""
    positions = np.asarray(positions, dtype=np.float64)
    return positions, np.stack([look_at(p) for p in positions])


def class_positions(kind: str, n: int, radius: float) -> np.ndarray:
    """The NBV classes: ``even`` (equal-area spiral on the upper hemisphere) or ``authors``."""
    if kind == "even":
        return hemisphere_spiral(n, radius)
    if kind == "authors":
        if n != 14:
            raise NBVError(f"viewsphere.n_classes={n}: the authors' view set has exactly 14 views")
        return authors_classes(radius)
    raise NBVError(f"viewsphere.classes={kind!r}: expected 'even' or 'authors'")


def random_hemisphere(n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` positions drawn uniformly on the upper hemisphere (z uniform in [0, 1) x radius)."""
    z = rng.random(n)
    phi = rng.random(n) * 2 * np.pi
    r = np.sqrt(1 - z ** 2)
    return radius * np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


@dataclass(frozen=True)
class ViewSphereSpec:
    """The view sphere (``viewsphere.*`` of the config): ``n_classes`` class views laid out by
    ``classes`` (:func:`class_positions`), ``n_initial`` initial views on the spiral, every view
    ``radius`` metres from the object centre and at least ``min_clearance`` metres from its
    surface. Values as the config gives them (the users convert)."""

    radius: float = 0.4
    classes: str = "even"
    n_classes: int = 14
    n_initial: int = 263
    min_clearance: float = 0.02

    @classmethod
    def from_config(cls, viewsphere: Mapping) -> "ViewSphereSpec":
        """From the plain data of ``viewsphere`` (keys it has no field for are ignored)."""
        return cls(**known(cls, viewsphere))


def view_set(vs: ViewSphereSpec) -> tuple[np.ndarray, np.ndarray]:
    """(class positions, initial positions) of the view sphere ``vs``, metres."""
    if float(vs.radius) <= 0:
        raise NBVError(f"viewsphere.radius={vs.radius}: must be > 0")
    return (class_positions(vs.classes, int(vs.n_classes), float(vs.radius)),
            hemisphere_spiral(int(vs.n_initial), float(vs.radius)))


def initial_poses(clearance, n: int, radius: float, min_clear: float,
                  rng: np.random.Generator) -> np.ndarray:
    """``n`` random positions on the upper hemisphere whose ``clearance(positions)`` (metres to
    the surface) is at least ``min_clear``."""
    out = []
    for _ in range(100):
        cand = random_hemisphere(max(n, 8), radius, rng)
        out += list(cand[clearance(cand) >= min_clear])
        if len(out) >= n:
            return np.asarray(out[:n])
    raise NBVError(f"no collision-free initial pose at radius {radius} m (raise viewsphere.radius)")
