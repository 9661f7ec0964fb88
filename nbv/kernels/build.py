"""Build and load the C++ kernels of :mod:`nbv.kernels` (``src/*.cpp``, shipped as package data).

Each library is compiled on first use with the system C++ compiler (``$CXX``, default ``c++``;
``-O3 -march=native``) into ``$XDG_CACHE_HOME/nbv`` (default ``~/.cache/nbv``), keyed by its
source, flags and this CPU's feature flags, and loaded with ctypes (which releases the GIL, so a
batch can be split over Python threads). When the kernels are switched off (:func:`enabled`) or a
library cannot be built, :meth:`LazyLibrary.get` is None and callers use plain PyTorch.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import platform
import subprocess
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

log = logging.getLogger("nbv.kernels")
SRC = Path(__file__).resolve().parent / "src"
_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_override: bool | None = None


def enabled() -> bool:
    """The one switch: False when ``NBV_KERNELS`` is 0/false/off or :func:`set_enabled` said so."""
    if _override is not None:
        return _override
    return os.environ.get("NBV_KERNELS", "1").strip().lower() not in ("0", "false", "off", "no")


def set_enabled(on: bool | None) -> None:
    """Force the switch for this process (the apps pass the config key ``kernels``); None: the
    environment decides again."""
    global _override
    _override = None if on is None else bool(on)


@contextlib.contextmanager
def switched(on: bool | None):
    """The switch forced to ``on`` (None: the environment decides) inside the block and put back
    as it was after it (for tests and scripts; the apps use the config key ``kernels``)."""
    global _override
    before = _override
    set_enabled(on)
    try:
        yield
    finally:
        _override = before


def _cpu_tag() -> str:
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = line
                break
    except OSError:
        pass
    return hashlib.sha256((platform.machine() + flags).encode()).hexdigest()[:12]


def compile_library(name: str, source: str, extra_flags: tuple[str, ...] = ()) -> ctypes.CDLL:
    """Build C++ ``source`` into ``<cache>/<name>-<hash>.so`` once and load it; the hash covers
    the source, the flags and this CPU's feature flags (``-march=native``)."""
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "nbv"
    cflags = ["-O3", "-march=native", "-shared", "-fPIC", "-std=gnu++17", "-ffp-contract=fast",
              "-pthread", *extra_flags]
    key = hashlib.sha256((source + " ".join(cflags) + _cpu_tag()).encode()).hexdigest()[:16]
    so = cache / f"{name}-{key}.so"
    if not so.exists():
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache) as td:
            src = Path(td) / f"{name}.cpp"
            src.write_text(source)
            tmp = Path(td) / so.name
            cc = os.environ.get("CXX", "c++")
            subprocess.run([cc, *cflags, str(src), "-o", str(tmp)], check=True,
                           capture_output=True, timeout=120)
            os.replace(tmp, so)
    return ctypes.CDLL(str(so))


class LazyLibrary:
    """``src/<name>.cpp`` compiled and loaded on first use; ``get()`` is None (after one warning
    when the build fails) if it cannot be built or the kernels are switched off."""

    def __init__(self, name: str, declare, what: str, flags: tuple[str, ...] = ()):
        self.name, self.declare, self.what, self.flags = name, declare, what, flags
        self._lib: ctypes.CDLL | None = None
        self._failed = False

    @property
    def source(self) -> str:
        return (SRC / f"{self.name}.cpp").read_text()

    def get(self) -> ctypes.CDLL | None:
        if not enabled():
            return None
        if self._lib is not None or self._failed:
            return self._lib
        with _lock:
            if self._lib is None and not self._failed:
                try:
                    lib = compile_library(self.name, self.source, self.flags)
                    self.declare(lib)
                    self._lib = lib
                except Exception as e:  # no compiler, read-only cache, ...
                    self._failed = True
                    log.warning("%s unavailable (%s); plain PyTorch is used", self.what, e)
        return self._lib


def run_parallel(fn, chunks: list[tuple]) -> list:
    """``fn(*chunk)`` for every chunk, on a shared thread pool (ctypes calls release the GIL)."""
    global _pool
    if len(chunks) == 1:
        return [fn(*chunks[0])]
    if _pool is None or _pool._max_workers < len(chunks):
        _pool = ThreadPoolExecutor(max_workers=len(chunks), thread_name_prefix="nbv-kernel")
    return list(_pool.map(lambda args: fn(*args), chunks))


def element_chunks(n: int) -> list[tuple[int, int]]:
    """``n`` elements split over ``torch.get_num_threads()`` ranges aligned to 32 elements."""
    t = max(1, torch.get_num_threads())
    edges = [min(n, (round(i * n / t) + 31) // 32 * 32) for i in range(t)] + [n]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def batch_chunks(nb: int) -> list[tuple[int, int]]:
    """``nb`` batch items split over at most ``torch.get_num_threads()`` ranges."""
    t = max(1, min(torch.get_num_threads(), nb))
    edges = [round(i * nb / t) for i in range(t + 1)]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]
