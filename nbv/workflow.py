"""Helpers the Snakemake workflow calls (kept out of the Snakefile): presets, object lists, paths."""

from __future__ import annotations

import re
from pathlib import Path

from hydra import compose, initialize_config_dir

from .app import CONF_DIR
from .io import NBVError
from .geometry.mesh import NAME_RE, list_mesh_dir, resolve_object

PRESETS = ("quick", "paper")
PRESET_RE = r"(quick|paper|custom-[A-Za-z0-9_-]+)"


def custom_name(meshes: str) -> str:
    base = re.sub(r"[^A-Za-z0-9_-]", "_", Path(meshes).resolve().name) or "meshes"
    return f"custom-{base}"


def hydra_overrides(preset: str, config: dict) -> list[str]:
    """Hydra overrides that every step of ``preset`` gets."""
    if preset in PRESETS:
        ov = [f"experiment={preset}"]
    elif preset.startswith("custom-"):
        meshes = config.get("meshes")
        if not meshes:
            raise NBVError(f"preset {preset}: needs --config meshes=DIR")
        settings = config.get("settings", "quick")
        ov = [f"experiment={settings}", "objects=dir", f"objects.dir={Path(meshes).resolve()}",
              f"preset={preset}"]
    else:
        raise NBVError(f"preset {preset!r}: expected quick, paper or custom-<name>")
    extra = config.get("hydra") or []
    if isinstance(extra, str):
        extra = extra.split()
    return ov + [str(e) for e in extra]


def compose_preset(preset: str, config: dict):
    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        return compose("config", overrides=hydra_overrides(preset, config))


def object_sets(preset: str, config: dict) -> tuple[list[str], list[str]]:
    """(training objects, held-out test objects) of a preset; a user folder: all its meshes train."""
    if preset.startswith("custom-"):
        return sorted(list_mesh_dir(config["meshes"])), []
    cfg = compose_preset(preset, config)
    train = list(config.get("objects") or cfg.objects.train)
    test = list(cfg.objects.test)
    for n in train + test:
        if not NAME_RE.match(str(n)):
            raise NBVError(f"objects: {n!r} is not a valid object name")
    return train, test


def mesh_source(preset: str, name: str, config: dict) -> list[str]:
    """The source mesh of an object as a Snakemake input, or [] when it cannot be found (the
    prepare job then fails for that object alone, with a message naming the problem)."""
    try:
        if preset.startswith("custom-"):
            return [str(resolve_object(name, "dir", config["meshes"]))]
        return [str(resolve_object(name, "ycb", None))]
    except NBVError:
        return []


def quote(args: list[str]) -> str:
    import shlex

    return " ".join(shlex.quote(a) for a in args)
