"""Results folders: presets, the folder a ``--config`` writes, its Hydra overrides and their digest,
and the quoting of a user's strings on the jobs' command lines (the workflow's vocabulary; the
composed configs and what the DAG reads from them are :mod:`nbv.workflow`'s).

Vocabulary: a *preset* is what a results folder is computed with (``quick``, ``paper`` or
``custom-<dir>`` for a user's folder of meshes); its *folder* is ``results/<folder>/`` and the
MLflow experiment ``nbv-<folder>``. The folder is the preset's name when no override is given,
``<preset>-<8 hex>`` (see :func:`folder_overrides`, :func:`overrides_digest`) when any of
``hydra=``, ``objects=``, ``models=``, ``epochs=`` or ``settings=`` is, and ``--config name=NAME``
when the user names it, so that an override never writes over a preset's own results.
"""

from __future__ import annotations

import hashlib
import re
import sys
from pathlib import Path

from .io import NBVError


PRESETS = ("quick", "paper")
# Every results folder name: quick, paper, custom-<dir>, <preset>-<8 hex>, a `name=` folder.
PRESET_RE = r"[A-Za-z0-9_-]+"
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


def check_config_args(args: list[str]) -> None:
    """Refuse ``--config KEY=`` with an empty value for the keys where empty would silently mean
    the default (``meshes=`` would run the quick preset; ``objects=`` its own objects)."""
    for a in args:
        key, _, val = str(a).partition("=")
        if key in ("meshes", "objects", "name", "models", "settings", "evaluate") \
                and not val.strip():
            raise NBVError(f"--config {key}=: empty value; give one (e.g. meshes=/path/to/folder) "
                           "or leave the key out for the default")


# --config evaluate= of a user's folder of meshes (workflow/config.yaml says what each does)
EVALUATE = ("shipped", "trained")


def check_evaluate(config: dict) -> str | None:
    """``--config evaluate=shipped|trained``: what the DAG does with a user's folder of meshes
    beyond its dataset; refused without ``meshes=`` (a preset always trains and evaluates)."""
    ev = config.get("evaluate")
    if ev is None:
        return None
    if ev not in EVALUATE:
        raise NBVError(f"--config evaluate={ev}: expected one of {', '.join(EVALUATE)}")
    if not config.get("meshes"):
        raise NBVError(f"--config evaluate={ev} is for a folder of your own meshes: add "
                       "meshes=/path/to/folder (a preset's run always trains and evaluates)")
    return ev


def check_name(name) -> str:
    """``--config name=NAME``: a folder name of letters, digits, ``_`` and ``-``, not a preset's."""
    name = str(name)
    if not re.fullmatch(PRESET_RE, name):
        raise NBVError(f"name: {name!r} must consist of letters, digits, '_' and '-'")
    if name in PRESETS:
        raise NBVError(f"name: {name!r} is the folder of the preset {name} itself; choose another name")
    return name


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
    which jobs the DAG runs (as ``--config models=`` does), not what any job computes, so they reach
    no job's command line; like every override they name the results folder
    (:func:`folder_overrides`)."""
    return [e for e in overrides if not _DAG_KEYS.match(e)]


def overrides_digest(overrides: list[str]) -> str:
    """First 8 hex digits of the SHA-256 of the sorted overrides, one per line."""
    return hashlib.sha256("\n".join(sorted(overrides)).encode()).hexdigest()[:8]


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
    them away from the presets' own, and the folder of its data stages where that is another
    (:func:`data_folder`)."""
    given = folder_overrides(config)
    if not given or config.get("name"):
        return
    def named(preset: str) -> str:
        folder = folder_of(preset, config)
        data = data_folder(folder, config)
        return f"results/{folder}/" + (f" (its dataset: results/{data}/)" if data != folder else "")

    where = [named(default)]
    if default != "paper":
        where.append(f"{named('paper')} (reproduce_paper)")
    print(f"nbv: with {', '.join(given)} the results go to {' and '.join(where)}",
          file=sys.stderr)


