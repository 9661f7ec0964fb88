"""Meshes from a source other than YCB, for the out-of-distribution benchmark, and the three roles
their objects play (docs/evaluation.md, "Out-of-distribution benchmark").

The source is the data that the PyPI wheel ``pybullet==3.2.7`` installs as the package
``pybullet_data`` (a folder of files with a one-function ``__init__``; nbv never imports
``pybullet`` itself), so nothing is downloaded at run time:

- *everyday meshes* (:data:`EVERYDAY`): the single objects of pybullet_data that the project's
  mesh loader (:func:`nbv.geometry.mesh.load_mesh`) reads whole: a duck, a teddy bear, the Stanford
  bunny, a Duplo brick, a torus, the shape-sorter toys, a domino, a stone, a traffic cone.
  Left out: files Open3D's reader gets only part of (their quads are skipped: ``soccerball.obj``,
  ``objects/mug.obj``, ``sphere_smooth.obj``), objects made of boxes of under 20 faces each, of
  which the loader keeps one (``tray/``), unit cubes that the URDF shapes by a non-uniform scale
  (``cube.obj``, ``jenga/``, ``table/``, ``table_square/``), convex decompositions of a mesh
  already listed (``duck_vhacd.obj``, ``lego/lego_vhacd.obj``), robot parts, planes, terrain and
  scenes.
- *random objects* (``random_urdfs/000`` .. ``999``): 1,000 procedurally generated blobs, each a
  union of a few convex pieces. 999 load; ``168`` has a NaN vertex (:data:`REFUSED`).

Every mesh is normalised to a YCB-like largest extent (``objects.scale=auto``,
``objects.auto_extent``: 0.166 m, the median of the paper's training objects), so the cameras at
0.4 m see it as they see a YCB object.

Roles (:func:`roles`), fixed by :data:`SEED` through a hash of each name (the same on every
machine and NumPy version):

- ``test``: every everyday mesh and :data:`N_TEST_RANDOM` random objects drawn from the 100 whose
  number ends in 0 (those pybullet's own ``KukaDiverseObjectEnv`` holds out as its test objects).
  Looked at once per configuration; no choice of checkpoint, hyperparameter or configuration may
  use them.
- ``dev``: :data:`N_DEV` random objects drawn from the other 900: for choosing checkpoints,
  hyperparameters and configurations.
- ``train``: every other usable random object (the training data of a later item).
"""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

from ..io import NBVError

SOURCE = "pybullet"                  # objects.source of these meshes (nbv.geometry.mesh)
PACKAGE = "pybullet==3.2.7"          # the pinned wheel that ships pybullet_data
SEED = 32                            # the roles' seed (issue 32)
N_TEST_RANDOM = 20                   # random objects among the test objects
N_DEV = 20                           # development objects
AUTO_EXTENT = 0.166                  # metres: largest extent after objects.scale=auto

# object name -> file under pybullet_data (Blender exports, by Erwin Coumans and others unless
# said; see docs/evaluation.md for what the wheel says of their licence)
EVERYDAY = {
    "pb_duck": "duck.obj",                      # the COLLADA sample duck, 4,212 faces, open
    "pb_teddy": "teddy2_VHACD_CHs.obj",         # a teddy bear as 15 convex pieces
    "pb_bunny": "bunny.obj",                    # the Stanford bunny, 902 faces, watertight
    "pb_lego": "lego/lego.obj",                 # a Duplo brick 2x2
    "pb_torus": "torus/torus_textured.obj",
    "pb_concave_box": "toys/concave_box.obj",   # a flat box with a hollow
    "pb_toy_cube": "toys/cube.obj",             # the shape sorter's cube
    "pb_toy_cylinder": "toys/cylinder.obj",
    "pb_toy_prism": "toys/prism.obj",
    "pb_shape_sorter": "toys/shape_sorter.obj", # a box with shaped holes
    "pb_domino": "domino/domino.obj",
    "pb_stone": "stone.obj",                    # a flat slab
    "pb_cone": "racecar/meshes/cone.obj",       # a traffic cone
}
RANDOM_PREFIX = "rnd_"               # rnd_000 .. rnd_999: random_urdfs/NNN/NNN.obj
N_RANDOM = 1000
REFUSED = {"rnd_168": "a NaN vertex (the mesh loader refuses it)"}


def random_name(i: int) -> str:
    return f"{RANDOM_PREFIX}{int(i):03d}"


def is_source_object(name: str) -> bool:
    """Whether ``name`` (a pose instance by its base name) names an object of this source: an
    everyday mesh or ``rnd_000`` .. ``rnd_999``."""
    from .poses import base_name

    from .shapes import is_shape

    n = base_name(str(name))
    return n in EVERYDAY or _is_random(n) or is_shape(n)


def _is_random(name: str) -> bool:
    """Whether ``name`` is ``rnd_000`` .. ``rnd_999``."""
    return (name.startswith(RANDOM_PREFIX) and name[len(RANDOM_PREFIX):].isdigit()
            and len(name) == len(RANDOM_PREFIX) + 3)


