# Evaluation stages: reconstruct each held-out test object with every planner, then the report.
# Uses OUT, PY, hydra_args, test_objects from common.smk and the train_model outputs of train.smk.

EVAL_MODELS = ["nbvnet", "voxnet", "fc"]


def _eval_models(wildcards):
    return expand(
        OUT + "/train/{model}/best.pt", preset=wildcards.preset, model=EVAL_MODELS
    )


def _eval_dirs(wildcards):
    return expand(
        OUT + "/eval/{object}/summary.json",
        preset=wildcards.preset,
        object=test_objects(wildcards.preset),
    )


def eval_targets():
    """Report outputs, as templates over {preset} (hang them on `targets` in common.smk)."""
    return ["results/{preset}/REPORT.md"]


rule evaluate_object:
    input:
        mesh=OUT + "/objects/{object}/mesh.ply",
        surface=OUT + "/objects/{object}/surface.npz",
        models=_eval_models,
    output:
        steps=OUT + "/eval/{object}/steps.csv",
        episodes=OUT + "/eval/{object}/episodes.csv",
        summary=OUT + "/eval/{object}/summary.json",
        grids=OUT + "/eval/{object}/grids.npz",
        figure=OUT + "/eval/{object}/coverage.png",
    log:
        OUT + "/logs/evaluate/{object}.log",
    benchmark:
        OUT + "/benchmarks/evaluate/{object}.tsv"
    params:
        hydra=hydra_args,
        out=subpath(output.summary, parent=True),
        models=lambda wc, input: " ".join(
            f"eval.models.{m}={p}" for m, p in zip(EVAL_MODELS, input.models)
        ),
    threads: 1
    resources:
        mem_mb=4000,
        runtime=30,
    shell:
        "{PY} -m nbv.evaluate {params.hydra} object={wildcards.object} io.mesh={input.mesh} "
        "io.surface={input.surface} io.out={params.out} {params.models} eval.threads={threads} "
        "> {log} 2>&1"


rule build_report:
    input:
        evals=_eval_dirs,
        comparison=OUT + "/train/comparison.md",
        curves=OUT + "/train/curves.png",
    output:
        report=OUT + "/REPORT.md",
        table1=OUT + "/report/table1.csv",
        table1_md=OUT + "/report/table1.md",
        fig6=OUT + "/report/fig6_coverage.png",
    log:
        OUT + "/logs/report.log",
    benchmark:
        OUT + "/benchmarks/report.tsv"
    params:
        hydra=hydra_args,
        inputs=lambda wc, input: "["
        + ",".join(os.path.dirname(p) for p in input.evals)
        + "]",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    shell:
        "{PY} -m nbv.report {params.hydra} 'eval.inputs={params.inputs}' io.out={output.report} "
        "> {log} 2>&1"
