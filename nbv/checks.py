"""Checks of a composed config, run before any job starts (the workflow composes every preset's
config when it builds the DAG) and again by each stage: a bad option is refused by name, with what
is expected, before any output is touched (Snakemake deletes a job's outputs before running it).

The types are not checked here: the groups' schemas (:mod:`nbv.schema`) have Hydra refuse a value
of the wrong type when it composes the config, so an integer option holds an integer, a number
option an int or a float, a list option a list, null only where the schema allows it. What remains
is what a type cannot say: ranges, the choices of a string option, relations between options, and
the ``model.*`` options (no schema: each network has its own fields) and ``objects.scale`` (null,
a factor or ``auto``).
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from . import NUM_CLASSES
from .io import NBVError

GRID_RESOLUTION = 32      # the networks take 32^3 grids (the paper)


def _num(cfg, key: str, lo: float | None = None, hi: float | None = None, *, strict_lo=False,
         integer=False):
    """The range of number option ``key`` (its type is the schema's; null, where the schema allows
    it, passes); ``integer``: worded as an integer option."""
    v = OmegaConf.select(cfg, key, default=None)
    if v is None:
        return None
    want = "an integer" if integer else "a number"
    if v != v:                                  # NaN: a float, but no number
        raise NBVError(f"{key}={v!r}: expected {want}")
    if lo is not None and (v <= lo if strict_lo else v < lo):
        raise NBVError(f"{key}={v!r}: expected {want} {'>' if strict_lo else '>='} {lo}")
    if hi is not None and v > hi:
        raise NBVError(f"{key}={v!r}: expected {want} <= {hi}")
    return v


def _choice(cfg, key: str, choices: tuple[str, ...]):
    v = OmegaConf.select(cfg, key, default=None)
    if str(v) not in choices:
        raise NBVError(f"{key}={v!r}: expected {' | '.join(choices)}")
    return v


def check_objects(cfg: DictConfig) -> None:
    """``objects.*``: no duplicate or empty training list, no held-out test object among the
    training objects (it would leak into the evaluation), a valid ``scale`` and ``poses``."""
    o = cfg.objects
    train = list(o.get("train") or [])
    test = list(o.get("test") or [])
    if o.get("source") == "ycb" and not train:
        raise NBVError("objects.train: empty (at least one training object is needed)")
    dup = sorted({n for n in train if train.count(n) > 1})
    if dup:
        raise NBVError(f"objects.train: {', '.join(map(str, dup))} listed more than once")
    leak = sorted(set(map(str, train)) & set(map(str, test)))
    if leak:
        raise NBVError(f"objects: {', '.join(leak)} is both a training object and a held-out test "
                       "object (objects.test): the evaluation would measure objects the networks "
                       "saw; remove it from the training objects")
    if o.get("source") in ("pybullet", "mixed"):     # the benchmark's test objects never train
        from .geometry.sources import check_not_test, drawn_training

        check_not_test(train, "objects.train")
        if o.get("source") == "mixed":
            n = o.get("random_train", 0)         # an int (the schema); its range: training_random
            extra = sorted(set(map(str, train)) & set(drawn_training(n, o.get("shapes_train"))))
            if extra:
                raise NBVError(f"objects.train: {', '.join(extra)} is also drawn by "
                               f"objects.random_train={n} or objects.shapes_train; list it once")
    _num(cfg, "objects.poses", 1, integer=True)
    if o.get("shapes_poses") is not None:
        _num(cfg, "objects.shapes_poses", 1, integer=True)
        if int(o.shapes_poses) > 1 and int(o.get("poses", 1)) > 1:
            raise NBVError(f"objects.shapes_poses={o.shapes_poses} with objects.poses={o.poses}: "
                           "set one of them (shapes_poses poses the procedural shapes alone, "
                           "objects.poses every training object)")
    s = o.get("scale")            # no type of a schema: null, a number or a word
    if s is not None and s != "auto":
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not s > 0:
            raise NBVError(f"objects.scale={s!r}: expected null (the file is in metres), a factor "
                           "> 0 (0.001 for millimetres, 0.0254 for inches) or auto")
    _num(cfg, "objects.auto_extent", 0.0, strict_lo=True)


MIN_SPAN_VOXELS = 8
"""Voxels the object must span along its largest extent (at 32^3 with the default margin 0.05 it
spans 29 and fills about 1,400 voxels; 8 across leaves a sphere about 200 surface voxels)."""


def check_grid_margin(margin) -> float:
    """``grid.margin`` (a fraction of the object's largest extent added on each side of the grid's
    cube): the object spans ``resolution / (1 + 2 margin)`` voxels, at least
    :data:`MIN_SPAN_VOXELS` of them, or the grid cannot see it (coverage reads ~0.8 whatever a
    planner does). A number (the schema's type)."""
    hi = (GRID_RESOLUTION / MIN_SPAN_VOXELS - 1) / 2
    if not 0.0 <= margin <= hi:
        span = GRID_RESOLUTION / (1 + 2 * margin) if margin > -0.5 else float("nan")
        raise NBVError(f"grid.margin={margin!r}: expected a fraction in [0, {hi:g}]; the object "
                       f"would span {span:.2g} of the {GRID_RESOLUTION} voxels along its largest "
                       f"extent (at least {MIN_SPAN_VOXELS}, so that it fills a few hundred voxels)")
    return float(margin)


def check_model_config(mcfg: DictConfig) -> None:
    """``model.*``: every drop probability (one number, or one per layer) in [0, 1): 1 drops every
    activation (a network that cannot learn), above 1 is no probability. ``model`` has no schema
    (:mod:`nbv.schema`), so the type is checked here too."""
    name = mcfg.get("name", "model")
    d = mcfg.get("dropout")
    values = list(d) if OmegaConf.is_list(d) or isinstance(d, (list, tuple)) else [d]
    for v in values:
        if v is None and d is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v or not 0.0 <= v < 1.0:
            raise NBVError(f"model.dropout={OmegaConf.to_container(d) if OmegaConf.is_config(d) else d!r} "
                           f"({name}): expected drop probabilities in [0, 1) (1 drops every "
                           "activation: the network cannot learn)")


def check_data_config(cfg: DictConfig) -> None:
    """The sensor, view sphere, grid and oracle options the data stages read."""
    for k in ("width", "height"):
        _num(cfg, f"sensor.{k}", 1, integer=True)
    for k in ("fx", "fy"):
        _num(cfg, f"sensor.{k}", 0.0, strict_lo=True)
    near = _num(cfg, "sensor.near", 0.0, strict_lo=True)
    far = _num(cfg, "sensor.far", 0.0, strict_lo=True)
    if far <= near:
        raise NBVError(f"sensor.far={far}: must be greater than sensor.near={near}")
    for k in ("base", "quad"):
        _num(cfg, f"sensor.noise.{k}", 0.0)
    if cfg.oracle.get("teacher") is not None:
        from .planning.lookahead import check_teacher

        check_teacher(str(cfg.oracle.teacher))
    vs = cfg.viewsphere
    _num(cfg, "viewsphere.radius", 0.0, strict_lo=True)
    n = _num(cfg, "viewsphere.n_classes", 1, integer=True)
    if n != NUM_CLASSES:
        raise NBVError(f"viewsphere.n_classes={n}: the networks, shards and planners have "
                       f"{NUM_CLASSES} classes (the paper's view sphere); only {NUM_CLASSES} "
                       "is supported")
    _choice(cfg, "viewsphere.classes", ("even", "authors"))
    _num(cfg, "viewsphere.n_initial", 1, integer=True)
    _num(cfg, "viewsphere.min_clearance", 0.0)
    if float(vs.min_clearance) >= float(vs.radius):
        raise NBVError(f"viewsphere.min_clearance={vs.min_clearance}: must be smaller than "
                       f"viewsphere.radius={vs.radius}")
    r = _num(cfg, "grid.resolution", 1, integer=True)
    if r != GRID_RESOLUTION:
        raise NBVError(f"grid.resolution={r}: the networks take {GRID_RESOLUTION}^3 grids (the "
                       f"paper); only {GRID_RESOLUTION} is supported")
    check_grid_margin(cfg.grid.margin)
    for k in ("p_hit", "p_miss", "p_min", "p_max"):
        _num(cfg, f"grid.{k}", 0.0, 1.0, strict_lo=True)
    g = cfg.grid
    if not (float(g.p_min) < 0.5 < float(g.p_max)) or not float(g.p_miss) < 0.5 < float(g.p_hit):
        raise NBVError(f"grid: expected p_min < 0.5 < p_max and p_miss < 0.5 < p_hit (got p_min="
                       f"{g.p_min}, p_max={g.p_max}, p_miss={g.p_miss}, p_hit={g.p_hit})")
    _num(cfg, "oracle.gap", 0.0, strict_lo=True)
    _num(cfg, "oracle.s_cov", 0.0, 1.0, strict_lo=True)
    _num(cfg, "oracle.max_iter", 1, integer=True)
    _num(cfg, "oracle.thresh_overlap", 0.0, 1.0)
    _num(cfg, "oracle.min_keypoints", 0, integer=True)
    _choice(cfg, "oracle.reference", ("observable", "whole"))
    _choice(cfg, "oracle.overlap", ("points", "cells"))
    _num(cfg, "oracle.leaf", 0.0, strict_lo=True)
    _num(cfg, "oracle.surface_spacing", 0.0, strict_lo=True)
    _num(cfg, "oracle.explore", 0, integer=True)
    _num(cfg, "oracle.explore_follow", 0.0, 1.0)
    _num(cfg, "oracle.explore_seed", 0, integer=True)
    _num(cfg, "oracle.explore_s_cov", 0.0, 1.0, strict_lo=True)


def check_eval_config(cfg: DictConfig) -> None:
    _num(cfg, "eval.n_episodes", 1, integer=True)
    _num(cfg, "eval.budget", 1, integer=True)
    _num(cfg, "eval.max_steps", 1, integer=True)
    bad = [p for p in (cfg.eval.protocols or []) if p not in ("paper", "budget")]
    if bad or not cfg.eval.protocols:
        raise NBVError(f"eval.protocols={list(cfg.eval.protocols or [])}: expected a non-empty "
                       "list of paper | budget")


_TRAIN_INT_KEYS = {"batch_size": 1, "epochs": 1, "checkpoint_every": 1, "eval_batch_size": 1}
_TRAIN_OPT_INT_KEYS = {"early_stopping": 1, "threads": 1, "stop_after": 1, "seed": 0}
_TRAIN_CHOICES = {"precision": ("fp32", "bf16", "bf16_onednn"),
                  "split": ("example", "object"), "target": ("hard", "soft"),
                  "lr_schedule": ("constant", "cosine"), "optimizer": ("adam",),
                  "soft_candidates": ("valid", "all", "teacher"),
                  "example_weight": ("uniform", "stake"),
                  "select_metric": ("gain", "acc", "coverage")}


def check_ema(decay) -> None:
    """``train.ema``: null (off) or a decay strictly between 0 and 1 (its type too: it also checks
    the argument of :func:`nbv.learn.averaging.weight_average`, which is no config)."""
    if decay is not None and (isinstance(decay, bool) or not isinstance(decay, (int, float))
                              or not 0.0 < decay < 1.0):
        raise NBVError(f"train.ema={decay!r}: expected null (off) or a decay strictly between 0 "
                       "and 1, e.g. 0.99")


def check_train_config(tcfg: DictConfig) -> None:
    """Refuse a bad ``train.*`` option by name before any file is read or written."""
    def bad(key, val, want):
        raise NBVError(f"train.{key}={val!r}: expected {want}")

    for key, lo in _TRAIN_INT_KEYS.items():
        v = tcfg.get(key)
        if v < lo:
            bad(key, v, f"an integer >= {lo}")
    for key, lo in _TRAIN_OPT_INT_KEYS.items():
        v = tcfg.get(key)
        if v is not None and v < lo:
            bad(key, v, f"null or an integer >= {lo}")
    from .learn.dagger import dagger_epochs
    from .specs import plain

    dagger_epochs(plain(tcfg))
    t = tcfg.get("soft_temperature", 0.25)
    if not t > 0:
        bad("soft_temperature", t, "a number > 0")
    check_ema(tcfg.get("ema"))
    vf = tcfg.get("val_fraction") or 0.0
    if not 0.0 <= vf < 1.0:
        bad("val_fraction", vf, "a fraction in [0, 1)")
    for key in ("lr", "weight_decay", "test_fraction"):
        v = tcfg.get(key)
        if v != v or v < 0:
            bad(key, v, "a non-negative number")
    if not float(tcfg.lr) > 0:
        bad("lr", tcfg.lr, "a learning rate > 0 (0 never changes a weight: the network cannot "
                           "learn), e.g. 0.001")
    if not 0.0 < float(tcfg.test_fraction) < 1.0:
        bad("test_fraction", tcfg.test_fraction, "a fraction strictly between 0 and 1")
    for key, choices in _TRAIN_CHOICES.items():      # strings (the schema), one of these
        v = tcfg.get(key)
        if key in tcfg and v not in choices:
            bad(key, v, " | ".join(choices))
    init = tcfg.get("init_from")
    if init is not None and not Path(str(init)).is_file():
        bad("init_from", init, "null or an existing training checkpoint of the network "
                               "(best.pt, last.pt, nbv/data/nbvnet.pt)")


def check_config(cfg: DictConfig, stages: tuple[str, ...] = ("data", "train", "eval"),
                 model: bool = True) -> None:
    """Every check of the stages ``stages`` reads (all by default: what the workflow runs);
    ``model``: the ``model.*`` options too (the config composed for one network's training)."""
    check_objects(cfg)
    if "data" in stages:
        check_data_config(cfg)
    if "train" in stages:
        check_train_config(cfg.train)
        if model and "model" in cfg:
            check_model_config(cfg.model)
    if "eval" in stages:
        check_eval_config(cfg)
