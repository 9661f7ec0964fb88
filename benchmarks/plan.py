"""Benchmark of `nbv plan`: wall time of the whole command (start-up, imports, model load, one
decision) for a stored grid and for point clouds, with the shipped model.

    python benchmarks/plan.py [--runs 5] [--grid results/quick/shards/025_mug.npz]

The clouds are rendered here from a box at the paper preset's sensor (two views). The shipped
NBV-Net runs in NumPy (`nbv.planning.numpy_net`); `--model nbv/data/nbvnet.pt` forces the
PyTorch path, timed too. As this machine's floor it times a bare `python -c "import numpy"`
(interpreter and NumPy start-up, which every run pays) and, for the PyTorch path, a bare
`python -c "import torch"`. Writes benchmarks/results/plan.md (``--out``: another folder).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from record import Log, add_out, wall  # noqa: E402



def clouds(folder: Path) -> list[str]:
    import numpy as np
    import open3d as o3d

    from nbv.geometry.mesh import CleanMesh
    from nbv.geometry.render import Camera, Renderer
    from nbv.geometry.viewsphere import look_at
    from nbv.specs import plain
    from nbv.workflow import compose_preset

    m = o3d.geometry.TriangleMesh.create_box(0.12, 0.08, 0.1)
    v = np.asarray(m.vertices) - np.array([0.06, 0.04, 0.05])
    mesh = CleanMesh(v, np.asarray(m.triangles), True, 0, 0, np.zeros(3))
    cfg = compose_preset("paper", {"preset": "paper", "hydra": [], "meshes": None})
    ren = Renderer(mesh, Camera.from_config(plain(cfg.sensor)))
    args = []
    for i, p in enumerate([np.array([0.3, 0.1, 0.25]), np.array([-0.2, -0.3, 0.1])]):
        per = ren.render(p, look_at(p))
        path = folder / f"v{i}.ply"
        o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(per.points.astype(float))))
        args += ["--cloud", str(path), f"--sensor={p[0]},{p[1]},{p[2]}"]
    return args


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--grid", default="results/quick/shards/025_mug.npz",
                    help="a shard (or .npz of grids) with at least 6 grids: grid 5 is planned for")
    add_out(ap)
    a = ap.parse_args()
    log = Log()
    nbv = [sys.executable, "-m", "nbv.cli", "plan"]
    figs = {}
    figs["import_numpy_s"] = statistics.median(wall([sys.executable, "-c", "import numpy"], a.runs))
    figs["import_torch_s"] = statistics.median(wall([sys.executable, "-c", "import torch"], a.runs))
    cases = {}
    if (REPO / a.grid).exists():
        cases["grid"] = nbv + [a.grid, "--index", "5"]
        cases["grid_torch"] = cases["grid"] + ["--model", "nbv/data/nbvnet.pt"]
    else:
        log.say(f"(no {a.grid}: run the quick preset first for the grid case)")
    with tempfile.TemporaryDirectory() as d:
        cases["clouds"] = nbv + clouds(Path(d))
        for name, cmd in cases.items():
            w = wall(cmd, a.runs)
            m = statistics.median(w)
            figs[f"{name}_s"] = m
            log.say(f"nbv plan, {name:10s}: median {m:.2f} s wall over {a.runs} runs (min "
                    f"{min(w):.2f} s) = {m / figs['import_numpy_s']:.1f} x the bare `import numpy` "
                    f"({figs['import_numpy_s']:.2f} s), {m / figs['import_torch_s']:.2f} x the bare "
                    f"`import torch` ({figs['import_torch_s']:.2f} s)")
    log.say(f"written to {log.write('plan', figs, a.out)}")


if __name__ == "__main__":
    main()
