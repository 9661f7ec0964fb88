"""The types of the config groups, as Hydra structured configs: one dataclass schema per group,
registered in Hydra's config store (:func:`register`) as ``schema/<group>`` (``objects/dir.yaml``:
``schema/objects_dir``), which the group's YAML files extend (``defaults: [/schema/<group>@_here_,
_self_]``; the files that extend another one of their group, ``train/quick.yaml``,
``objects/ycb_quick.yaml``, ..., inherit it). Hydra then
checks every value's type when the config is composed: a bad override (``grid.resolution=abc``,
``train.ema=true``, a word where a list belongs) is refused with Hydra's own message (its reason:
:func:`composition_error`) before any app or the workflow reads it.

The YAML files hold every value (and their comments say what each means); the schemas hold only
the types, every default is ``???`` (``MISSING``), and the fields come in the YAML files' order,
so that the composed config has the same keys, in the same order, with the same values as it had
without them. What a type cannot say (ranges, choices among strings, relations between options:
``sensor.far > sensor.near``, a 32^3 grid, 14 classes, no held-out object among the training
ones) stays in :mod:`nbv.checks`.

Conventions:

* :data:`Number` (``Union[int, float]``) where the YAML value is a float: an integer override
  (``train.val_fraction=0``, ``grid.margin=50``) stays the integer it was (a ``float`` field would
  turn it into ``0.0``, which changes MLflow parameters, checkpoint fingerprints and the stage
  digests of the results folders that gave it); a string or a boolean is refused.
* ``Optional[...]`` where null is a documented value (or was accepted by the checks).
* ``Any`` where a value has more than one shape: ``objects.scale`` (null, a factor or ``auto``),
  ``train.dagger_at`` and ``train.select_views`` (one integer or a list), the values of
  ``eval.models`` (null, a path or URI, or a list of them for an ensemble).
* Choices among strings are ``str``, not an ``Enum``: ``OmegaConf.to_container`` would hand out
  enum members, which ``json.dumps`` of the training settings (the checkpoint fingerprint of
  :mod:`nbv.learn.checkpoints`) cannot write, and ``to_yaml`` prints their names; the choice is
  checked by :mod:`nbv.checks`.

No schema for ``model``: each network (``conf/model/*.yaml``) has fields of its own and is built
from its ``_target_`` (:mod:`nbv.networks`), so one schema would either refuse a network's own
fields or say nothing; :func:`nbv.checks.check_model_config` checks the one option they share
(``dropout``: one number or one per layer). Nor for the primary config (``conf/config.yaml``:
paths, per-job inputs, Hydra's own settings).

Registration must come before any composition: :mod:`nbv.app` calls :func:`register` when it is
imported, and every entry that composes (the apps' ``hydra.main``, the workflow, the ``nbv``
command, the tests and benchmarks) imports it for ``CONF_DIR``.
"""

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Union

from omegaconf import MISSING

Number = Union[int, float]
"""A number: an integer stays an integer, a float a float (neither a string nor a boolean)."""


@dataclass
class NoiseSchema:
    base: Number = MISSING
    quad: Number = MISSING


@dataclass
class SensorSchema:
    """``conf/sensor/*.yaml``: the pinhole depth camera."""
    width: int = MISSING
    height: int = MISSING
    fx: Number = MISSING
    fy: Number = MISSING
    cx: Optional[Number] = MISSING
    cy: Optional[Number] = MISSING
    near: Number = MISSING
    far: Number = MISSING
    noise: NoiseSchema = field(default_factory=NoiseSchema)


@dataclass
class ViewsphereSchema:
    """``conf/viewsphere/*.yaml``: the candidate views."""
    radius: Number = MISSING
    classes: str = MISSING
    n_classes: int = MISSING
    n_initial: int = MISSING
    min_clearance: Number = MISSING


@dataclass
class GridSchema:
    """``conf/grid/*.yaml``: the probabilistic occupancy grid."""
    resolution: int = MISSING
    margin: Number = MISSING
    p_hit: Number = MISSING
    p_miss: Number = MISSING
    p_min: Number = MISSING
    p_max: Number = MISSING


@dataclass
class IssSchema:
    salient_radius: Number = MISSING
    non_max_radius: Number = MISSING
    gamma_21: Number = MISSING
    gamma_32: Number = MISSING
    min_neighbors: int = MISSING


@dataclass
class OracleSchema:
    """``conf/oracle/*.yaml``: Algorithm 1 and its exploration rollouts."""
    gap: Number = MISSING
    s_cov: Number = MISSING
    max_iter: int = MISSING
    thresh_overlap: Number = MISSING
    min_keypoints: int = MISSING
    reference: str = MISSING
    leaf: Number = MISSING
    overlap: str = MISSING
    explore: Optional[int] = MISSING
    explore_follow: Optional[Number] = MISSING
    explore_s_cov: Optional[Number] = MISSING
    explore_seed: Optional[int] = MISSING
    surface_spacing: Number = MISSING
    iss: IssSchema = field(default_factory=IssSchema)
    teacher: Optional[str] = MISSING


