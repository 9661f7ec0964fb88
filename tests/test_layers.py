"""The layers of the package (issue 34): the Hydra config stops at the stages, and the library's
units stay small.

- ``nbv.recon``, ``nbv.planning``, ``nbv.learn`` and ``nbv.geometry`` never import omegaconf or
  hydra (they take typed frozen specs, built once per stage by :mod:`nbv.specs`), checked in a
  fresh interpreter that imports every one of their modules;
- no function of the library is over 80 lines or takes over 6 parameters (``self``/``cls``
  aside) unless its docstring gives the reason (it says "parameters"), checked on the source.
"""

from __future__ import annotations

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import nbv

WINGS = ("recon", "planning", "learn", "geometry")
PKG = Path(nbv.__file__).parent


def wing_modules() -> list[str]:
    mods = []
    for wing in WINGS:
        mods.append(f"nbv.{wing}")
        for m in pkgutil.iter_modules([str(PKG / wing)]):
            mods.append(f"nbv.{wing}.{m.name}")
    return mods


def test_the_wings_import_no_config_library():
    mods = wing_modules()
    assert "nbv.learn.fit" in mods and "nbv.recon.oracle" in mods and "nbv.planning.network" in mods
    code = ("import importlib, sys\n"
            f"for m in {mods!r}: importlib.import_module(m)\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('omegaconf', 'hydra'))\n"
            "print(','.join(bad))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip() == "", f"the wings pull in {p.stdout.strip()}"


def test_the_wings_never_name_a_dictconfig():
    hits = []
    for wing in WINGS:
        for f in sorted((PKG / wing).rglob("*.py")):
            text = f.read_text()
            for word in ("DictConfig", "OmegaConf", "omegaconf", "hydra.utils"):
                if word in text:
                    hits.append(f"{f.relative_to(PKG)}: {word}")
    assert not hits, hits


def offenders(sources: dict[str, str]) -> list[str]:
    """Functions of ``sources`` (name -> Python text) over 80 lines or 6 parameters (``self`` and
    ``cls`` aside) whose docstring does not say why (the words "parameters" or "lines")."""
    bad = []
    for path, text in sources.items():
        for n in ast.walk(ast.parse(text)):
            if not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            a = n.args
            params = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs
                      if x.arg not in ("self", "cls")]
            params += [x.arg for x in (a.vararg, a.kwarg) if x is not None]
            lines = n.end_lineno - n.lineno + 1
            doc = ast.get_docstring(n) or ""
            if (lines > 80 or len(params) > 6) and "parameters" not in doc and "lines" not in doc:
                bad.append(f"{path}:{n.lineno} {n.name}: {lines} lines, {len(params)} parameters")
    return bad


def test_no_long_function_or_long_signature_without_a_reason():
    sources = {str(f.relative_to(PKG)): f.read_text() for f in sorted(PKG.rglob("*.py"))}
    bad = offenders(sources)
    assert not bad, "\n".join(bad)


def test_the_size_check_finds_what_it_should():
    long_sig = "def f(self, a, b, c, d, e, f, g):\n    return 1\n"
    long_body = "def h():\n" + "    x = 1\n" * 80
    reasoned = 'def k(a, b, c, d, e, f, g):\n    """Seven parameters: the kernel\'s own."""\n'
    six = "def m(self, a, b, c, d, e, f):\n    return 1\n"
    got = offenders({"x.py": long_sig + long_body + reasoned + six})
    assert got == ["x.py:1 f: 2 lines, 7 parameters", "x.py:3 h: 81 lines, 0 parameters"]
