"""The presets' composed configs, saved: ``nbv plan`` / ``nbv reconstruct`` without ``--set`` read
the preset from ``nbv/data/composed.json`` instead of composing it with Hydra (a third of a
second, more than the rest of a plan), when the file was composed from exactly these configs.

The file holds, per preset, the container of Hydra's ``compose("config",
overrides=["experiment=<preset>"])`` (interpolations kept) and the digest of what composed it:
every ``*.yaml`` under the config folder (its relative path and bytes) and ``nbv/schema.py`` (the
groups' types). A config folder edited since (a user's ``conf/``) gives another digest, and the
preset is composed by Hydra as before: the file is a cache that cannot be stale, never a second
source of settings. Written by ``python -m nbv.composed`` (a test fails when it is out of date).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from .configs import PACKAGE, conf_dir

SNAPSHOT = PACKAGE / "data" / "composed.json"
PRESETS = ("quick", "paper")


def digest(folder: Path | None = None) -> str:
    """sha256 of the config folder's ``*.yaml`` files (relative path and bytes, sorted by path)
    and of ``nbv/schema.py``."""
    folder = Path(folder or conf_dir())
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*.yaml")):
        h.update(p.relative_to(folder).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    h.update((PACKAGE / "schema.py").read_bytes())
    return h.hexdigest()


def load(preset: str, path: Path = SNAPSHOT):
    """The composed config of ``preset`` (a struct-mode DictConfig, as Hydra's compose gives it)
    from the saved file, or None when the file is missing, of other configs, or lacks the preset."""
    try:
        saved = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if preset not in saved.get("presets", {}) or saved.get("digest") != digest():
        return None
    from omegaconf import OmegaConf

    cfg = OmegaConf.create(saved["presets"][preset])
    OmegaConf.set_struct(cfg, True)
    return cfg


def compose_preset(preset: str):
    """Hydra's composition of ``preset`` (what :func:`load` saves)."""
    from hydra import compose, initialize_config_dir

    from .app import CONF_DIR

    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        return compose("config", overrides=[f"experiment={preset}"])


def snapshot() -> dict:
    """The file's content for the current configs."""
    from omegaconf import OmegaConf

    return {"digest": digest(),
            "presets": {p: OmegaConf.to_container(compose_preset(p), resolve=False)
                        for p in PRESETS}}


def write(path: Path = SNAPSHOT) -> Path:
    from .io import write_text

    write_text(path, json.dumps(snapshot(), indent=1, sort_keys=True) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    print(f"wrote {write()}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
