"""Odd names and a full disk (issue 33, item 6; rows A14, G2, G4, C6 of docs/faults.md), through the
real apps and Snakemake: mesh names of any script are objects; a folder name is data, escaped
for Hydra and OmegaConf (nbv.app.hydra_str) and quoted for the shell, never an expression; a
write that a full disk or a file size limit refuses ends the job with one line naming the file,
and leaves no partial file."""

from __future__ import annotations

import errno
import json
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from .dagutil import REPO, SMALL, SNAKEFILE, SNAKEMAKE, env_for, hydra_list, make_meshes


def run_smk(work: Path, meshes: Path, *args: str, config: tuple[str, ...] = (), ulimit_f: int = 0,
            timeout: float = 300) -> subprocess.CompletedProcess:
    """snakemake -s Snakefile --directory WORK ARGS --config meshes=MESHES CONFIG (under
    ``ulimit -f ULIMIT_F``, in KiB, when given)."""
    cmd = [SNAKEMAKE, "-s", SNAKEFILE, "--directory", str(work), *args, "--config",
           f"meshes={meshes}", *config]
    if ulimit_f:
        cmd = ["bash", "-c", f"ulimit -f {ulimit_f}; exec {shlex.join(cmd)}"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env=env_for(work, NBV_TRACKING="off"))


def ok(p: subprocess.CompletedProcess) -> str:
    msg = p.stdout + p.stderr
    assert p.returncode == 0, msg[-4000:]
    assert "Traceback" not in msg and "Exception" not in msg, msg[-4000:]
    return msg


