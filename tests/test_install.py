"""The package as installed (issue 35, item 1): `python -m nbv` and `nbv --version`; the
metadata (a LICENSE that matches `license = "MIT"`, test-only dependencies in the `test` extra);
and, marked slow, a wheel built from the checkout, installed outside it (not editable), whose
`nbv` finds the configs it ships (`nbv/conf`) and plans a grid."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_python_m_nbv_prints_the_version():
    want = pyproject()["project"]["version"]
    p = subprocess.run([sys.executable, "-m", "nbv", "--version"], cwd=REPO, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0 and p.stdout == f"nbv {want}\n" and p.stderr == "", p
    import nbv
    from nbv.cli import version

    assert version() == want == nbv.__version__


def test_license_and_extras_match_the_metadata():
    py = pyproject()["project"]
    assert py["license"] == "MIT" and py["license-files"] == ["LICENSE"]
    text = (REPO / "LICENSE").read_text()
    assert text.startswith("MIT License\n") and "Copyright (c) 2026 the nbv authors" in text
    deps = " ".join(py["dependencies"])
    assert "trimesh" not in deps and "pytest" not in deps
    assert any(d.startswith("trimesh") for d in py["optional-dependencies"]["test"])
    # trimesh is imported by the tests only (the package and the workflow never import it)
    for p in [*(REPO / "nbv").rglob("*.py"), *(REPO / "workflow").rglob("*.smk"),
              REPO / "Snakefile"]:
        assert "import trimesh" not in p.read_text() and "from trimesh" not in p.read_text(), p
    # the lock (what scripts/setup.sh installs, the tests included) pins it
    assert any(line.startswith("trimesh==") for line in
               (REPO / "requirements.lock").read_text().splitlines())


def test_the_checkout_reads_its_own_conf():
    """In a checkout nbv reads the top-level conf/ that users edit (never a packaged copy)."""
    from nbv import app, configs, networks

    assert configs.in_checkout() and app.CONF_DIR == str(REPO / "conf")
    assert networks.CONF_MODEL == REPO / "conf" / "model"
    assert not (REPO / "nbv" / "conf").exists()


@pytest.mark.slow
def test_the_wheel_installed_outside_the_checkout_plans_a_grid(tmp_path):
    """`pip wheel` of the checkout's sources, installed (--no-deps --target: the dependencies
    are this environment's) and run from a folder outside the checkout: its nbv reads the
    configs the wheel ships as nbv/conf, `nbv --version` answers, and `python -m nbv plan`
    and the `nbv` script plan a 32^3 grid with the shipped model."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "setup.py", "MANIFEST.in", "LICENSE", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for name in ("nbv", "conf"):
        shutil.copytree(REPO / name, src / name,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.so", "build"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    p = subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w",
                        str(tmp_path / "dist"), str(src)], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    (whl,) = (tmp_path / "dist").glob("nbv-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    confs = {str(q.relative_to(REPO / "conf")) for q in (REPO / "conf").rglob("*.yaml")}
    assert {f"nbv/conf/{c}" for c in confs} <= names
    assert {"nbv/__main__.py", "nbv/data/nbvnet.npz", "nbv/data/nbvnet.pt"} <= names
    assert sum(n.startswith("nbv/data/shapes/shp_") for n in names) == 600   # the procedural shapes
    meta = zipfile.ZipFile(whl).read(f"nbv-{pyproject()['project']['version']}.dist-info/METADATA")
    meta = meta.decode()
    assert "License-Expression: MIT" in meta
    trimesh = [line for line in meta.splitlines() if line.startswith("Requires-Dist: trimesh")]
    assert trimesh and all(line.endswith('; extra == "test"') for line in trimesh), trimesh
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)

    site = tmp_path / "site"
    p = subprocess.run([*pip, "install", "--no-deps", "--no-compile", "--target", str(site),
                        str(whl)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    work = tmp_path / "work"                     # outside the checkout: no conf/ to be found
    work.mkdir()
    g = np.full((32, 32, 32), 0.5, np.float32)
    g[10:22, 10:22, 10:14] = 0.9
    np.save(work / "g.npy", g)
    env = {**os.environ, "PYTHONPATH": str(site), "NBV_RESULTS": str(tmp_path / "results")}

    def run(*args):
        return subprocess.run(list(args), cwd=work, env=env, capture_output=True, text=True,
                              timeout=300)

    p = run(sys.executable, "-c", "import nbv.app, nbv.networks, nbv.configs; "
            "print(nbv.app.__file__); print(nbv.app.CONF_DIR); print(nbv.configs.in_checkout())")
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines() == [str(site / "nbv" / "app.py"), str(site / "nbv" / "conf"),
                                     "False"]
    p = run(sys.executable, "-m", "nbv", "--version")
    assert p.returncode == 0 and p.stdout == f"nbv {pyproject()['project']['version']}\n", p
    p = run(sys.executable, "-m", "nbv", "plan", "g.npy", "--visited", "3", "--set",
            "viewsphere.radius=0.5")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert 0 <= out["class"] < 14 and out["class"] != 3 and len(out["logits"]) == 14
    assert np.isclose(np.linalg.norm(out["position_m"]), 0.5, atol=1e-5)
    assert out["source"] == str(site / "nbv" / "data" / "nbvnet.npz")
    script = site / "bin" / "nbv"               # the console script pip wrote
    p = run(str(script), "plan", "g.npy", "--visited", "3")
    assert p.returncode == 0, p.stderr
    again = json.loads(p.stdout)
    assert again["class"] == out["class"] and again["logits"] == out["logits"]
    p = run(sys.executable, "-m", "nbv", "plan", "g.npy", "--preset", "quick")
    assert p.returncode == 0 and json.loads(p.stdout)["planner"] == "nbvnet", p.stderr


def test_gitignore_covers_what_the_readmes_commands_write():
    """`snakemake --report report.html`, `nbv reconstruct ... --out rec/` (and its default
    folder), a wheel build: ignored by git in the checkout."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    paths = ["report.html", "rec/coverage.csv", "reconstruct-crate-nbvnet/summary.json",
             "build/lib/nbv/conf/config.yaml", "dist/nbv-0.1.0-py3-none-any.whl",
             "nbv.egg-info/PKG-INFO", "results/quick/REPORT.md", "mlartifacts/1/x"]
    p = subprocess.run(["git", "check-ignore", "--no-index", *paths], cwd=REPO,
                       capture_output=True, text=True)
    assert p.stdout.split() == paths, p
    # and nothing the repository tracks is hidden by them
    tracked = subprocess.run(["git", "ls-files", "-ci", "--exclude-standard"], cwd=REPO,
                             capture_output=True, text=True).stdout.split()
    assert tracked == [], tracked