def training_random(n: int, seed: int = SEED) -> list[str]:
    """``n`` random objects of the ``train`` role (``objects.random_train``), drawn by ``seed``
    like the roles and sorted by name; a larger ``n`` keeps the objects of a smaller one."""
    return nested_draw(roles()["train"], n, seed, "objects.random_train",
                       "the random objects of the train role, nbv.geometry.sources")


def drawn_training(random_train, shapes_train) -> list[str]:
    """The training objects that ``objects.random_train`` and ``objects.shapes_train`` draw: the
    random objects of :func:`training_random`, then the shapes of
    :func:`nbv.geometry.shapes.training_shapes` (null counts as 0)."""
    from .shapes import training_shapes

    return training_random(int(random_train or 0)) + training_shapes(int(shapes_train or 0))


def nested_draw(pool: list[str], n: int, seed: int, option: str, what: str) -> list[str]:
    """``n`` of ``pool``: those of the smallest SHA-256 of ``"<seed>:train:<name>"``, sorted by
    name (a larger ``n`` keeps a smaller one's); ``option`` and ``what`` name them in the error."""
    n = int(n)
    if not 0 <= n <= len(pool):
        raise NBVError(f"{option}={n}: expected 0 .. {len(pool)} ({what})")
    key = lambda x: hashlib.sha256(f"{seed}:train:{x}".encode()).hexdigest()   # noqa: E731
    return sorted(sorted(pool, key=key)[:n])


def random_objects() -> list[str]:
    """The random objects the mesh loader accepts (999 of 1,000), by number."""
    return [n for n in (random_name(i) for i in range(N_RANDOM)) if n not in REFUSED]


def _draw(names: list[str], k: int, seed: int, role: str) -> list[str]:
    """``k`` of ``names`` chosen by ``seed``: those of the smallest SHA-256 of
    ``"<seed>:<role>:<name>"`` (stable across machines and library versions), sorted by name."""
    key = lambda n: hashlib.sha256(f"{seed}:{role}:{n}".encode()).hexdigest()   # noqa: E731
    return sorted(sorted(names, key=key)[:k])


def roles(seed: int = SEED, n_test_random: int = N_TEST_RANDOM,
          n_dev: int = N_DEV) -> dict[str, list[str]]:
    """``{"test": [...], "dev": [...], "train": [...]}``: the benchmark's three disjoint roles
    (the module's docstring says how each is drawn)."""
    rand = random_objects()
    held_out = [n for n in rand if n.endswith("0")]          # pybullet's own test objects
    test_rand = _draw(held_out, n_test_random, seed, "test")
    dev = _draw([n for n in rand if not n.endswith("0")], n_dev, seed, "dev")
    taken = set(test_rand) | set(dev)
    return {"test": list(EVERYDAY) + test_rand, "dev": dev,
            "train": [n for n in rand if n not in taken]}


def role_of(name: str) -> str | None:
    """``test`` | ``dev`` | ``train`` for an object of this source or a procedural shape
    (:mod:`.shapes`: ``dev`` | ``train``; pose instances by their base name), else None."""
    from . import shapes
    from .poses import base_name

    base = base_name(str(name))
    if shapes.is_shape(base):
        return next(r for r, names in shapes.roles().items() if base in names)
    for role, names in roles().items():
        if base in names:
            return role
    return None


def check_not_test(names, what: str, also_dev: bool = False) -> None:
    """Refuse any benchmark test object (and, with ``also_dev``, development object) among
    ``names`` (objects of a training or of a selection: ``what`` names them in the message)."""
    bad = sorted({str(n) for n in names
                  if role_of(n) == "test" or (also_dev and role_of(n) == "dev")})
    if bad:
        raise NBVError(f"{what}: {', '.join(bad)} is a test object of the out-of-distribution "
                       "benchmark (nbv.geometry.sources): it may be looked at once per "
                       "configuration, never trained on or used to choose; take objects of the "
                       "train role")


def data_dir() -> Path:
    """The installed ``pybullet_data`` folder (found, not imported)."""
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:
        raise NBVError(f"objects.source={SOURCE}: pybullet_data is not installed (pip install "
                       f"{PACKAGE}; scripts/setup.sh installs it)")
    return Path(list(spec.submodule_search_locations)[0])


def relative_path(name: str) -> str:
    """The file of object ``name`` under pybullet_data."""
    name = str(name)
    if name in EVERYDAY:
        return EVERYDAY[name]
    if _is_random(name):
        i = name[len(RANDOM_PREFIX):]
        return f"random_urdfs/{i}/{i}.obj"
    raise NBVError(f"object={name!r}: not an object of objects.source={SOURCE} (the everyday "
                   f"meshes {', '.join(EVERYDAY)}, or {RANDOM_PREFIX}000 .. "
                   f"{random_name(N_RANDOM - 1)})")


def mesh_path(name: str) -> Path:
    """The mesh file of object ``name`` in the installed pybullet_data (a procedural shape's:
    nbv's own, :func:`nbv.geometry.shapes.mesh_path`)."""
    from . import shapes

    if shapes.is_shape(name):
        return shapes.mesh_path(name)
    p = data_dir() / relative_path(name)
    if not p.is_file():
        raise NBVError(f"object={name!r}: {p} missing from the installed pybullet_data "
                       f"(expected {PACKAGE})")
    return p
