"""The ``nbv`` command: plan a next-best view from your own data, or reconstruct a mesh.

    nbv plan GRID.npz [--index I] [--visited 3,7]                 # a grid (ours, or a .npy)
    nbv plan --cloud v0.ply --sensor 0.3,0,0.2 [--cloud ... --sensor ...] [--cube x,y,z,side]
    nbv reconstruct MESH --planner nbvnet|unknown_voxels|random|... [--budget 10] [--out DIR]
    nbv --version                                                 # also: python -m nbv ...

Settings come from ``conf/`` (the paper preset by default, as the shipped model was trained; an
installed wheel's copy, ``nbv/conf``, outside a checkout), one Hydra override per ``--set
KEY=VALUE`` (repeat it). Without ``--model`` the network is the shipped NBV-Net (its arrays
``nbv/data/nbvnet.npz`` run in NumPy; ``nbv/data/nbvnet.pt``, see its model card
``nbv/data/MODEL_CARD.md``); with it, the network its checkpoint records (``--planner``, if
given, must name that network). Output: JSON on stdout (and in ``--out``): a network's raw
outputs as ``logits`` (an ensemble's ``mean_log_softmax``) with their softmax
``probabilities``, and the weights file that ran as ``source``. Units: metres, object frame.
A closed stdout (``nbv plan ... | head -c 10``) ends the command quietly (exit 141, as SIGPIPE).

Every option and input is checked before any work and before anything is written: a bad one ends
the command with one ``nbv error:`` line naming it and what is wrong (exit 1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from .io import NBVError, write_json

CLASSIC_PLANNERS = ("unknown_voxels", "entropy_ig")
OTHER_PLANNERS = ("random",) + CLASSIC_PLANNERS


def compose_cfg(preset: str, overrides: list[str]):
    """The settings of ``preset`` with the ``--set`` overrides: without any, the saved
    composition when it is of these configs (:mod:`nbv.composed`: no Hydra import or compose),
    else Hydra's."""
    if not overrides:
        from .composed import load

        cfg = load(preset)
        if cfg is not None:
            return cfg
    from hydra import compose, initialize_config_dir

    from .app import CONF_DIR

    try:
        with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
            return compose("config", overrides=[f"experiment={preset}", *overrides])
    except Exception as e:      # Hydra's override, type (nbv/schema.py) and missing-key errors
        from .schema import composition_error

        raise NBVError(f"--set {' '.join(overrides)}: {type(e).__name__}: "
                       f"{composition_error(e)}") from e


def floats(text: str, n: int, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (n,) or not np.isfinite(v).all():
        raise NBVError(f"{what} {text!r}: expected {n} comma-separated numbers")
    return v


def check_settings(cfg, overrides: list[str], eval_too: bool = False) -> None:
    """The checks the stages run on the composed settings (:mod:`nbv.checks`: sensor, view
    sphere, grid, oracle; with ``eval_too`` the evaluation's), before any work: a bad value set
    with ``--set`` is named as that option (``--set viewsphere.radius=-1: ...``)."""
    from .checks import check_data_config, check_eval_config

    try:
        check_data_config(cfg)
        if eval_too:
            check_eval_config(cfg)
    except NBVError as e:
        msg = str(e)
        key = msg.split("=", 1)[0].split(":", 1)[0]
        given = [o.lstrip("+~").split("=", 1)[0] for o in overrides]
        if any(g == key or g.startswith(key + ".") for g in given):
            msg = f"--set {msg}"
        raise NBVError(msg) from None


def check_out(out: str | None, kind: str) -> None:
    """``--out`` before any work: plan writes a JSON file there (not an existing folder),
    reconstruct a folder (not an existing file); the nearest existing folder above it must be a
    writable folder (the missing ones are made)."""
    if out is None:
        return
    p = Path(out)
    if kind == "file" and p.is_dir():
        raise NBVError(f"--out {out}: is a folder; nbv plan writes one JSON file there (give a "
                       f"file name, e.g. {p / 'plan.json'})")
    if kind == "folder" and p.exists() and not p.is_dir():
        raise NBVError(f"--out {out}: is an existing file; nbv reconstruct writes a folder there "
                       "(give a new or an existing folder)")
    q = p.absolute().parent
    while not q.exists() and q != q.parent:
        q = q.parent
    if not q.is_dir():
        raise NBVError(f"--out {out}: {q} is a file, not a folder")
    if not os.access(q, os.W_OK | os.X_OK):
        raise NBVError(f"--out {out}: the folder {q} is not writable")


def parse_visited(text: str | None, n: int) -> list[int]:
    """``--visited 3,7``: class indices in 0..n-1 ([] when not given)."""
    if not text:
        return []
    try:
        v = [int(x) for x in text.split(",")]
    except ValueError:
        raise NBVError(f"--visited {text!r}: expected comma-separated class indices in "
                       f"0..{n - 1} (the view sphere's classes)") from None
    bad = [c for c in v if not 0 <= c < n]
    if bad:
        raise NBVError(f"--visited {text!r}: classes {bad} are not in 0..{n - 1} (expected "
                       "comma-separated class indices of the view sphere)")
    return v


def check_not_all_visited(visited: list[int], n: int, allow_repeat: bool, where: str) -> None:
    """Without ``--allow-repeat`` a plan takes an unvisited class: with every class visited
    there is none, which is refused rather than answered with a visited one."""
    if not allow_repeat and len(set(visited)) >= n:
        raise NBVError(f"{where}: every class 0..{n - 1} is already visited, so there is no "
                       "unvisited view to plan; give --allow-repeat to take the planner's best "
                       "view even though it was visited (or a shorter --visited)")


def check_not_an_override(path: str | None, what: str) -> None:
    """A positional that is a ``KEY=VALUE`` and no file: a second setting after one ``--set``."""
    if path and "=" in path and not Path(path).exists():
        raise NBVError(f"{what} {path!r}: no such file; it looks like a setting: give each one "
                       f"its own --set (--set {path})")


def version() -> str:
    """The installed package's version (its metadata), else ``nbv.__version__``."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("nbv")
    except PackageNotFoundError:
        from . import __version__

        return __version__


class VersionAction(argparse.Action):
    """``--version``: ``nbv <version>`` on stdout, looked up only when asked (a plan's start
    does not pay for the metadata scan)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="print the installed version and exit"):
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"nbv {version()}", flush=True)
        parser.exit()


