"""Stage ``screen_meshes`` (a user's folder of meshes only): which meshes of the folder can be
objects, and why the others cannot, before any of them is prepared.

    python -m nbv.stages.screen objects=dir objects.dir=/path/to/meshes io.out=results/custom-x/objects/screen.json

Every mesh goes through the checks of ``prepare`` (:func:`nbv.geometry.mesh.load_mesh` with
``objects.scale``, :func:`nbv.geometry.mesh.check_fits_viewsphere`); files that cannot be objects
(a dangling link, a name with shell characters) are listed too. ``screen.json``:
``{"schema": "nbv-screen/1", "folder", "accepted": [names], "refused": {name: reason}}``. The
workflow prepares, renders and labels only the accepted meshes, so one bad mesh cannot block the
dataset of the others, and the dataset summary names the refused ones. No accepted mesh at all is
an error.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from .. import tracking
from ..app import clean_errors, hydra_app, need, to_dict
from ..checks import check_data_config, check_objects
from ..geometry.mesh import check_fits_viewsphere, list_mesh_dir, load_mesh
from ..io import NBVError, write_json


def screen_folder(cfg: DictConfig) -> dict:
    """The screening of ``objects.dir`` under ``cfg`` (no file written)."""
    folder = Path(need(cfg, "objects.dir"))
    skipped: dict[str, str] = {}
    meshes = list_mesh_dir(folder, warn=skipped.__setitem__)
    scale = cfg.objects.get("scale")
    accepted, refused = [], {}
    for name, path in sorted(meshes.items()):
        try:
            mesh = load_mesh(path, scale=scale,
                             auto_extent=float(cfg.objects.get("auto_extent") or 0.166),
                             watertight=False)
            check_fits_viewsphere(mesh, path, float(cfg.viewsphere.radius),
                                  float(cfg.viewsphere.min_clearance), scale)
            accepted.append(name)
        except NBVError as e:
            refused[name] = str(e)
    refused.update(skipped)          # keyed by file name: they have no valid object name
    return {"schema": "nbv-screen/1", "folder": str(folder.resolve()), "scale": scale,
            "accepted": accepted, "refused": refused}


@clean_errors
def run(cfg: DictConfig) -> dict:
    out = Path(need(cfg, "io.out"))
    check_objects(cfg)
    check_data_config(cfg)
    with tracking.job_run("screen", cfg.preset, to_dict(cfg), enabled=cfg.tracking) as run_:
        s = screen_folder(cfg)
        for name, why in s["refused"].items():
            print(f"nbv warning: refused {name}: {why}", flush=True)
        if not s["accepted"]:
            raise NBVError(f"meshes={s['folder']}: no mesh can be an object; "
                           + "; ".join(f"{n}: {w}" for n, w in s["refused"].items()))
        write_json(out, s)
        if run_:
            run_.metrics({"accepted": len(s["accepted"]), "refused": len(s["refused"])})
            run_.artifact(out)
    return s


@hydra_app
def main(cfg: DictConfig) -> None:
    s = run(cfg)
    print(f"screened {len(s['accepted']) + len(s['refused'])} meshes: {len(s['accepted'])} "
          f"accepted, {len(s['refused'])} refused")


if __name__ == "__main__":
    main()
