"""Helpers the Snakemake workflow calls (kept out of the Snakefile): presets, results folders,
object and model lists, paths.

Vocabulary: a *preset* is what a results folder is computed with (``quick``, ``paper`` or
``custom-<dir>`` for a user's folder of meshes); its *folder* is ``results/<folder>/`` and the
MLflow experiment ``nbv-<folder>``. The folder is the preset's name when no override is given,
``<preset>-<8 hex>`` (see :func:`folder_overrides`, :func:`overrides_digest`) when any of
``hydra=``, ``objects=``, ``models=``, ``epochs=`` or ``settings=`` is, and ``--config name=NAME``
when the user names it, so that an override never writes over a preset's own results.
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
from pathlib import Path

from hydra import compose, initialize_config_dir

from .app import CONF_DIR, driver_env, model_names  # noqa: F401 (driver_env: common.smk)
from .app import stop_jobs_on_interrupt  # noqa: F401 (common.smk: onstart)
from .io import NBVError
from .geometry.mesh import NAME_RE, list_mesh_dir, resolve_object
from .geometry.poses import base_name, instances

PRESETS = ("quick", "paper")
# Every results folder name: quick, paper, custom-<dir>, <preset>-<8 hex>, a `name=` folder.
PRESET_RE = r"[A-Za-z0-9_-]+"
SPLITS = ("example", "object")


def custom_name(meshes: str) -> str:
    """The results folder of a user's folder of meshes: ``custom-<folder name>``, every character
    but ASCII letters, digits, ``_`` and ``-`` spelt ``_`` (``my meshes``: ``custom-my_meshes``).
    A name of another script loses its accents (``tasses_à_café``: ``custom-tasses_a_cafe``); where
    letters remain that ASCII cannot spell, 8 hex digits of the name follow (``杯子``:
    ``custom-<8 hex>``), so that two such folders get two results folders."""
    name = Path(meshes).resolve().name
    if name.isascii():
        return "custom-" + (re.sub(r"[^A-Za-z0-9_-]", "_", name) or "meshes")
    import unicodedata

    plain = "".join(c for c in unicodedata.normalize("NFKD", name) if not unicodedata.combining(c))
    base = re.sub(r"[^A-Za-z0-9_-]", "_", plain)
    if not plain.isascii():
        tag = hashlib.sha256(unicodedata.normalize("NFC", name).encode(
            "utf-8", "surrogateescape")).hexdigest()[:8]
        base = "-".join(x for x in (re.sub(r"_+", "_", base).strip("_"), tag) if x)
    return f"custom-{base or 'meshes'}"


def default_preset(config: dict) -> str:
    """The preset of the default target `all`: the meshes folder's, else ``config['preset']``."""
    m = config.get("meshes")
    if m is not None and not str(m).strip():
        raise NBVError("meshes: empty; pass --config meshes=/path/to/folder (or leave it out for "
                       "the quick preset)")
    return custom_name(m) if m else config.get("preset", "quick")