def preset_of(folder: str, config: dict) -> str:
    """The preset that results folder ``folder`` is computed with under this config (the inverse
    of :func:`folder_of`: this config's folder or the folder of its data stages,
    :func:`data_folder`); a folder of another config is refused, naming this config's folder."""
    presets = list(dict.fromkeys([default_preset(config), *PRESETS]))
    for cfg in (config, data_config(config)):
        for p in presets:
            try:
                if folder_of(p, cfg) == folder:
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


# the config groups a stage's results do not depend on: its jobs get no hydra= override of them
# (and nbv.workflow.config_digest leaves them out of the stage's digest)
STAGE_SKIPS = {"data": ("train", "model", "eval"), "train": ("eval",), "eval": ()}


def hydra_overrides(folder: str, config: dict, stage: str | None = None) -> list[str]:
    """Hydra overrides that the steps writing ``results/<folder>/`` get. With ``stage`` (``data``
    | ``train`` | ``eval``), less the ``--config hydra=`` overrides of config groups that stage
    does not read (``STAGE_SKIPS``): ``hydra=["train.epochs=5"]`` reruns the training and what
    follows it, not the data stages; and less the ``train.dag_*`` overrides, which choose jobs
    (:func:`job_overrides`). The results folder names every override (:func:`folder_overrides`)."""
    if stage in ("train", "eval"):
        check_trains_here(folder, config)
    config = folder_config(folder, config)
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
    return ov + stage_overrides(extra_overrides(config), stage)


def stage_overrides(extra: list[str], stage: str) -> list[str]:
    """The ``hydra=`` overrides ``extra`` that reach a ``stage`` job: less those of the config
    groups the stage does not read (``STAGE_SKIPS``) and the ``train.dag_*`` ones."""
    skip = set(STAGE_SKIPS[stage])
    return [e for e in job_overrides(extra)
            if (m := re.match(r"^[+~]*([A-Za-z_][\w-]*)", e)) is None or m.group(1) not in skip]


# --config keys that no data stage reads: the networks trained, the training's length
TRAIN_ONLY_KEYS = ("models", "epochs")


def data_config(config: dict) -> dict:
    """This workflow config as the data stages (screen, prepare, render, label, index, summary)
    see it: the ``hydra=`` overrides of the groups they read (:func:`stage_overrides`) and none
    of ``models=``/``epochs=``. Its folder (:func:`data_folder`) holds this config's data."""
    out = {k: v for k, v in config.items() if k not in TRAIN_ONLY_KEYS}
    out["hydra"] = stage_overrides(extra_overrides(config), "data")
    return out


def data_folder(folder: str, config: dict) -> str:
    """The results folder whose data stages the training and evaluation of ``folder`` read: the
    folder that the data-stage part of this config writes (:func:`data_config`). A training-only
    override (``hydra=["train.epochs=2"]``, ``epochs=``, ``models=``, ``train.dag_*``, ``model.*``,
    ``eval.*``) thereby trains on the dataset of the folder it came from (``results/quick/``), and
    one of data and training (``hydra=["oracle.gap=0.006","train.lr=0.002"]``) on that of
    ``hydra=["oracle.gap=0.006"]``: the same jobs with the same command lines, done once. A folder
    named by ``name=`` keeps its data stages itself."""
    if config.get("name"):
        return folder
    return folder_of(preset_of(folder, config), data_config(config))


def check_trains_here(folder: str, config: dict) -> None:
    """Refuse a training or evaluation job in ``results/<folder>/`` when this config writes only
    the data stages there (:func:`data_folder`), naming the folder its training goes to."""
    preset = preset_of(folder, config)
    if folder_of(preset, config) != folder:
        raise NBVError(f"results/{folder}/ holds only the data stages of this --config "
                       f"({', '.join(folder_overrides(config))}): its training and evaluation go "
                       f"to results/{folder_of(preset, config)}/ (target that folder's files). "
                       "A folder's training is only ever written by the overrides that name it "
                       "(docs/layout.md, Results folders)")


def folder_config(folder: str, config: dict) -> dict:
    """The workflow config that writes ``results/<folder>/``: this one, or :func:`data_config`
    for the folder of its data stages alone (:func:`data_folder`)."""
    preset = preset_of(folder, config)
    try:
        if folder_of(preset, config) == folder:
            return config
    except NBVError:
        pass
    return data_config(config)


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