def check_planner(name: str | None, model: str | None, extra: tuple[str, ...] = ()) -> None:
    """``--planner`` / ``--model`` before any work: a known planner, and a model only for a
    network (whether the checkpoint holds that network is checked when it loads)."""
    from .networks import model_names      # (not nbv.app's: it imports Hydra)

    nets = model_names()
    if name is not None and name not in (*nets, *OTHER_PLANNERS, *extra):
        raise NBVError(f"--planner {name!r}: unknown; choose a network ({', '.join(nets)}) or "
                       f"{', '.join((*OTHER_PLANNERS, *extra))}")
    if model is not None and name is not None and name not in nets:
        raise NBVError(f"--planner {name} --model {model}: {name} is not a network and takes no "
                       "model; drop --model, or name the checkpoint's network (or leave "
                       "--planner out)")


def make_planner(name: str | None, model: str | None, cfg, spec=None, camera=None, centre=None):
    """A planner by name: a network (``nbvnet``/``voxnet``/``fc``/any conf/model name, weights from
    ``model`` or the shipped NBV-Net), ``random``, or a classic utility (needs the grid's geometry).
    ``name`` None: the network the checkpoint ``model`` records (NBV-Net without one); a name
    the checkpoint contradicts is refused, naming both."""
    from .networks import SHIPPED_MODEL, SHIPPED_WEIGHTS

    check_planner(name, model)
    if name is None and model is None:
        name = "nbvnet"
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
        from .planning import PlannerSpec, make_planners

        pspec = PlannerSpec((name,), int(cfg.viewsphere.n_classes), seed=int(cfg.eval.seed),
                            unknown_tol=float(cfg.eval.unknown_tol),
                            ig_unknown_occupancy=float(cfg.eval.ig_unknown_occupancy))
        return make_planners(pspec, rays)[0]
    if name == "nbvnet" and model is None and SHIPPED_WEIGHTS.is_file():
        # the shipped NBV-Net in NumPy: the same scores (to float32 rounding) without importing
        # torch, which alone takes longer than the whole plan
        from .planning.numpy_net import NumpyNBVNet, NumpyNetworkPlanner

        # (the file that runs is the .npz: the answer's "source" names it)
        return NumpyNetworkPlanner(NumpyNBVNet.load(SHIPPED_WEIGHTS), "nbvnet",
                                   str(SHIPPED_WEIGHTS))
    from .planning.network import load_network, recorded_names

    src = model or (SHIPPED_MODEL if name == "nbvnet" else None)
    if src is None:
        raise NBVError(f"--planner {name}: no shipped model; give --model best.pt")
    net = load_network(src, name)
    held = recorded_names(net)
    if name is not None and held - {name}:
        holds = ", ".join(sorted(held))
        if model is None:
            raise NBVError(f"--planner {name}: the shipped model holds {holds}")
        if len(held) > 1:
            raise NBVError(f"--planner {name} and --model {model} disagree: the checkpoints hold "
                           f"{holds} (their model_name); give checkpoints of {name} only")
        raise NBVError(f"--planner {name} and --model {model} disagree: the checkpoint holds "
                       f"{holds} (its model_name); give --planner {holds}, or leave --planner out")
    if name is None and len(held) == 1:
        net.name = held.pop()
    return net