def copy_meshes(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for f in src.iterdir():
        shutil.copy(f, dst / f.name)
    return dst


# ------------------------------------------------------------------ A14: names of any script

@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_non_ascii_mesh_names_are_objects(tmp_path):
    import open3d as o3d

    from nbv.app import quote_non_ascii
    from nbv.geometry.mesh import list_mesh_dir
    from nbv.folders import PRESET_RE, custom_name

    d = tmp_path / "w" / "tasses à café"
    d.mkdir(parents=True)
    box = o3d.geometry.TriangleMesh.create_box(0.1, 0.08, 0.1).compute_triangle_normals()
    assert o3d.io.write_triangle_mesh(str(d / "tasse_à_café.stl"), box)
    assert o3d.io.write_triangle_mesh(str(d / "杯子.ply"),
                                      o3d.geometry.TriangleMesh.create_sphere(0.05, resolution=20))
    assert o3d.io.write_triangle_mesh(str(d / "a b.ply"), box)        # still no object name
    said = []
    assert sorted(list_mesh_dir(d, warn=lambda f, m: said.append(f))) == ["tasse_à_café", "杯子"]
    assert said == ["a b.ply"]
    # results folders: ASCII, one per folder (accents dropped; a hash where ASCII cannot spell it)
    assert custom_name(d) == "custom-tasses_a_cafe"
    cups = {custom_name(tmp_path / n) for n in ("杯子", "茶杯", "杯子 2")}
    assert len(cups) == 3 and all(re.fullmatch(PRESET_RE, c) for c in cups), cups
    assert custom_name(tmp_path / "my meshes") == "custom-my_meshes"        # as before
    # the lists of paths the dataset jobs get: each non-ASCII item quoted, nothing else touched
    from hydra.core.override_parser.overrides_parser import OverridesParser

    shards = ["results/x/shards/杯子.npz", "results/x/shards/box0.npz"]
    arg = quote_non_ascii([f"io.shards=[{','.join(shards)}]", "io.out=results/x/dataset"])
    assert arg[1] == "io.out=results/x/dataset"
    assert OverridesParser.create().parse_override(arg[0]).value() == shards
    # a dry run plans the default folder; a run screens, prepares and renders them
    work = tmp_path / "w"
    msg = ok(run_smk(work, d, "-n"))
    assert "results/custom-tasses_a_cafe/objects/screen.json" in msg
    msg = ok(run_smk(work, d, "--cores", "1", "results/odd/objects/screen.json",
                     "results/odd/objects/tasse_à_café/info.json", "results/odd/renders/杯子.npz",
                     config=(hydra_list(SMALL), "name=odd")))
    r = work / "results" / "odd"
    assert json.loads((r / "objects" / "screen.json").read_text())["accepted"] == \
        ["tasse_à_café", "杯子"]
    assert json.loads((r / "objects" / "tasse_à_café" / "info.json").read_text())["object"] == \
        "tasse_à_café"
    assert (r / "renders" / "杯子.npz").is_file()


# ------------------------------------------------------------ G2, G4: a folder name is data

ODD = [";", "$(touch PWNED)", ",", "'", "[", "]", "=", " ", '"', "\\", "${oc.env:HOME}", "${",
       "a,b=[c]", "x'\\", "#", "%", "\t"]


@pytest.mark.parametrize("odd", ODD)
def test_odd_folder_name_composes_literally(tmp_path, odd):
    """The workflow's overrides of a folder of meshes read back the folder's own path."""
    from hydra import compose, initialize_config_dir

    from nbv.app import CONF_DIR
    from nbv.folders import custom_name, hydra_overrides

    folder = tmp_path / f"m{odd}x"
    config = {"meshes": str(folder), "hydra": [], "settings": "quick"}
    ov = hydra_overrides(custom_name(folder), config, "data")
    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        cfg = compose("config", overrides=ov)
    assert cfg.objects.dir == str(folder.resolve())
    assert re.fullmatch(r"custom-[A-Za-z0-9_-]+", cfg.preset)


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_odd_folder_name_plans_and_runs(tmp_path):
    """G2: `;`, `$(…)`, `,`, `'`, `[`, `]`, `=`, space and `"` in the folder's name: the DAG is
    planned and the screening job reads the folder (nothing is run by the shell)."""
    from nbv.folders import custom_name

    work = tmp_path / "w"
    d = make_meshes(work / """a;b $(touch PWNED),c'd[e]f=g "h" i""", 2)
    msg = ok(run_smk(work, d, "-n"))
    assert f"results/{custom_name(d)}/objects/screen.json" in msg
    ok(run_smk(work, d, "--cores", "1", "results/odd/objects/screen.json", config=("name=odd",)))
    s = json.loads((work / "results" / "odd" / "objects" / "screen.json").read_text())
    assert s["folder"] == str(d) and s["accepted"] == ["ball1", "box0"]
    assert not list(tmp_path.rglob("PWNED")) and not (REPO / "PWNED").exists()


@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_interpolation_in_folder_name_is_read_literally(tmp_path):
    """G4: a folder named `i${oc.env:HOME}` reaches the screening app as that text (no HOME)."""
    work = tmp_path / "w"
    d = make_meshes(work / "i${oc.env:HOME}", 2)
    ok(run_smk(work, d, "--cores", "1", "results/odd/objects/screen.json", config=("name=odd",)))
    s = json.loads((work / "results" / "odd" / "objects" / "screen.json").read_text())
    assert s["folder"] == str(d) and s["folder"].endswith("/i${oc.env:HOME}")
    assert s["accepted"] == ["ball1", "box0"]


def test_hydra_str_reads_back_or_refuses():
    """Object names keep their `object='NAME'` form (no job reruns for them); plain paths stay
    unquoted; anything else is quoted so that it reads back as itself."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    from nbv.folders import hydra_str

    assert hydra_str("025_mug", quoted=True) == "'025_mug'"
    assert hydra_str("/data/my meshes") == "/data/my meshes"           # Hydra reads it so already
    parser = OverridesParser.create()
    for s in ["杯子", "/x/i${oc.env:HOME}", "/x/\\${a}", "/x/a\\", "it's", 'say "hi"', "a,b", "[x]",
              "a=b", "${", "\\\\${x}", "nan", "true", "1e3", " lead", "trail "]:
        v = parser.parse_override(f"k={hydra_str(s)}").value()
        assert OmegaConf.create({"k": v}).k == s, s


# -------------------------------------------------------------------- C6: a full disk

@pytest.mark.slow      # kept out of the default run for its time (docs/testing.md)
def test_full_disk_names_the_path_and_leaves_no_partial_file(tmp_path):
    """Under `ulimit -f 24` (24 KiB) the prepare job's surface sample cannot be written: its log
    ends in one line naming the file, no traceback, and no partial file is left."""
    work = tmp_path / "w"
    d = make_meshes(work / "meshes", 1)
    p = run_smk(work, d, "--cores", "1", "results/odd/objects/box0/info.json",
                config=("name=odd",), ulimit_f=24)
    assert p.returncode != 0
    log = (work / "results" / "odd" / "logs" / "prepare" / "box0.log").read_text()
    last = log.strip().splitlines()[-1]
    assert re.fullmatch(r"nbv error: writing \S*results/odd/objects/box0/surface\.npz: file too "
                        r"large .*", last), log
    assert "Traceback" not in log, log
    left = [str(f) for f in (work / "results" / "odd" / "objects").rglob("*") if f.is_file()]
    assert not left, left                  # no temporary file; the failed job's outputs removed


def test_no_room_errors_name_the_file(tmp_path, capsys):
    """ENOSPC and EDQUOT as EFBIG; torch's RuntimeError around the OSError too; the stage runner
    names the file of a write outside nbv.io's atomic writers."""
    from omegaconf import OmegaConf

    from nbv.app import clean_errors
    from nbv.io import NBVError, atomic_path

    out = tmp_path / "x.npz"
    for code, what in [(errno.ENOSPC, "no space left on device"),
                       (errno.EDQUOT, "disk quota exceeded")]:
        with pytest.raises(NBVError, match=f"writing {re.escape(str(out))}: {what}"):
            with atomic_path(out) as tmp:
                tmp.write_bytes(b"half")
                raise OSError(code, "refused")
        assert not list(tmp_path.iterdir())
    with pytest.raises(NBVError, match="x.pt: file too large"):
        with atomic_path(tmp_path / "x.pt") as tmp, open(tmp, "wb") as f:
            try:
                raise OSError(errno.EFBIG, "File too large")
            except OSError:
                raise RuntimeError("[enforce fail at inline_container.cc] unexpected pos")
    assert not list(tmp_path.iterdir())

    @clean_errors
    def job(cfg):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "journal.json"))

    with pytest.raises(SystemExit):
        job(OmegaConf.create({"io": {"out": "o"}}))
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"nbv error: writing {tmp_path / 'journal.json'}: no space left on device"]
