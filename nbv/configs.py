"""Where the Hydra configs are. In a checkout: the top-level ``conf/``, the folder users edit
(an editable install, ``python -m nbv...`` in the repository, the workflow's jobs). Installed
from a wheel (``pip install .``): the copy the wheel ships as ``nbv/conf`` (``setup.py`` copies
``conf/`` there when it builds). Imports nothing heavy: ``nbv.networks`` reads it too."""

from __future__ import annotations

from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
CHECKOUT = PACKAGE.parent
"""The repository root when nbv runs from a checkout (else the folder that holds the package)."""
CHECKOUT_CONF = CHECKOUT / "conf"
PACKAGED_CONF = PACKAGE / "conf"


def in_checkout() -> bool:
    """Whether this nbv is a checkout's (its ``conf/config.yaml`` and ``pyproject.toml`` beside
    the package) rather than an installed wheel's."""
    return (CHECKOUT_CONF / "config.yaml").is_file() and (CHECKOUT / "pyproject.toml").is_file()


def conf_dir() -> Path:
    """The config folder: the checkout's ``conf/``, else the installed ``nbv/conf``."""
    return CHECKOUT_CONF if in_checkout() else PACKAGED_CONF
