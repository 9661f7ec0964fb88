"""The ``nbv`` command: plan a next-best view from your own data, or reconstruct a mesh.

    nbv plan GRID.npz [--index I] [--visited 3,7]                 # a grid (ours, or a .npy)
    nbv plan --cloud v0.ply --sensor 0.3,0,0.2 [--cloud ... --sensor ...] [--cube x,y,z,side]
    nbv reconstruct MESH --planner nbvnet|unknown_voxels|random|... [--budget 10] [--out DIR]

Settings come from ``conf/`` (the paper preset by default, as the shipped model was trained), with
Hydra overrides after ``--set``. Without ``--model`` the network is the shipped NBV-Net
(``nbv/data/nbvnet_paper.pt``, see its model card ``nbv/data/MODEL_CARD.md``). Output: JSON
on stdout (and in ``--out``). Units: metres, object frame.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .io import NBVError, write_json

CLASSIC_PLANNERS = ("unknown_voxels", "entropy_ig")
OTHER_PLANNERS = ("random",) + CLASSIC_PLANNERS


def compose_cfg(preset: str, overrides: list[str]):
    from hydra import compose, initialize_config_dir

    from .app import CONF_DIR

    try:
        with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
            return compose("config", overrides=[f"experiment={preset}", *overrides])
    except Exception as e:      # Hydra's override and missing-key errors
        raise NBVError(f"--set {' '.join(overrides)}: {type(e).__name__}: {e}") from e


def floats(text: str, n: int, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (n,) or not np.isfinite(v).all():
        raise NBVError(f"{what} {text!r}: expected {n} comma-separated numbers")
    return v


def make_planner(name: str, model: str | None, cfg, spec=None, camera=None, centre=None):
    """A planner by name: a network (``nbvnet``/``voxnet``/``fc``/any conf/model name, weights from
    ``model`` or the shipped NBV-Net), ``random``, or a classic utility (needs the grid's geometry)."""
    from .app import model_names
    from .plan import SHIPPED_MODEL, SHIPPED_WEIGHTS

    if name in OTHER_PLANNERS:
        if name in CLASSIC_PLANNERS and spec is None:
            raise NBVError(f"--planner {name}: a classic utility needs the grid's geometry; give "
                           "--cube x,y,z,side (lower corner and side, metres)")

        def rays():
            from .geometry.viewsphere import class_positions, look_at
            from .planning.utilities import RayTable

            vs = cfg.viewsphere
            pos = class_positions(vs.classes, int(vs.n_classes), float(vs.radius)) + centre
            rot = np.stack([look_at(p, centre) for p in pos])
            return RayTable.build(spec, camera, pos, rot, int(cfg.eval.rays.side),
                                  float(cfg.eval.rays.step))
        from .planning import make_planners

        return make_planners([name], {}, rays, int(cfg.viewsphere.n_classes), int(cfg.eval.seed),
                             float(cfg.eval.unknown_tol), True,
                             float(cfg.eval.ig_unknown_occupancy))[0]
    if name not in model_names():
        raise NBVError(f"--planner {name!r}: unknown; choose a network ({', '.join(model_names())})"
                       f" or {', '.join(OTHER_PLANNERS)}")
    if name == "nbvnet" and model is None and SHIPPED_WEIGHTS.is_file():
        # the shipped NBV-Net in NumPy: the same scores (to float32 rounding) without importing
        # torch, which alone takes longer than the whole plan
        from .planning.numpy_net import NumpyNBVNet, NumpyNetworkPlanner

        return NumpyNetworkPlanner(NumpyNBVNet.load(SHIPPED_WEIGHTS), "nbvnet", str(SHIPPED_MODEL))
    from .planning.network import load_network

    src = model or (SHIPPED_MODEL if name == "nbvnet" else None)
    if src is None:
        raise NBVError(f"--planner {name}: no shipped model; give --model best.pt")
    net = load_network(src, name)
    if net.name != name and model is None:
        raise NBVError(f"--planner {name}: the shipped model holds {net.name}")
    return net


def cmd_plan(a) -> dict:
    from .geometry.render import Camera
    from .plan import Cube, grid_from_clouds, next_best_view, read_cloud, read_grid
    from .recon.grid import GridSpec

    cfg = compose_cfg(a.preset, a.set)
    r = int(cfg.grid.resolution)
    cube = None
    if a.cube:
        v = floats(a.cube, 4, "--cube")
        if not v[3] > 0:
            raise NBVError(f"--cube {a.cube!r}: the side must be > 0")
        cube = Cube(v[:3], float(v[3]))
    visited = [int(x) for x in a.visited.split(",")] if a.visited else []
    if bool(a.grid) == bool(a.cloud):
        raise NBVError("nbv plan: give either a grid file or --cloud FILE --sensor X,Y,Z")
    if a.grid:
        prob, rec_visited = read_grid(a.grid, a.index, r)
        # a shard's record starts with the initial view (ids >= C: not a class)
        visited = visited or [v for v in rec_visited if v < int(cfg.viewsphere.n_classes)]
        source = {"grid": str(a.grid), "index": a.index}
    else:
        if len(a.sensor or []) != len(a.cloud):
            raise NBVError(f"nbv plan: {len(a.cloud)} --cloud but {len(a.sensor or [])} --sensor; "
                           "give one sensor position per cloud")
        clouds = [read_cloud(c) for c in a.cloud]
        sensors = [floats(s, 3, "--sensor") for s in a.sensor]
        prob, cube = grid_from_clouds(clouds, sensors, cfg, cube, [f"cloud {c}" for c in a.cloud])
        source = {"clouds": [str(c) for c in a.cloud]}
    spec = camera = None
    centre = np.zeros(3)
    if cube is not None:
        g = cfg.grid
        spec = GridSpec(tuple(map(float, cube.lo)), cube.side / r, r, float(g.p_hit),
                        float(g.p_miss), float(g.p_min), float(g.p_max))
        camera, centre = Camera.from_cfg(cfg.sensor), cube.centre
    planner = make_planner(a.planner, a.model, cfg, spec, camera, centre)
    out = next_best_view(prob, planner, cfg, visited, centre, unvisited_only=not a.allow_repeat)
    out["input"] = source
    if cube is not None:
        out["cube"] = {"lower_corner_m": np.round(cube.lo, 6).tolist(), "side_m": round(cube.side, 6)}
    return out


def cmd_reconstruct(a) -> dict:
    from tqdm import tqdm

    from .figures import grid_panel, plt, save
    from .geometry.mesh import load_mesh, sample_surface
    from .recon.episode import World, run_episode
    from .shards import dequantise

    from .app import model_names

    known = (*model_names(), *OTHER_PLANNERS, "oracle", "oracle_free")
    if a.planner not in known:
        raise NBVError(f"--planner {a.planner!r}: unknown; choose one of {', '.join(known)}")
    if a.budget < 1 or a.episodes < 1:
        raise NBVError(f"--budget {a.budget} / --episodes {a.episodes}: must be >= 1")
    cfg = compose_cfg(a.preset, [f"eval.n_episodes={a.episodes}", *a.set])
    mesh_path = Path(a.mesh)
    name = mesh_path.stem
    out = Path(a.out or f"reconstruct-{name}-{a.planner}")
    mesh = load_mesh(mesh_path, watertight=False)
    W = sample_surface(mesh, float(cfg.oracle.surface_spacing), seed=int(cfg.seed))
    world = World(mesh, W, cfg, name)
    planner = make_planner(a.planner, a.model, cfg, world.spec, world.camera, np.zeros(3)) \
        if a.planner in CLASSIC_PLANNERS else None
    if planner is None and a.planner in ("oracle", "oracle_free"):
        from .planning.baselines import OraclePlanner

        planner = OraclePlanner(a.planner == "oracle")
    planner = planner or make_planner(a.planner, a.model, cfg)
    rows, eps = [], []
    for e in tqdm(range(world.n_episodes), desc=f"{name}: {a.planner}", disable=a.quiet):
        ep = run_episode(world, planner, e, a.protocol, int(a.budget), int(cfg.eval.max_steps))
        eps.append(ep)
        rows += [{"episode": e, "step": i, "view": v, "coverage": round(c, 6)}
                 for i, (v, c) in enumerate(zip(ep.views, ep.coverage))]
    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(rows)
    df.to_csv(out / "coverage.csv", index=False)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for e, g in df.groupby("episode"):
        ax.plot(g.step, 100 * g.coverage, "-o", ms=3, lw=1, label=f"episode {e}")
    ax.set(title=f"{name}: {a.planner}, {a.protocol} protocol", ylim=(0, 100),
           xlabel="next-best views after the initial view", ylabel="coverage of the observable "
           "surface (%)" if cfg.eval.reference == "observable" else "coverage (%)")
    ax.grid(alpha=0.3)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.legend(fontsize=7, loc="lower right")
    save(fig, out / "coverage.png")
    g0 = eps[0].grids
    grid_panel([dequantise(g) for g in g0],
               [f"view {v} ({100 * c:.1f} %)" if v >= 0 else f"initial ({100 * c:.1f} %)"
                for v, c in zip(eps[0].views, eps[0].coverage)], out / "grids.png")
    np.savez_compressed(out / "grids.npz", grids=np.stack(g0))
    summary = {"mesh": str(mesh_path), "planner": planner.name, "protocol": a.protocol,
               "episodes": world.n_episodes, "final_coverage": [round(e.final_coverage, 6) for e in eps],
               "mean_final_coverage": round(float(np.mean([e.final_coverage for e in eps])), 6),
               "views": [e.views for e in eps], "out": str(out)}
    write_json(out / "summary.json", summary)
    return summary


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="nbv", description="Plan a next-best view from your own "
                                 "data (a grid or point clouds), or reconstruct a mesh in simulation.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--planner", default="nbvnet",
                        help="a network (conf/model/ name), random, unknown_voxels or entropy_ig")
    common.add_argument("--model", help="checkpoint (best.pt) or MLflow model URI of the network")
    common.add_argument("--preset", default="paper", help="conf/experiment/ preset (paper)")
    common.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="Hydra overrides of the settings, e.g. viewsphere.radius=0.5")
    common.add_argument("--out", help="also write the result here (plan: a JSON file; "
                                      "reconstruct: a folder)")
    p = sub.add_parser("plan", parents=[common], help="the next-best view for a grid or clouds")
    p.add_argument("grid", nargs="?", help="grid: .npz (ours: shard / evaluation grids) or .npy")
    p.add_argument("--index", type=int, default=0, help="which grid of a multi-grid .npz (0)")
    p.add_argument("--cloud", action="append", help="a PLY/PCD cloud of one view (repeat, in order)")
    p.add_argument("--sensor", action="append", help="X,Y,Z: that view's sensor position (m)")
    p.add_argument("--cube", help="x,y,z,side: the grid cube's lower corner and side (metres); "
                                  "default: the clouds' extent with grid.margin")
    p.add_argument("--visited", help="comma-separated classes already taken (default: a shard's)")
    p.add_argument("--allow-repeat", action="store_true",
                   help="return the planner's own argmax even when it is a visited class")
    r = sub.add_parser("reconstruct", parents=[common],
                       help="a simulated reconstruction of one mesh with one planner")
    r.add_argument("mesh", help="OBJ/PLY/STL/OFF mesh in metres")
    r.add_argument("--budget", type=int, default=10, help="next-best views (budget protocol)")
    r.add_argument("--episodes", type=int, default=1, help="random initial poses")
    r.add_argument("--protocol", default="budget", choices=["budget", "paper"])
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    try:
        res = cmd_plan(a) if a.cmd == "plan" else cmd_reconstruct(a)
        if a.out and a.cmd == "plan":
            write_json(Path(a.out), res)
    except NBVError as e:
        print(f"nbv error: {e}", file=sys.stderr, flush=True)
        return 1
    print(json.dumps(res, indent=1 if a.cmd == "plan" else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
