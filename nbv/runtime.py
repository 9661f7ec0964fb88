"""What every layer uses at run time and that needs no config: named wall-clock sections
(:class:`Timer`) and an object's seeded generators (:func:`object_seed`). No Hydra here, so that
``nbv.recon`` and the other wings import no config library (:mod:`nbv.app` re-exports both)."""

from __future__ import annotations

import contextlib
import time
import zlib

import numpy as np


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