def other_snakemake_here(workdir: Path) -> list[int]:
    """Pids of other Snakemake processes whose working directory is ``workdir`` (this process
    and its ancestors excluded)."""
    mine = {os.getpid()}
    p = os.getpid()
    while p > 1:                                   # ancestors: a wrapper script, a shell
        try:
            with open(f"/proc/{p}/stat", "rb") as f:
                p = int(f.read().rsplit(b")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            break
        mine.add(p)
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) in mine:
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
            if not any(Path(a.decode(errors="replace")).name.startswith("snakemake")
                       for a in argv[:3]):
                continue
            if Path(os.readlink(d / "cwd")).resolve() == workdir:
                found.append(int(d.name))
        except OSError:
            continue
    return found


def clear_stale_locks(workdir: str | Path = ".") -> int:
    """Remove Snakemake's locks of ``workdir`` when no other Snakemake process runs there: they
    are left by a killed run (``kill -9``, a power cut) and would make the same command fail
    with "Directory cannot be locked" until ``snakemake --unlock``. Returns how many it removed."""
    workdir = Path(workdir).resolve()
    locks = workdir / ".snakemake" / "locks"
    files = sorted(locks.glob("*.lock")) if locks.is_dir() else []
    if not files or other_snakemake_here(workdir):
        return 0
    for f in files:
        f.unlink(missing_ok=True)
    print(f"nbv: removed {len(files)} stale Snakemake lock(s) of {workdir} (no other snakemake "
          "runs there: left by a killed run)", file=sys.stderr)
    return len(files)


def accepted_objects(screen_json) -> list[str]:
    """The meshes a ``screen_meshes`` job accepted."""
    import json

    return list(json.loads(Path(screen_json).read_text())["accepted"])


def folder_mesh_files(preset: str, config: dict) -> list[str]:
    """The mesh files of the user's folder behind results folder ``preset`` (valid names only;
    the screening names the others)."""
    if not is_custom(preset, config):
        raise NBVError(f"results/{preset}/: screen_meshes is for a user's folder of meshes")
    check_folder_source(preset, config["meshes"])
    return [str(p) for p in list_mesh_dir(config["meshes"], warn=lambda *_: None).values()]


def targets_label(dag_settings) -> str:
    """The targets of an invocation as one short label (``all`` when none were named)."""
    t = sorted(str(x) for x in (getattr(dag_settings, "targets", None) or []))
    label = " ".join(t) or "all"
    return label if len(label) <= 80 else label[:77] + "..."


def check_config_args(args: list[str]) -> None:
    """Refuse ``--config KEY=`` with an empty value for the keys where empty would silently mean
    the default (``meshes=`` would run the quick preset; ``objects=`` its own objects)."""
    for a in args:
        key, _, val = str(a).partition("=")
        if key in ("meshes", "objects", "name", "models", "settings") and not val.strip():
            raise NBVError(f"--config {key}=: empty value; give one (e.g. meshes=/path/to/folder) "
                           "or leave the key out for the default")


def check_folder_source(folder: str, meshes: str | None, results: Path = Path("results")) -> None:
    """Refuse a user's mesh folder whose results folder already holds another folder's objects
    (``a/hidden3`` and ``b/hidden3`` both map to ``results/custom-hidden3/``)."""
    import json

    if not meshes:
        return
    here = Path(meshes).resolve()
    for info in sorted((results / folder / "objects").glob("*/info.json")):
        try:
            src = Path(json.loads(info.read_text())["source"]).parent.resolve()
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if src != here:
            raise NBVError(f"results/{folder}/ holds the objects of {src}, not of meshes={here}: "
                           "two folders of one name; pass --config name=NAME to give this one "
                           "its own results folder")


def extra_overrides(config: dict) -> list[str]:
    """``--config hydra=[...]`` (a list, or one string of space-separated overrides)."""
    extra = config.get("hydra") or []
    if isinstance(extra, str):
        extra = extra.split()
    extra = [str(e) for e in extra]
    for e in extra:
        if re.match(r"^[+~]*preset=", e):
            raise NBVError(f"hydra: {e!r}: the results folder (and `preset`) is set by the workflow; "
                           "use --config name=NAME to choose it")
    return extra


_DAG_KEYS = re.compile(r"^[+~]*train\.dag_(models|splits|seeds)=")


def job_overrides(overrides: list[str]) -> list[str]:
    """``--config hydra=`` overrides less ``train.dag_models|dag_splits|dag_seeds``: those choose
    which jobs the DAG runs (as ``--config models=`` does), not what any job computes, so they name
    no results folder and reach no job's command line (another list of seeds trains only the new
    seeds)."""
    return [e for e in overrides if not _DAG_KEYS.match(e)]


def overrides_digest(overrides: list[str]) -> str:
    """First 8 hex digits of the SHA-256 of the sorted overrides, one per line."""
    return hashlib.sha256("\n".join(sorted(overrides)).encode()).hexdigest()[:8]


def check_name(name) -> str:
    """``--config name=NAME``: a folder name of letters, digits, ``_`` and ``-``, not a preset's."""
    name = str(name)
    if not re.fullmatch(PRESET_RE, name):
        raise NBVError(f"name: {name!r} must consist of letters, digits, '_' and '-'")
    if name in PRESETS:
        raise NBVError(f"name: {name!r} is the folder of the preset {name} itself; choose another name")
    return name


# --config keys that change what a results folder holds, beside hydra= (see folder_overrides)
FOLDER_KEYS = ("objects", "models", "epochs", "settings")


def folder_overrides(config: dict) -> list[str]:
    """Everything of this ``--config`` that changes what a results folder holds, one string each:
    the ``hydra=`` overrides (``train.dag_*`` included: they choose which networks are trained and
    evaluated) and ``objects=``, ``models=``, ``epochs=``, ``settings=`` (a user's folder of
    meshes with other settings than ``quick``) as ``--config KEY=VALUE``. Empty: the preset as
    shipped, in its own folder."""
    out = extra_overrides(config)
    for key in FOLDER_KEYS:
        v = config.get(key)
        if v is None or (key == "settings" and v == "quick"):
            continue
        if isinstance(v, (list, tuple)):
            v = "[" + ",".join(map(str, v)) + "]"
        out.append(f"--config {key}={v}")
    return out


def folder_of(preset: str, config: dict) -> str:
    """The results folder of ``preset`` under this workflow config: ``name=`` when given, the
    preset's own name when nothing of :func:`folder_overrides` is set, else
    ``<preset>-<8 hex of those overrides>``. So no override ever writes into a preset's folder."""
    if config.get("name"):
        name = check_name(config["name"])
        if preset != default_preset(config):
            raise NBVError(f"--config name={name} names the folder of the preset "
                           f"{default_preset(config)}; to write {preset} there add preset={preset}"
                           if preset in PRESETS else
                           f"--config name={name} names the folder of {default_preset(config)}, "
                           f"not of {preset}")
        return name
    extra = folder_overrides(config)
    return f"{preset}-{overrides_digest(extra)}" if extra else preset


def say_folders(default: str, config: dict) -> None:
    """Tell (stderr) which results folders this ``--config`` writes, when its overrides move
    them away from the presets' own (``results/quick/`` and ``results/paper/`` stay untouched)."""
    given = folder_overrides(config)
    if not given or config.get("name"):
        return
    where = [f"results/{folder_of(default, config)}/"]
    if default != "paper":
        where.append(f"results/{folder_of('paper', config)}/ (reproduce_paper)")
    print(f"nbv: with {', '.join(given)} the results go to {' and '.join(where)}",
          file=sys.stderr)


def preset_of(folder: str, config: dict) -> str:
    """The preset that results folder ``folder`` is computed with under this config (the inverse
    of :func:`folder_of`); a folder of another config is refused, naming this config's folder."""
    presets = list(dict.fromkeys([default_preset(config), *PRESETS]))
    for p in presets:
        try:
            if folder_of(p, config) == folder:
                return p
        except NBVError:
            continue
    if folder.startswith("custom-") and not config.get("meshes"):
        raise NBVError(f"preset {folder}: needs --config meshes=DIR")
    valid = []
    for p in presets:
        try:
            valid.append(f"results/{folder_of(p, config)}/")
        except NBVError:
            pass
    given = folder_overrides(config)
    raise NBVError(f"results/{folder}/ is no results folder of this --config "
                   f"({', '.join(given) or 'no overrides'}; name={config.get('name')}): with it "
                   f"the workflow writes {' or '.join(valid)} (target that folder's files), and "
                   "--config name=NAME writes results/NAME/. A preset's own folder is only ever "
                   "written without overrides (docs/layout.md, Results folders)")


def is_custom(folder: str, config: dict) -> bool:
    return preset_of(folder, config).startswith("custom-")


def hydra_overrides(folder: str, config: dict, stage: str | None = None) -> list[str]:
    """Hydra overrides that the steps writing ``results/<folder>/`` get. With ``stage`` (``data``
    | ``train`` | ``eval``), less the ``--config hydra=`` overrides of config groups that stage
    does not read (``_STAGE_SKIPS``): ``hydra=["train.epochs=5"]`` reruns the training and what
    follows it, not the data stages; and less the ``train.dag_*`` overrides, which choose jobs
    (:func:`job_overrides`). The results folder names every other override."""
    preset = preset_of(folder, config)
    if preset in PRESETS:
        ov = [f"experiment={preset}"]
    else:
        settings = config.get("settings", "quick")
        ov = [f"experiment={settings}", "objects=dir",
              f"objects.dir={hydra_str(str(Path(config['meshes']).resolve()))}"]
    if folder != preset or preset not in PRESETS:
        ov.append(f"preset={folder}")      # results/<folder>/ and the MLflow experiment nbv-<folder>
    if not stage:
        return ov + extra_overrides(config)
    skip = set(_STAGE_SKIPS[stage])
    return ov + [e for e in job_overrides(extra_overrides(config))
                 if (m := re.match(r"^[+~]*([A-Za-z_][\w-]*)", e)) is None or m.group(1) not in skip]


def check_models(models) -> list[str]:
    """``--config models=[...]``: networks the DAG trains and evaluates, each a conf/model/ name."""
    known = model_names()
    models = [str(m) for m in (models or [])]
    if not models:
        raise NBVError(f"models: empty; choose from {', '.join(known)}")
    for m in models:
        if m not in known:
            raise NBVError(f"models: {m!r} is not a network of conf/model/ "
                           f"(known: {', '.join(known)})")
    if len(set(models)) != len(models):
        raise NBVError(f"models: {models} lists a network twice")
    return models


def model_re() -> str:
    """The ``{model}`` wildcard constraint: any network of conf/model/."""
    return "|".join(re.escape(m) for m in model_names())


def split_overrides(split: str) -> list[str]:
    """Hydra overrides of a training split: ``example`` (the paper's 80/20 of examples; the model
    is logged and registered) or ``object`` (whole objects held out; not logged as a model)."""
    if split == "example":
        return ["train.split=example"]
    if split == "object":
        return ["train.split=object", "train.log_model=false"]
    raise NBVError(f"split {split!r}: expected one of {', '.join(SPLITS)}")


def use_driver_python() -> None:
    """Put the folder of the interpreter running Snakemake first on PATH, so that a rule's plain
    ``python`` is this one (a `.venv/bin/snakemake` run without an activated venv works); under
    ``--sdm conda`` Snakemake activates the rule's environment in front of it."""
    bindir = os.path.dirname(sys.executable)
    path = os.environ.get("PATH", "")
    if path.split(os.pathsep)[0] != bindir:
        os.environ["PATH"] = bindir + (os.pathsep + path if path else "")


_COMPOSED: dict = {}

# config keys no stage's results depend on (paths, per-job inputs, switches of speed or logging)
_NOT_RESULTS = ("io", "object", "tracking", "kernels", "paths", "hydra", "preset", "hparams_search")
# what each stage's results do not depend on either
_STAGE_SKIPS = {"data": ("train", "model", "eval"), "train": ("eval",), "eval": ()}


def _compose(overrides: list[str]):
    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        return compose("config", overrides=overrides)


# keys a `+`/`++` override may add: the workflow's own ++eval.models.NAME (open dicts)
_OPEN_KEYS = re.compile(r"^eval\.models\.")


def check_added_keys(base: list[str], extra: list[str]) -> None:
    """Refuse a ``+KEY=``/``++KEY=`` override of ``hydra=`` that adds an option no stage reads (a
    typo would otherwise pass silently and only rename the results folder)."""
    from omegaconf import OmegaConf

    adds = [(e, m.group(1)) for e in extra
            if (m := re.match(r"^\+\+?([A-Za-z_][\w.-]*)=", e)) and not m.group(1).startswith("hydra.")
            and not _OPEN_KEYS.match(m.group(1))]
    if not adds:
        return
    cfg = _compose(base)
    for e, key in adds:
        if OmegaConf.select(cfg, key, default="__missing__") == "__missing__":
            parent = key.rpartition(".")[0]
            node = OmegaConf.select(cfg, parent) if parent else cfg
            known = sorted(node.keys()) if OmegaConf.is_dict(node) else []
            raise NBVError(f"hydra: {e!r}: {key} is no option of the config"
                           + (f" ({parent}: {', '.join(map(str, known))})" if known else "")
                           + "; set an existing one without '+'")


def compose_preset(preset: str, config: dict, model: str | None = None):
    """The Hydra config of the jobs writing results folder ``preset`` (composed once per set of
    overrides; treat it as read-only); ``model``: that network's training jobs' config."""
    overrides = hydra_overrides(preset, config) + ([f"model={model}"] if model else [])
    key = "\n".join(overrides)
    if key not in _COMPOSED:
        from .checks import check_config

        if model is None:
            extra = extra_overrides(config)
            check_added_keys(overrides[: len(overrides) - len(extra)], extra)
        cfg = _compose(overrides)
        # every option a job of this folder will read is checked now, when the DAG is built:
        # before Snakemake deletes any job's old outputs
        try:
            check_config(cfg, model=model is not None)
        except NBVError as e:
            raise NBVError(f"results/{preset}/: {e}") from None
        _COMPOSED[key] = cfg
    return _COMPOSED[key]


def config_digest(preset: str, config: dict, stage: str) -> str:
    """16 hex digits of the composed config that a ``stage`` (``data`` | ``train`` | ``eval``)
    of results folder ``preset`` reads. A rule's param: Snakemake reruns a job when it changes,
    e.g. after an edit of ``conf/oracle/paper.yaml``, not only after a new ``--config hydra=``."""
    from omegaconf import OmegaConf

    cfg = compose_preset(preset, config)
    skip = set(_NOT_RESULTS) | set(_STAGE_SKIPS[stage])
    keep = {k: OmegaConf.to_container(cfg[k], resolve=True) if OmegaConf.is_config(cfg[k])
            else cfg[k] for k in cfg if k not in skip}
    for k in ("train", "test"):      # each job's objects are its wildcards and inputs
        keep.get("objects", {}).pop(k, None)
    for k in ("dag_models", "dag_splits", "dag_seeds"):   # which jobs exist, not what one computes
        keep.get("train", {}).pop(k, None)
    keep.get("eval", {}).pop("progress", None)     # a progress bar changes no result
    if "seed" in keep.get("train", {}) and keep["train"]["seed"] is None:
        keep["train"].pop("seed")       # null: the top-level seed, already in the digest
    if "dagger_at" in keep.get("train", {}) and not keep["train"]["dagger_at"]:
        for k in ("dagger_at", "dagger_budget", "dagger_starts", "dagger_data"):   # inert then
            keep["train"].pop(k, None)
    text = OmegaConf.to_yaml(OmegaConf.create(keep), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def object_sets(preset: str, config: dict) -> tuple[list[str], list[str]]:
    """(training objects, held-out test objects) of results folder ``preset``; a user's folder of
    meshes: all its meshes train."""
    if is_custom(preset, config):
        check_folder_source(preset, config["meshes"])
        return sorted(list_mesh_dir(config["meshes"])), []
    cfg = compose_preset(preset, config)
    given = config.get("objects")
    if given is not None and not isinstance(given, (list, tuple)):
        raise NBVError(f"objects={given!r}: expected a list, e.g. --config 'objects=[025_mug]'")
    if given is not None and len(given) == 0:
        raise NBVError("objects=[]: empty; name at least one training object (or leave it out "
                       "for the preset's own)")
    train = list(given) if given is not None else list(cfg.objects.train)
    test = list(cfg.objects.test)
    dup = sorted({str(n) for n in train if train.count(n) > 1})
    if dup:
        raise NBVError(f"objects: {', '.join(dup)} listed more than once")
    leak = sorted(set(map(str, train)) & set(map(str, test)))
    if leak:
        raise NBVError(f"objects: {', '.join(leak)} is a held-out test object of results/{preset}/ "
                       "(objects.test): training on it would leak into the evaluation")
    train = instances(train, int(cfg.objects.get("poses", 1)))     # objects.poses: N instances
    for n in train + test:
        if not NAME_RE.match(str(n)):
            raise NBVError(f"objects: {n!r} is not a valid object name")
    return train, test


def train_splits(preset: str, config: dict) -> list[str]:
    """The splits the DAG trains every network on in results folder ``preset``
    (``train.dag_splits`` of its Hydra config; the example split is always first: it is the one
    evaluated)."""
    cfg = compose_preset(preset, config)
    splits = list(cfg.train.get("dag_splits") or SPLITS)
    bad = [s for s in splits if s not in SPLITS]
    if bad or "example" not in splits:
        raise NBVError(f"train.dag_splits={splits}: expected a list of {', '.join(SPLITS)} that "
                       "holds 'example' (the split that is evaluated)")
    return ["example"] + [s for s in splits if s != "example"]


def train_seeds(preset: str, config: dict) -> list[int]:
    """The training seeds of results folder ``preset`` (``train.dag_seeds``): an empty list trains
    each network once, in ``train/<split>/<model>/`` with the preset's seed; a list trains it once
    per seed, in ``train/<split>/<model>/seed<S>/`` with ``train.seed=S``, and the evaluation
    plans with the ensemble of those networks (the mean of their log-softmax) under the network's
    name."""
    from omegaconf import OmegaConf

    seeds = compose_preset(preset, config).train.get("dag_seeds")
    if seeds is None:
        return []
    out = list(seeds) if OmegaConf.is_list(seeds) else []
    if not out or len(set(out)) != len(out) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in out):
        raise NBVError(f"train.dag_seeds={seeds!r}: expected null or a non-empty list of distinct "
                       "non-negative integers (one training per seed, evaluated as an ensemble)")
    return out


def coverage_selection(preset: str, config: dict) -> bool:
    """Whether the trainings of results folder ``preset`` choose their checkpoint by their own
    episodes on validation objects (``train.select_metric: coverage``) of the folder's own
    ``objects/`` (``train.val_meshes`` null): they then read those meshes and surface samples."""
    t = compose_preset(preset, config).train
    return str(t.get("select_metric") or "gain") == "coverage" and not t.get("val_meshes")


def dagger_on(preset: str, config: dict) -> bool:
    """Whether the trainings of results folder ``preset`` label DAgger rounds
    (``train.dagger_at``): they then read the training objects' render caches and surfaces."""
    return bool(compose_preset(preset, config).train.get("dagger_at"))


def mesh_source(preset: str, name: str, config: dict) -> list[str]:
    """The source mesh of an object as a Snakemake input, or [] when it cannot be found (the
    prepare job then fails for that object alone, with a message naming the problem)."""
    try:
        if is_custom(preset, config):
            return [str(resolve_object(base_name(name), "dir", config["meshes"]))]
        return [str(resolve_object(base_name(name), "ycb", None))]
    except NBVError:
        return []


def quote(args: list[str]) -> str:
    """Hydra overrides as words of a shell command (each one shell-quoted; a user's string in a
    value is escaped for Hydra first, :func:`hydra_str`)."""
    import shlex

    return " ".join(shlex.quote(a) for a in args)


def hydra_str(value: str, quoted: bool = False) -> str:
    """A user's string (a folder, an object name) as a Hydra override value that the apps read as
    this literal text, never as an expression (:func:`nbv.app.hydra_str`; refused by name when it
    cannot be)."""
    from .app import hydra_str as escape

    return escape(value, quoted)


def preset_models(preset: str, config: dict) -> list[str]:
    """The networks the DAG trains and evaluates in results folder ``preset``: ``--config
    models=[...]`` when given, else the preset's ``train.dag_models``. Each one's ``model.*``
    options (with the folder's overrides) are checked now, before any job runs."""
    if config.get("models"):
        models = check_models(config["models"])
    else:
        models = check_models(list(compose_preset(preset, config).train.get("dag_models") or []))
    for m in models:
        compose_preset(preset, config, model=m)
    return models


def planners_override(preset: str, config: dict, models: list[str]) -> str:
    """``eval.planners=[...]``: the preset's planners without the networks it does not train
    (so that an evaluation job does not warn about a network it was never meant to have)."""
    known = set(model_names())
    planners = [p for p in compose_preset(preset, config).eval.planners
                if p not in known or p in models]
    return f"eval.planners=[{','.join(planners)}]"


def dag_models() -> list[str]:
    """The networks the paper preset's DAG trains and evaluates (``models:`` of
    ``workflow/config.yaml``, else ``train.dag_models``), for the benchmarks and anything else that
    measures what the workflow runs."""
    import yaml

    cfg = yaml.safe_load((Path(CONF_DIR).parent / "workflow" / "config.yaml").read_text())
    return preset_models("paper", {**cfg, "preset": "paper", "meshes": None, "hydra": []})