def cmd_plan(a) -> dict:
    from .geometry.render import Camera
    from .geometry.viewsphere import ViewSphereSpec
    from .planning.user_data import (Cube, classes_at, grid_from_clouds, next_best_view,
                                     read_cloud, read_grid)
    from .recon.grid import GridSettings, GridSpec
    from .specs import plain

    # every option is checked before any work (and nothing is written before the result)
    check_planner(a.planner, a.model)
    check_not_an_override(a.grid, "grid")
    cfg = compose_cfg(a.preset, a.set)
    check_settings(cfg, a.set)
    check_out(a.out, "file")
    grid, camera = GridSettings.from_config(plain(cfg.grid)), Camera.from_config(plain(cfg.sensor))
    views = ViewSphereSpec.from_config(plain(cfg.viewsphere))
    r = int(grid.resolution)
    cube = None
    if a.cube:
        v = floats(a.cube, 4, "--cube")
        if not v[3] > 0:
            raise NBVError(f"--cube {a.cube!r}: the side must be > 0")
        cube = Cube(v[:3], float(v[3]))
    if a.at_class is not None and not a.at_class > 0:
        raise NBVError(f"--at-class {a.at_class:g}: expected a distance > 0 (metres)")
    n = int(cfg.viewsphere.n_classes)
    visited = parse_visited(a.visited, n)
    check_not_all_visited(visited, n, a.allow_repeat, f"--visited {a.visited}")
    if bool(a.grid) == bool(a.cloud):
        raise NBVError("nbv plan: give either a grid file or --cloud FILE --sensor X,Y,Z")
    if a.cloud and len(a.sensor or []) != len(a.cloud):
        raise NBVError(f"nbv plan: {len(a.cloud)} --cloud but {len(a.sensor or [])} --sensor; "
                       "give one sensor position per cloud")
    sensors = [floats(s, 3, "--sensor") for s in a.sensor or []]
    # a network needs no geometry: made (its checkpoint checked) before the data are read
    planner = None if a.planner in CLASSIC_PLANNERS else make_planner(a.planner, a.model, cfg)
    if a.grid:
        prob, rec_visited = read_grid(a.grid, a.index, r)
        # a shard's record starts with the initial view (ids >= C: not a class)
        if not visited:
            visited = [v for v in rec_visited if v < n]
            check_not_all_visited(visited, n, a.allow_repeat,
                                  f"{a.grid} (grid {a.index}: the views its record took)")
        source = {"grid": str(a.grid), "index": a.index}
    else:
        clouds = [read_cloud(c) for c in a.cloud]
        names = [f"--cloud {c} --sensor {s}" for c, s in zip(a.cloud, a.sensor)]
        prob, cube = grid_from_clouds(clouds, sensors, grid, camera, cube, names)
        source = {"clouds": [str(c) for c in a.cloud]}
    spec = None
    centre = np.zeros(3)
    if cube is not None:
        g = grid
        spec = GridSpec(tuple(map(float, cube.lo)), cube.side / r, r, float(g.p_hit),
                        float(g.p_miss), float(g.p_min), float(g.p_max))
        centre = cube.centre
    if a.cloud:
        # a sensor at a class of the view sphere (around the cube's centre) took that view
        at = classes_at(sensors, views, centre, a.at_class)
        source["sensor_classes"] = at
        visited = list(dict.fromkeys(visited + [c for c in at if c is not None]))
        check_not_all_visited(visited, n, a.allow_repeat,
                              "--sensor (the classes the clouds' sensors stood at)")
    if planner is None:
        planner = make_planner(a.planner, a.model, cfg, spec, camera, centre)
    out = next_best_view(prob, planner, views, visited, centre, unvisited_only=not a.allow_repeat)
    out["input"] = source
    if cube is not None:
        out["cube"] = {"lower_corner_m": np.round(cube.lo, 6).tolist(), "side_m": round(cube.side, 6)}
    return out


