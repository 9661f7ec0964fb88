"""Shared plumbing of the Hydra apps: clean error exits, config access, timers."""

from __future__ import annotations

import contextlib
import functools
import sys
import time
import zlib
from pathlib import Path
from typing import Any, Callable

import numpy as np
from omegaconf import DictConfig, OmegaConf

from .io import NBVError

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")


def clean_errors(fn: Callable[[DictConfig], Any]) -> Callable[[DictConfig], Any]:
    """Turn :class:`NBVError` into a one-line message on stderr and exit status 1."""

    @functools.wraps(fn)
    def wrapper(cfg: DictConfig):
        try:
            return fn(cfg)
        except NBVError as e:
            print(f"nbv error: {e}", file=sys.stderr, flush=True)
            sys.exit(1)

    return wrapper


def to_dict(cfg: DictConfig) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]


def need(cfg: DictConfig, key: str) -> Any:
    """A required option (e.g. ``io.out``), with a clear error naming it."""
    v = OmegaConf.select(cfg, key, default=None)
    if v is None or v == "":
        raise NBVError(f"option {key} is required (pass {key}=...)")
    return v


def object_seed(seed: int, name: str, *extra: int) -> np.random.Generator:
    """A generator seeded by (seed, object name, extra ints): stable across runs and machines."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode()), *map(int, extra)])


class Timer:
    """Named wall-clock sections: ``with t("render"): ...``; ``t.seconds`` holds the totals."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


def model_names() -> tuple[str, ...]:
    """The networks this project defines: the ``name`` of every ``conf/model/*.yaml``, sorted.
    The one list that the workflow's rules, the report and the benchmarks read."""
    names = []
    for p in sorted(Path(CONF_DIR, "model").glob("*.yaml")):
        name = OmegaConf.load(p).get("name")
        if name != p.stem:
            raise NBVError(f"{p}: name {name!r} must equal the file's stem {p.stem!r}")
        names.append(str(name))
    return tuple(names)


def use_kernels(cfg: DictConfig) -> bool:
    """Apply the config key ``kernels`` (true | false | null: the environment ``NBV_KERNELS``
    decides, on by default) to :mod:`nbv.kernels`; returns whether they are on."""
    from . import kernels

    v = OmegaConf.select(cfg, "kernels", default=None)
    if v is not None and not isinstance(v, bool):
        raise NBVError(f"kernels={v!r}: expected true, false or null")
    kernels.set_enabled(v)
    return kernels.enabled()
