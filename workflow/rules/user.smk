# A user's folder of meshes evaluated by the shipped network (`--config meshes=DIR
# evaluate=shipped`): every mesh the screening accepted is reconstructed by the shipped NBV-Net
# (`nbvnet_shipped`, nbv/data/nbvnet.pt) and the settings preset's other planners, then
# REPORT.md in results/custom-<folder>/shipped/. No dataset and no training: the meshes are
# test objects here. (evaluate=trained goes through the preset's own rules: nbv.workflow.)
# Uses common.smk's helpers, benchmark_common.smk's BENCH_SHIPPED and user_common.smk's.
include: "user_common.smk"



rule shipped_object:
    input:
        # the mesh and surface sample, in the data folder (data_of)
        unpack(eval_object_inputs),
        shipped=BENCH_SHIPPED,
    output:
        steps="results/{preset}/shipped/eval/{object}/steps.csv",
        episodes="results/{preset}/shipped/eval/{object}/episodes.csv",
        summary="results/{preset}/shipped/eval/{object}/summary.json",
        grids="results/{preset}/shipped/eval/{object}/grids.npz",
        figure="results/{preset}/shipped/eval/{object}/coverage.png",
    log:
        "results/{preset}/logs/shipped/evaluate/{object}.log",
    benchmark:
        "results/{preset}/benchmarks/shipped/evaluate/{object}.tsv"
    params:
        obj=object_arg,
        hydra=hydra_args_of("eval"),
        config=config_of("eval"),
        out=subpath(output.summary, parent=True),
        models=shipped_args,
    threads: 1
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.evaluate {params.hydra} {params.obj} io.mesh={input.mesh} "
        "io.surface={input.surface} io.out={params.out} {params.models} eval.threads={threads} "
        "> {log} 2>&1"


rule shipped_report:
    input:
        evals=shipped_evals,
    output:
        report="results/{preset}/shipped/REPORT.md",
        table1="results/{preset}/shipped/report/table1.csv",
        table1_md="results/{preset}/shipped/report/table1.md",
        fig6="results/{preset}/shipped/report/fig6_coverage.png",
    log:
        "results/{preset}/logs/shipped/report.log",
    benchmark:
        "results/{preset}/benchmarks/shipped/report.tsv"
    params:
        hydra=hydra_args_of("eval"),
        config=config_of("eval"),
        inputs=eval_dir_list,
        planners=shipped_planners,
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.report {params.hydra} 'eval.inputs={params.inputs}' "
        "{params.planners} io.out={output.report} > {log} 2>&1"