def cmd_reconstruct(a) -> dict:
    # every option is checked before any work (and nothing is written before the result)
    oracles = ("oracle", "oracle_free")
    check_planner(a.planner, a.model, oracles)
    check_not_an_override(a.mesh, "mesh")
    if a.budget < 1 or a.episodes < 1:
        raise NBVError(f"--budget {a.budget} / --episodes {a.episodes}: must be >= 1")
    cfg = compose_cfg(a.preset, [f"eval.n_episodes={a.episodes}", *a.set])
    check_settings(cfg, a.set, eval_too=True)
    check_out(a.out, "folder")
    mesh_path = Path(a.mesh)
    name = mesh_path.stem
    if a.planner in oracles:
        from .planning.baselines import OraclePlanner

        planner = OraclePlanner(a.planner == "oracle")
    elif a.planner not in CLASSIC_PLANNERS:       # a network or random: no geometry needed
        planner = make_planner(a.planner, a.model, cfg)
    else:
        planner = None
    pname = planner.name if planner is not None else a.planner
    out = Path(a.out or f"reconstruct-{name}-{pname}")
    check_out(str(out), "folder")
    from tqdm import tqdm

    from .figures import grid_panel, plt, save
    from .geometry.mesh import load_mesh, sample_surface
    from .recon.episode import Protocol, World, WorldSpec, run_episode
    from .shards import dequantise
    from .specs import plain

    mesh = load_mesh(mesh_path, watertight=False)
    W = sample_surface(mesh, float(cfg.oracle.surface_spacing), seed=int(cfg.seed))
    world = World(mesh, W, WorldSpec.from_config(plain(cfg)), name)
    if planner is None:
        planner = make_planner(a.planner, a.model, cfg, world.spec, world.camera, np.zeros(3))
    rows, eps = [], []
    for e in tqdm(range(world.n_episodes), desc=f"{name}: {planner.name}", disable=a.quiet):
        ep = run_episode(world, planner, e,
                         Protocol(a.protocol, int(a.budget), int(cfg.eval.max_steps)))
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
    ax.set(title=f"{name}: {planner.name}, {a.protocol} protocol", ylim=(0, 100),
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
    ap.add_argument("--version", action=VersionAction)
    sub = ap.add_subparsers(dest="cmd", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--planner", help="a network (conf/model/ name), random, unknown_voxels or "
                        "entropy_ig (default: the network --model holds; without it nbvnet)")
    common.add_argument("--model", help="checkpoint (best.pt) or MLflow model URI of the network "
                        "(its recorded network must be --planner's)")
    common.add_argument("--preset", default="paper", help="conf/experiment/ preset (paper)")
    common.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a Hydra override of the settings, e.g. viewsphere.radius=0.5 "
                             "(one per --set; repeat it)")
    common.add_argument("--out", help="also write the result here (plan: a JSON file; "
                                      "reconstruct: a folder)")
    p = sub.add_parser("plan", parents=[common], help="the next-best view for a grid or clouds")
    p.add_argument("grid", nargs="?", help="grid: .npz (ours: shard / evaluation grids) or .npy")
    p.add_argument("--index", type=int, default=0, help="which grid of a multi-grid .npz (0)")
    p.add_argument("--cloud", action="append", help="a PLY/PCD cloud of one view (repeat, in order)")
    p.add_argument("--sensor", action="append", help="X,Y,Z: that view's sensor position (m)")
    p.add_argument("--cube", help="x,y,z,side: the grid cube's lower corner and side (metres); "
                                  "default: the clouds' extent with grid.margin")
    p.add_argument("--visited", help="comma-separated classes already taken (default: a shard's; "
                                     "with clouds, also the classes their sensors stood at)")
    p.add_argument("--at-class", type=float, metavar="M",
                   help="a cloud's sensor within M metres of a class's position on the view "
                        "sphere took that class: it counts as visited (default: a twentieth of "
                        "viewsphere.radius, 2 cm at 0.4 m)")
    p.add_argument("--allow-repeat", action="store_true",
                   help="return the planner's own argmax even when it is a visited class (without "
                        "it, a plan with every class visited is refused)")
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
            try:
                write_json(Path(a.out), res)
            except OSError as e:
                raise NBVError(f"--out {a.out}: cannot be written ({e.strerror or e})") from None
    except NBVError as e:
        print(f"nbv error: {e}", file=sys.stderr, flush=True)
        return 1
    return emit(json.dumps(res, indent=1 if a.cmd == "plan" else None))


def emit(text: str) -> int:
    """``text`` on stdout; a reader that closed the pipe (``| head``) ends the command quietly
    with 141 (128 + SIGPIPE, what a shell reports for a command the signal ended), no traceback
    and no "Exception ignored" at exit."""
    try:
        print(text)
        sys.stdout.flush()
    except BrokenPipeError:
        # the interpreter flushes stdout again at exit: point it at /dev/null first
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 141
    return 0


if __name__ == "__main__":
    sys.exit(main())
