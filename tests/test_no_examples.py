"""Case A8 (docs/faults.md): an object whose oracle labels no example does not block the others.
Its label job writes a valid shard of 0 examples whose sidecar says why; the dataset index and
summary are built from the other shards and name it under the refused meshes; the training
never sees it; every object empty is one error naming them."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from nbv.io import save_npz

from .conftest import box_mesh, make_cfg
from .dagutil import SMALL, env_for, make_meshes, smk_cmd
from .test_edges import sphere

NONE = "the oracle labelled no example"


def _label(root: Path, name: str, *extra: str) -> Path:
    from nbv.stages import label

    out = root / "shards" / f"{name}.npz"
    label.run(make_cfg(*SMALL, f"object={name}", f"io.renders={root / 'box.npz'}",
                       f"io.surface={root / 'surface.npz'}", f"io.out={out}", *extra))
    return out


def test_a_zero_example_shard_records_why_and_the_dataset_leaves_it_out(tmp_path, capsys):
    """The label stage on one small box, once as it is and once under oracle.min_keypoints=1000
    (no candidate passes): the second shard holds 0 examples and its reason; the index, the
    summary and the training's dataset hold the first alone and name the second."""
    from nbv.geometry.mesh import sample_surface
    from nbv.learn.dataset import NBVDataset
    from nbv.recon.renders import RenderSpec, render_object
    from nbv.specs import plain
    from nbv.shards import read_shard
    from nbv.stages import index, summarize

    mesh = box_mesh((0.12, 0.08, 0.1))
    arrays, _ = render_object(mesh, RenderSpec.from_config(plain(make_cfg(*SMALL))), "box",
                              progress=False)
    save_npz(tmp_path / "box.npz", **arrays)
    save_npz(tmp_path / "surface.npz", points=sample_surface(mesh, 0.003, seed=0))
    good = _label(tmp_path, "box")
    empty = _label(tmp_path, "flat", "oracle.min_keypoints=1000")
    assert f"object flat: {NONE}" in capsys.readouterr().err

    side = json.loads(empty.with_suffix(".json").read_text())
    assert side["n_examples"] == 0 and NONE in side["reason"] and "min_keypoints=1000" in side["reason"]
    assert "reason" not in json.loads(good.with_suffix(".json").read_text())
    s = read_shard(empty, resolution=32)              # valid: checksum, schema, shapes
    assert s.n == 0 and s.grids.shape == (0, 32, 32, 32) and s.fields["class_gain"].shape == (0, 14)

    ds_dir = tmp_path / "dataset"
    shards = f"io.shards=[{good},{empty}]"
    idx = index.run(make_cfg(*SMALL, shards, f"io.out={ds_dir}"))
    assert [r["object"] for r in idx["shards"]] == ["box"]
    assert idx["n_examples"] == read_shard(good).n > 0
    assert list(idx["refused_meshes"]) == ["flat"] and NONE in idx["refused_meshes"]["flat"]
    assert json.loads((ds_dir / "index.json").read_text()) == idx

    summarize.run(make_cfg(*SMALL, shards, f"io.out={ds_dir}"))
    text = (ds_dir / "summary.md").read_text()
    refused = text.split("## Refused meshes", 1)[1]
    assert f"- `flat`: {NONE}" in refused and "box" not in refused
    per_object = (ds_dir / "examples_per_object.csv").read_text()
    assert "flat" not in per_object and "box" in per_object

    ds = NBVDataset(ds_dir / "index.json")
    assert len(ds) == idx["n_examples"] and set(ds.objects) == {"box"}
    assert len(NBVDataset([good, empty])) == len(ds)     # a list with the empty shard: the same

    # every object empty: one error naming each with its reason, no index written
    with pytest.raises(SystemExit):
        index.run(make_cfg(*SMALL, f"io.shards=[{empty}]", f"io.out={tmp_path / 'none'}"))
    err = capsys.readouterr().err
    assert "nbv error: no dataset: none of the 1 objects yields an example; flat: " + NONE in err
    assert not (tmp_path / "none" / "index.json").exists()


@pytest.mark.slow      # a real data DAG (~20-40 s); the library test above covers the stages
def test_a_mesh_that_yields_no_example_does_not_block_the_folder(tmp_path):
    """Through Snakemake (data targets only): a 0.35 m ball passes the screening, and no
    candidate of it keeps thresh_overlap; beside two good meshes, the dataset holds the two and
    names the ball with its reason."""
    work = tmp_path / "w"
    meshes = make_meshes(work / "meshes", 2)
    sphere(meshes / "big.ply", 0.35)
    folder = work / "results" / "a8"
    p = subprocess.run(smk_cmd(work, "results/a8/dataset/index.json", "results/a8/dataset/summary.md",
                               overrides=SMALL, config=("name=a8",)),
                       capture_output=True, text=True, env=env_for(work, NBV_TRACKING="off"),
                       timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    assert "big" in json.loads((folder / "objects" / "screen.json").read_text())["accepted"]
    side = json.loads((folder / "shards" / "big.json").read_text())
    assert side["n_examples"] == 0 and NONE in side["reason"]
    idx = json.loads((folder / "dataset" / "index.json").read_text())
    assert sorted(s["object"] for s in idx["shards"]) == ["ball1", "box0"]
    assert list(idx["refused_meshes"]) == ["big"] and NONE in idx["refused_meshes"]["big"]
    assert "thresh_overlap" in idx["refused_meshes"]["big"]
    summary = (folder / "dataset" / "summary.md").read_text()
    assert f"- `big`: {NONE}" in summary.split("## Refused meshes", 1)[1]
