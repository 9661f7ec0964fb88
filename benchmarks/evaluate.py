"""Decision time per planner and the wall time of a whole reconstruction episode.

    .venv/bin/python benchmarks/evaluate.py [--preset quick] [--object 006_mustard_bottle]
                                            [--states 40] [--repeats 5] [--threads 1]
                                            [--objects DIR] [--train DIR] [overrides ...]

* Decision time: the median over ``--states`` reconstruction states (the grids met along the
  oracle's and the random planner's episodes of the object, so every planner sees the same
  states) x ``--repeats`` calls of one ``select`` (grid in, class out), every planner measured in
  this one run, interleaved state by state so that load on the machine hits them alike.
* Speed-up: each network's median against each classic utility's (which ray-cast all 14
  candidates through the grid), and NBV-Net's decision as a share of unknown_voxels' (issue 32's
  target: at most 0.1).
* Compute floor: each network's forward FLOPs (2 x the multiply-adds of its convolutions and
  linear layers, counted with hooks) over this machine's float32 GEMM rate at ``--threads``
  (the best of 1024^3 products timed between the states, so that load hits them alike); the
  decision's median over that floor says how far from the arithmetic the rest of a decision is.
* Episode: a whole fixed-budget reconstruction of 10 next-best views with NBV-Net, rendering
  every perception live (ray casting the mesh), updating the grid and P_acu, and planning:
  median and max wall time over the object's initial poses (11 renders each: the initial view
  and 10 next-best views, repeated poses rendered again, as a real sensor would).

The object: ``<--objects>/<object>/mesh.ply`` and ``surface.npz`` (default
``results/<preset>/objects``, else the prepared object of any results folder). Networks
(``--models``, default the paper DAG's): ``<--train>/<model>/best.pt`` (default
``results/<preset>/train/example``) when it exists, else a randomly initialised network of the
same architecture (the time of a forward pass does not depend on the weights; the output says
which). Positional arguments are Hydra overrides of the preset (e.g. ``eval.n_episodes=2``). The
figures go to ``benchmarks/results/evaluate.md`` (:mod:`record`; ``--out``: another folder); the
last line printed is their JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def shown(path: Path) -> str:
    """``path`` relative to the repository where it lies inside it."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def forward_flops(model) -> float:
    """FLOPs of one forward pass on one grid: 2 x the multiply-adds of the convolutions and linear
    layers (output elements x weights per output), counted with forward hooks."""
    import torch

    macs: list[float] = []

    def hook(mod, inp, out):
        macs.append(float(out[0].numel() * mod.weight[0].numel()))

    hs = [m.register_forward_hook(hook) for m in model.modules()
          if isinstance(m, (torch.nn.Conv3d, torch.nn.Linear))]
    try:
        with torch.no_grad():
            model(torch.zeros(1, 1, 32, 32, 32))
    finally:
        for h in hs:
            h.remove()
    return 2.0 * sum(macs)


