"""The stages' Hydra entry point (nbv.app.hydra_app): one composition per run where only ``-m``
can set the mode, Hydra's own two where a config or an override could set it, the same outputs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nbv import app

from .dagutil import REPO

COUNTING = """
import atexit, runpy, sys
from hydra._internal.hydra import Hydra
n = [0]
original = Hydra.compose_config
def counted(self, *a, **k):
    n[0] += 1
    return original(self, *a, **k)
Hydra.compose_config = counted
atexit.register(lambda: print("COMPOSITIONS", n[0]))
sys.argv = ["nbv.stages.prepare", *sys.argv[1:]]
runpy.run_module("nbv.stages.prepare", run_name="__main__")
"""


def prepare(out: Path, *extra: str, flags: tuple[str, ...] = ()) -> tuple[int, str]:
    p = subprocess.run([sys.executable, "-c", COUNTING, *flags, "experiment=quick", "object='025_mug'",
                        f"io.out={out}", "tracking=false", *extra], cwd=REPO, capture_output=True,
                       text=True, env={**os.environ, "NBV_TRACKING": "off"}, timeout=300)
    assert p.returncode == 0, (p.stdout + p.stderr)[-2000:]
    return int(p.stdout.split("COMPOSITIONS")[-1].split()[0]), p.stdout


def test_mode_may_be_set_only_by_what_can_set_it():
    assert not app._conf_sets_a_mode()                  # conf/ leaves hydra.mode to -m
    assert not app.mode_may_be_set(["experiment=quick", "object='025_mug'", "model.mode=x"], [])
    assert app.mode_may_be_set(["hydra.mode=MULTIRUN"], [])
    assert app.mode_may_be_set(["hydra/launcher=submitit_slurm"], [])
    assert app.mode_may_be_set(["+hydra.searchpath=[file:///x]"], [])
    assert app.mode_may_be_set([], ["--config-dir", "/elsewhere"])
    assert app.mode_may_be_set([], ["-cn=other"])


def test_a_stage_composes_once_with_the_same_outputs_as_hydras_two(tmp_path):
    once, _ = prepare(tmp_path / "once")
    twice, _ = prepare(tmp_path / "twice", "hydra.mode=RUN")   # an override naming the mode
    assert (once, twice) == (1, 2)
    a, b = (json.loads((tmp_path / d / "info.json").read_text()) for d in ("once", "twice"))
    assert a == b and a["object"] == "025_mug" and a["watertight"] in (True, False)
    sa, sb = (np.load(tmp_path / d / "surface.npz") for d in ("once", "twice"))
    np.testing.assert_array_equal(sa["points"], sb["points"])
    assert (tmp_path / "once" / "mesh.ply").read_bytes() == (tmp_path / "twice" / "mesh.ply").read_bytes()


@pytest.mark.parametrize("flag", ["-m", "--multirun"])
def test_multirun_still_sweeps(tmp_path, flag):
    n, out = prepare(tmp_path / "s${seed}", "seed=0,1", f"hydra.sweep.dir={tmp_path / 'sweep'}",
                     flags=(flag,))
    for s in (0, 1):
        assert (tmp_path / f"s{s}" / "info.json").is_file(), out
    assert n == 1       # the sweep's (each job's comes from the config loader); Hydra's extra one skipped


def _stage(args: list[str], cwd: Path, results: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NBV_TRACKING": "off", "NBV_RESULTS": str(results),
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    p = subprocess.run([sys.executable, "-m", "nbv.stages.prepare", *args], cwd=cwd, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, (p.stdout + p.stderr)[-2000:]
    return p


def test_a_sweep_lands_in_its_presets_folder_with_a_snapshot_per_job(tmp_path):
    """A multirun's folder is results/<preset>/multirun/DATE/TIME/, named on stderr at its start
    and end; each job's folder holds Hydra's snapshot (.hydra/config.yaml, hydra.yaml,
    overrides.yaml: the job's own overrides) and no lock file; a single run writes no .hydra/."""
    import yaml

    results = tmp_path / "results"
    p = _stage(["-m", "experiment=quick", "object='025_mug'", "io.out=" + str(tmp_path / "s${seed}"),
                "tracking=false", "seed=0,1"], tmp_path, results)
    sweeps = sorted((results / "quick" / "multirun").glob("*/*"))
    assert len(sweeps) == 1, sorted(results.rglob("*"))
    sweep = sweeps[0]
    lines = [x for x in p.stderr.splitlines() if x.startswith("nbv: sweep")]
    assert len(lines) == 2 and all(f"{sweep}/" in x for x in lines), p.stderr[-2000:]
    assert "2 job folders" in lines[1]
    for job, seed in ((0, 0), (1, 1)):
        snap = sweep / str(job) / ".hydra"
        assert sorted(f.name for f in snap.iterdir()) == ["config.yaml", "hydra.yaml",
                                                          "overrides.yaml"]
        overrides = yaml.safe_load((snap / "overrides.yaml").read_text())
        assert f"seed={seed}" in overrides and "experiment=quick" in overrides
        assert yaml.safe_load((snap / "config.yaml").read_text())["seed"] == seed
        assert (tmp_path / f"s{seed}" / "info.json").is_file()
    assert not [f for f in tmp_path.rglob("*.lock")]
    # a single run: its outputs only, no .hydra/ where it runs
    _stage(["experiment=quick", "object='025_mug'", f"io.out={tmp_path / 'one'}", "tracking=false"],
           tmp_path, results)
    assert sorted(f.name for f in (tmp_path / "one").iterdir()) == ["info.json", "mesh.ply",
                                                                   "surface.npz"]
    assert not (tmp_path / ".hydra").exists() and not list(tmp_path.rglob("one/.hydra"))
