# Helpers of the out-of-distribution benchmark's rules (benchmark.smk, which includes this file):
# its objects, their meshes, the planners and networks of its evaluation jobs, its targets. Uses
# common.smk's helpers (models_of, _eval_checkpoints, folders, nw, DEFAULT).
import os

import nbv
from nbv import benchmark as nbench
from nbv.geometry import sources as bench_sources
from nbv.io import NBVError as BenchError

# the network that `nbv plan` ships, evaluated under its own planner name
# (relative to the working directory when inside it, as in a run from the repository)
BENCH_SHIPPED = os.path.join(os.path.dirname(os.path.abspath(nbv.__file__)), "data", "nbvnet.pt")
if not os.path.relpath(BENCH_SHIPPED).startswith(".."):
    BENCH_SHIPPED = os.path.relpath(BENCH_SHIPPED)
# the test objects' meshes: normalised to a YCB-like largest extent (metres)
BENCH_SOURCE = (f"objects.source={bench_sources.SOURCE} objects.scale=auto "
                f"objects.auto_extent={bench_sources.AUTO_EXTENT}")


def bench_objects(preset):
    """The benchmark's test objects (the same for every folder; never trained on or chosen by)."""
    return bench_sources.roles()["test"]


def bench_source_mesh(wildcards):
    """The pybullet_data mesh of a benchmark object, or [] (its prepare job then fails naming it)."""
    try:
        return [str(bench_sources.mesh_path(wildcards.object))]
    except BenchError:
        return []


def bench_planners(preset):
    """The benchmark's planners in table order: the preset's `eval.planners` without the networks
    it does not train, and `nbvnet_shipped` after its networks."""
    models = models_of(preset)
    planners = nw.preset_planners(preset, config, models)
    at = max((i + 1 for i, p in enumerate(planners) if p in models), default=0)
    return planners[:at] + [nbench.SHIPPED] + planners[at:]


def bench_planners_arg(wildcards):
    """`eval.planners=[...]` of the benchmark's jobs (bench_planners)."""
    return folders.quote([f"eval.planners=[{','.join(bench_planners(wildcards.preset))}]"])


def bench_model_args(wildcards, input):
    """`++eval.models.NAME=best.pt` for each network the folder trains (a list for an ensemble of
    train.dag_seeds) and the shipped network as `nbvnet_shipped`."""
    args = [
        f"++eval.models.{m}={ps[0]}" if len(ps) == 1 else f"++eval.models.{m}=[{','.join(ps)}]"
        for m, ps in _eval_checkpoints(wildcards.preset).items()
    ]
    args.append(f"++eval.models.{nbench.SHIPPED}={input.shipped}")
    return folders.quote(args)


def bench_evals(wildcards):
    return expand(
        "results/{preset}/benchmark/eval/{object}/summary.json",
        preset=wildcards.preset,
        object=bench_objects(wildcards.preset),
    )


def bench_targets(wildcards):
    """Inputs of `benchmark`: the summary and REPORT.md (which then includes it) of the folder of
    the default target's preset (quick unless --config preset=paper, name=, hydra= ...)."""
    folder = folders.folder_of(DEFAULT, config)
    if folders.is_custom(folder, config):
        raise BenchError(f"benchmark: results/{folder}/ is a folder of meshes, which trains no "
                         "network; run it for a preset (quick, paper, or one with --config)")
    return [f"results/{folder}/benchmark/summary.md", f"results/{folder}/REPORT.md"]


def bench_report_input(wildcards):
    """build_report's input: the benchmark's summary.md when `benchmark` is a target or the folder
    has one, so that REPORT.md (which includes it) is written after it and never holds a stale
    one: once run, a folder's benchmark is kept up to date by a plain `snakemake` too (delete
    results/<folder>/benchmark/ to leave it out)."""
    summary = f"results/{wildcards.preset}/benchmark/summary.md"
    targets = {str(t) for t in (getattr(workflow.dag_settings, "targets", None) or [])}
    return [summary] if "benchmark" in targets or os.path.exists(summary) else []
