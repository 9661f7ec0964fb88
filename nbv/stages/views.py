"""Stage ``render_views``: render an object's view sphere once into its render cache.

``python -m nbv.stages.views object=NAME io.mesh=.../mesh.ply io.out=results/<preset>/renders/NAME.npz``
(the file format: :mod:`nbv.recon.renders`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from .. import tracking
from ..app import Timer, clean_errors, hydra_app, need, to_dict
from ..geometry.mesh import load_mesh
from ..checks import check_data_config
from ..io import save_npz
from ..recon.renders import RenderSpec, render_object
from ..specs import plain


@clean_errors
def run(cfg: DictConfig) -> dict:
    name = need(cfg, "object")
    mesh_path = Path(need(cfg, "io.mesh"))
    out = Path(need(cfg, "io.out"))
    check_data_config(cfg)
    t = Timer()
    with tracking.job_run("render", cfg.preset, to_dict(cfg), {"object": name},
                          enabled=cfg.tracking, journal=True) as run_:
        with t("load"):
            mesh = load_mesh(mesh_path, watertight=False)
        spec = RenderSpec.from_config(plain(cfg))
        arrays, dropped = render_object(mesh, spec, name, timer=t)
        with t("write"):
            save_npz(out, **arrays)
        n_pts = np.diff(arrays["offsets"])
        summary = {"views": int(len(arrays["positions"])), "dropped_initial_views": dropped,
                   "points_per_view_mean": float(n_pts.mean()), "points_total": int(n_pts.sum()),
                   **{f"seconds_{k}": v for k, v in t.seconds.items()}}
        if run_:
            run_.metrics(summary)
            run_.file_ref("renders", out)
    return summary


@hydra_app
def main(cfg: DictConfig) -> None:
    s = run(cfg)
    print(f"rendered {cfg.object}: {s['views']} views, {s['points_per_view_mean']:.0f} points/view, "
          f"raycast {s['seconds_raycast']:.2f}s, grid {s['seconds_grid_codes']:.2f}s")


if __name__ == "__main__":
    main()