def gemm_seconds(n: int = 1024) -> float:
    """Seconds of one n x n x n float32 matrix product at the current thread count."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    t0 = time.perf_counter()
    torch.mm(a, b)
    return time.perf_counter() - t0


def path_of(planner) -> str:
    """The forward path the rule gave a network planner, with the kernel build's vector width."""
    if planner.path != "kernel" or type(planner.model).__name__ != "NBVNet":
        return planner.path
    from nbv.kernels import infer

    n = infer.lanes()
    return f"kernel (one-grid C++, {n}-lane {'AVX-512' if n == 16 else 'AVX2/generic'} build)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--object", default="006_mustard_bottle")
    ap.add_argument("--states", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--budget", type=int, default=10)
    ap.add_argument("--objects", type=Path, default=None,
                    help="folder of prepared objects (<object>/mesh.ply, surface.npz)")
    ap.add_argument("--train", type=Path, default=None, help="folder of <model>/best.pt")
    ap.add_argument("--models", default=None, help="comma-separated networks (default: the DAG's)")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of the preset")
    import record

    record.add_out(ap)
    a = ap.parse_args()

    import torch
    from hydra import compose, initialize_config_dir

    from nbv.app import CONF_DIR
    from nbv.workflow import dag_models
    from nbv.recon.episode import Reconstruction, World, WorldSpec
    from nbv.recon.evaluation import set_threads
    from nbv.io import load_npz
    from nbv.specs import plain
    from nbv.geometry.mesh import load_mesh
    from nbv.models import build
    from nbv.planning import NetworkPlanner, OraclePlanner, RandomPlanner, UtilityPlanner, load_network

    set_threads(a.threads)
    with initialize_config_dir(version_base="1.3", config_dir=CONF_DIR):
        cfg = compose("config", overrides=[f"experiment={a.preset}", "tracking=false", *a.overrides])
    obj_dir = (a.objects or REPO / "results" / a.preset / "objects") / a.object
    if a.objects is None and not (obj_dir / "mesh.ply").is_file():
        # the prepared mesh does not depend on the preset
        found = sorted((REPO / "results").glob(f"*/objects/{a.object}/mesh.ply"))
        obj_dir = found[0].parent if found else obj_dir
    if not (obj_dir / "mesh.ply").is_file():
        sys.exit(f"{obj_dir}/mesh.ply missing: run `snakemake --cores 2 {obj_dir}/info.json` first")
    mesh = load_mesh(obj_dir / "mesh.ply")
    W = load_npz(obj_dir / "surface.npz")["points"]
    t0 = time.perf_counter()
    world = World(mesh, W, WorldSpec.from_config(plain(cfg)), a.object)
    t_world = time.perf_counter() - t0
    rays = world.ray_table()

    nets, sources = [], {}
    train = a.train or REPO / "results" / a.preset / "train" / "example"
    for n in (a.models.split(",") if a.models else dag_models()):
        ck = train / n / "best.pt"
        if ck.is_file():
            nets.append(load_network(ck, n))
            sources[n] = shown(ck)
        else:
            torch.manual_seed(0)
            nets.append(NetworkPlanner(build(n), n))
            sources[n] = "random init (no checkpoint)"
    planners = [*nets, UtilityPlanner(rays, "unknown_voxels"), UtilityPlanner(rays, "entropy_ig"),
                OraclePlanner(True), OraclePlanner(False), RandomPlanner(14, 0)]

    # the states: grids along oracle and random episodes (the same for every planner)
    states = []
    for guide in (OraclePlanner(True), RandomPlanner(14, 1)):
        for e in range(world.n_episodes):
            rec = Reconstruction(world)
            rec.perceive(world.initial_row(e))
            for _ in range(3):
                states.append(rec.state(e, True))
                c = guide.select(states[-1])
                if c in rec.visited:
                    break
                rec.perceive(c)
    states = states[:a.states]
    times = {p.name: [] for p in planners}
    gemm = []
    for st in states:
        gemm.append(gemm_seconds())
        for p in planners:
            p.select(st)                      # warm (caches, first-call allocations)
            for _ in range(a.repeats):
                t = time.perf_counter()
                p.select(st)
                times[p.name].append((time.perf_counter() - t) * 1e3)
    med = {k: float(np.median(v)) for k, v in times.items()}
    p90 = {k: float(np.percentile(v, 90)) for k, v in times.items()}
    gflops = 2 * 1024 ** 3 / min(gemm) / 1e9
    gflops_med = 2 * 1024 ** 3 / float(np.median(gemm)) / 1e9
    flops = {n.name: forward_flops(n.model) for n in nets}
    floor_ms = {k: f / (gflops * 1e9) * 1e3 for k, f in flops.items()}
    over_floor = {k: med[k] / floor_ms[k] for k in flops}
    share = {n.name: med[n.name] / med["unknown_voxels"] for n in nets}

    # whole episodes, every one of the 10 perceptions rendered live (a repeated pose too: the
    # sensor takes a new image; it is integrated like any other) + grid update + P_acu + decision
    from nbv.app import object_seed
    from nbv.recon.grid import update_codes

    nbv = nets[0]
    ep_s, parts = [], {"render": 0.0, "grid": 0.0, "decide": 0.0}
    for e in range(world.n_episodes):
        t = time.perf_counter()
        rec = Reconstruction(world)
        row = world.initial_row(e)
        for step in range(a.budget + 1):
            t1 = time.perf_counter()
            per = world.renderer.render(world.positions[row], world.rotations[row],
                                        rng=object_seed(int(cfg.seed), a.object, row))
            t2 = time.perf_counter()
            rec.perceive(row, update_codes(world.spec, world.camera, per))
            t3 = time.perf_counter()
            parts["render"] += t2 - t1
            parts["grid"] += t3 - t2
            if step < a.budget:
                row = nbv.select(rec.state(e, False))
                parts["decide"] += time.perf_counter() - t3
        ep_s.append(time.perf_counter() - t)
    parts = {k: v / world.n_episodes for k, v in parts.items()}
    speed = {f"{n.name}_vs_{c}": med[c] / med[n.name] for n in nets for c in ("unknown_voxels", "entropy_ig")}

    load = None
    try:
        import os

        load = os.getloadavg()[0]
    except OSError:
        pass
    log = record.Log()
    say = log.say

    say(f"object {a.object} ({shown(obj_dir)}; {a.preset} preset, {cfg.sensor.width}x{cfg.sensor.height}), "
          f"{len(states)} states x {a.repeats} calls, {a.threads} thread(s), load avg {load}")
    say(f"world (renders, masks, keypoints) built in {t_world:.2f} s; ray table "
          f"{rays.idx.shape} (candidates, rays, voxels per ray)")
    say("median decision time (p90):")
    for k in med:
        src = f"  [{sources[k]}]" if k in sources else ""
        say(f"  {k:>15}: {med[k]:8.3f} ms  ({p90[k]:.3f}){src}")
    for n in nets:
        say(f"  {n.name} is {med['unknown_voxels'] / med[n.name]:.1f}x faster than unknown_voxels and "
              f"{med['entropy_ig'] / med[n.name]:.1f}x faster than entropy_ig")
    say(f"compute floor: float32 GEMM {gflops:.1f} GFLOP/s at {a.threads} thread(s) (best of "
        f"{len(gemm)} 1024^3 products between the states; median {gflops_med:.1f})")
    for n in nets:
        say(f"  {n.name:>6}: forward {flops[n.name] / 1e6:.1f} MFLOP, floor {floor_ms[n.name]:.3f} ms; "
            f"decision {med[n.name]:.3f} ms = {over_floor[n.name]:.2f} x the floor  "
            f"[{path_of(n)}]")
    if "nbvnet" in med:
        nb = next(n for n in nets if n.name == "nbvnet")
        say(f"NBV-Net under 1 ms: {'yes' if med['nbvnet'] < 1.0 else 'NO'} ({med['nbvnet']:.3f} ms; "
            f"forward by the {nb.path} path, fixed by the kernels switch)")
        say(f"NBV-Net decision / unknown_voxels decision = {share['nbvnet']:.3f} (target <= 0.1: "
            f"{'met' if share['nbvnet'] <= 0.1 else 'NOT met'}); {over_floor['nbvnet']:.2f} x its "
            f"compute floor")
    say(f"episode of {a.budget} next-best views with {nbv.name}, rendering included: median "
          f"{np.median(ep_s):.3f} s, max {np.max(ep_s):.3f} s over {len(ep_s)} initial poses "
          f"({a.budget + 1} renders each; per episode: render {parts['render']:.3f} s, grid + P_acu "
          f"{parts['grid']:.3f} s, decisions {parts['decide']:.3f} s); under 1 s: "
          f"{'yes' if np.max(ep_s) < 1.0 else 'NO'}")
    figures = {"object": a.object, "preset": a.preset, "threads": a.threads,
                      "load_avg": load, "states": len(states), "repeats": a.repeats,
                      "median_decision_ms": med, "p90_decision_ms": p90, "speedup": speed,
                      "episode_s_median": float(np.median(ep_s)), "episode_s_max": float(np.max(ep_s)),
                      "episode_views": a.budget, "episode_parts_s": parts, "network_sources": sources,
                      "nbvnet_forward": nets[0].path,
                      "forward_paths": {n.name: path_of(n) for n in nets},
                      "gemm_gflops": gflops, "gemm_gflops_median": gflops_med,
                      "forward_mflop": {k: f / 1e6 for k, f in flops.items()},
                      "floor_ms": floor_ms, "decision_over_floor": over_floor,
                      "share_of_unknown_voxels": share}
    say(f"written to {log.write('evaluate', figures, a.out)}")
    print(json.dumps(figures, sort_keys=True))


if __name__ == "__main__":
    main()