@dataclass
class TrainSchema:
    """``conf/train/*.yaml``: the training (``quick`` extends ``paper``, which extends this)."""
    optimizer: str = MISSING
    lr: Number = MISSING
    lr_schedule: str = MISSING
    weight_decay: Number = MISSING
    batch_size: int = MISSING
    epochs: int = MISSING
    target: str = MISSING
    ema: Optional[Number] = MISSING
    soft_temperature: Number = MISSING
    soft_candidates: str = MISSING
    example_weight: str = MISSING
    dag_models: List[str] = MISSING
    dag_splits: List[str] = MISSING
    dag_seeds: Optional[List[int]] = MISSING
    split: str = MISSING
    test_fraction: Number = MISSING
    test_objects: Optional[List[str]] = MISSING
    val_fraction: Optional[Number] = MISSING
    val_objects: Optional[List[str]] = MISSING
    select_metric: str = MISSING
    select_views: Any = MISSING           # a list of view counts, or one
    val_meshes: Optional[str] = MISSING
    select_objects: Optional[List[str]] = MISSING
    split_seed: int = MISSING
    seed: Optional[int] = MISSING
    dagger_at: Any = MISSING              # null, a list of epochs, or one
    dagger_budget: int = MISSING
    dagger_starts: Optional[int] = MISSING
    dagger_data: Optional[str] = MISSING
    init_from: Optional[str] = MISSING
    early_stopping: Optional[int] = MISSING
    precision: str = MISSING
    fused_adam: bool = MISSING
    device: str = MISSING
    threads: Optional[int] = MISSING
    checkpoint_every: int = MISSING
    progress: bool = MISSING
    eval_batch_size: int = MISSING
    log_model: bool = MISSING
    resume: bool = MISSING
    stop_after: Optional[int] = MISSING


@dataclass
class RaysSchema:
    side: int = MISSING
    step: Number = MISSING


@dataclass
class SnapshotSchema:
    planner: Optional[str] = MISSING
    episode: Optional[int] = MISSING
    protocol: str = MISSING


@dataclass
class EvalSchema:
    """``conf/eval/*.yaml``: the reconstruction of held-out objects and the report."""
    planners: List[str] = MISSING
    models: Dict[str, Any] = MISSING      # network -> null | checkpoint or URI | a list of them
    ensemble: str = MISSING
    n_episodes: int = MISSING
    seed: int = MISSING
    protocols: List[str] = MISSING
    budget: int = MISSING
    max_steps: int = MISSING
    reference: str = MISSING
    threads: int = MISSING
    rays: RaysSchema = field(default_factory=RaysSchema)
    classic_exclude_visited: bool = MISSING
    ig_unknown_occupancy: Number = MISSING
    unknown_tol: Number = MISSING
    save_grids: bool = MISSING
    progress: bool = MISSING
    meshes: Optional[str] = MISSING
    inputs: Optional[List[str]] = MISSING
    snapshot: SnapshotSchema = field(default_factory=SnapshotSchema)


@dataclass
class ObjectsSchema:
    """``conf/objects/ycb_paper.yaml`` and the sets that extend it (source ``ycb``, or another
    source such as ``pybullet`` set by override)."""
    source: str = MISSING
    dir: Optional[str] = MISSING
    poses: Optional[int] = MISSING
    pose_faces: bool = MISSING
    scale: Any = MISSING                  # null | a factor | auto
    auto_extent: Optional[Number] = MISSING
    train: List[str] = MISSING
    test: List[str] = MISSING


@dataclass
class MixedObjectsSchema:
    """``conf/objects/ycb_pybullet.yaml``: YCB objects and the random objects of pybullet_data
    (source ``mixed``; ``random_train``: how many of the ``train`` role join the training list)."""
    source: str = MISSING
    dir: Optional[str] = MISSING
    poses: Optional[int] = MISSING
    pose_faces: bool = MISSING
    scale: Any = MISSING                  # null | a factor | auto (the YCB meshes'; pybullet: auto)
    auto_extent: Optional[Number] = MISSING
    random_train: int = MISSING
    shapes_train: int = MISSING           # procedural shapes (nbv.geometry.shapes) of the train role
    shapes_poses: int = MISSING           # instances per training shape, posed ones on another face
    train: List[str] = MISSING
    test: List[str] = MISSING


@dataclass
class DirObjectsSchema:
    """``conf/objects/dir.yaml``: a user's folder of meshes (no poses; its own key order)."""
    source: str = MISSING
    dir: Optional[str] = MISSING
    train: List[str] = MISSING
    test: List[str] = MISSING
    scale: Any = MISSING                  # null | a factor | auto
    auto_extent: Optional[Number] = MISSING


SCHEMAS: dict[str, type] = {
    "sensor": SensorSchema,
    "viewsphere": ViewsphereSchema,
    "grid": GridSchema,
    "oracle": OracleSchema,
    "train": TrainSchema,
    "eval": EvalSchema,
    "objects": ObjectsSchema,
    "objects_dir": DirObjectsSchema,
    "objects_mixed": MixedObjectsSchema,
}
"""name -> dataclass, stored as ``schema/<name>``: a group of its own, so that no schema is an
option of the group it types (``grid=...`` lists and takes only ``conf/grid/*.yaml``). A YAML file
extends one with ``defaults: [/schema/<name>@_here_, _self_]`` (``_here_``: at the file's own
package, e.g. ``grid``)."""

_registered = False


def register() -> None:
    """Store every schema in Hydra's config store (once per process; Hydra's launchers hand the
    store on to their jobs)."""
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for name, node in SCHEMAS.items():
        cs.store(group="schema", name=name, node=node, provider="nbv")
    _registered = True


def composition_error(exc: BaseException) -> str:
    """Hydra's refusal to compose (``ConfigCompositionException`` and the like) as one line with
    its reason, which Hydra keeps in the exception's cause (an OmegaConf error such as ``Value
    'abc' of type 'str' could not be converted to Integer``) and leaves out of its message."""
    text = " ".join(ln.strip() for ln in str(exc).splitlines() if ln.strip())
    cause = exc.__cause__
    if cause is not None and str(cause).strip():
        text += f": {str(cause).strip().splitlines()[0]}"
    return text
