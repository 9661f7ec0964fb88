# The out-of-distribution benchmark (`snakemake benchmark`): every planner of a preset's folder
# (the networks it trained, the shipped NBV-Net as `nbvnet_shipped`, the oracles, random and the
# classic utilities) on the test objects of another source (nbv.geometry.sources: meshes of the
# pinned pybullet wheel, never YCB), fixed budget, one job per object, then the summary (nbv.benchmark)
# in results/<folder>/benchmark/, which REPORT.md includes. Uses common.smk's helpers and
# train.smk's best.pt files; docs/evaluation.md has what the tables mean.
include: "benchmark_common.smk"


rule benchmark:
    input:
        bench_targets,


rule benchmark_prepare:
    input:
        bench_source_mesh,
    output:
        mesh="results/{preset}/benchmark/objects/{object}/mesh.ply",
        surface="results/{preset}/benchmark/objects/{object}/surface.npz",
        info="results/{preset}/benchmark/objects/{object}/info.json",
    log:
        "results/{preset}/logs/benchmark/prepare/{object}.log",
    benchmark:
        "results/{preset}/benchmarks/benchmark/prepare/{object}.tsv"
    params:
        obj=object_arg,
        hydra=hydra_args_of("data"),
        config=config_of("data"),
        source=BENCH_SOURCE,
        out=subpath(output.info, parent=True),
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.prepare {params.hydra} {params.obj} {params.source} "
        "io.out={params.out} > {log} 2>&1"


rule benchmark_object:
    input:
        mesh=rules.benchmark_prepare.output.mesh,
        surface=rules.benchmark_prepare.output.surface,
        models=_eval_models,
        shipped=BENCH_SHIPPED,
    output:
        steps="results/{preset}/benchmark/eval/{object}/steps.csv",
        episodes="results/{preset}/benchmark/eval/{object}/episodes.csv",
        summary="results/{preset}/benchmark/eval/{object}/summary.json",
        figure="results/{preset}/benchmark/eval/{object}/coverage.png",
    log:
        "results/{preset}/logs/benchmark/evaluate/{object}.log",
    benchmark:
        "results/{preset}/benchmarks/benchmark/evaluate/{object}.tsv"
    params:
        obj=object_arg,
        hydra=hydra_args_of("eval"),
        config=config_of("eval"),
        out=subpath(output.summary, parent=True),
        models=bench_model_args,
        planners=bench_planners_arg,
    threads: 1
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.evaluate {params.hydra} {params.obj} io.mesh={input.mesh} "
        "io.surface={input.surface} io.out={params.out} {params.models} {params.planners} "
        "'eval.protocols=[budget]' eval.save_grids=false eval.threads={threads} > {log} 2>&1"


rule benchmark_summary:
    input:
        evals=bench_evals,
    output:
        summary="results/{preset}/benchmark/summary.md",
        data="results/{preset}/benchmark/summary.json",
        table=report(
            "results/{preset}/benchmark/table.csv",
            caption="../report/benchmark_table.rst",
            category="4. Out-of-distribution benchmark",
            labels={"figure": "headline table"},
        ),
        table_md="results/{preset}/benchmark/table.md",
        coverage=report(
            "results/{preset}/benchmark/coverage.csv",
            caption="../report/benchmark_coverage.rst",
            category="4. Out-of-distribution benchmark",
            labels={"figure": "coverage per views"},
        ),
        coverage_md="results/{preset}/benchmark/coverage.md",
        paired=report(
            "results/{preset}/benchmark/paired.csv",
            caption="../report/benchmark_paired.rst",
            category="4. Out-of-distribution benchmark",
            labels={"figure": "paired differences"},
        ),
        paired_md="results/{preset}/benchmark/paired.md",
        objects=report(
            "results/{preset}/benchmark/objects.csv",
            caption="../report/benchmark_objects.rst",
            category="4. Out-of-distribution benchmark",
            labels={"figure": "per object"},
        ),
        objects_md="results/{preset}/benchmark/objects.md",
        figure=report(
            "results/{preset}/benchmark/benchmark.png",
            caption="../report/benchmark_figure.rst",
            category="4. Out-of-distribution benchmark",
            labels={"figure": "coverage and differences"},
        ),
    log:
        "results/{preset}/logs/benchmark/summary.log",
    benchmark:
        "results/{preset}/benchmarks/benchmark/summary.tsv"
    params:
        hydra=hydra_args_of("eval"),
        inputs=eval_dir_list,
        planners=bench_planners_arg,
        out=subpath(output.summary, parent=True),
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.benchmark {params.hydra} 'eval.inputs={params.inputs}' "
        "{params.planners} io.out={params.out} > {log} 2>&1"
