# Evaluation stages: reconstruct each held-out test object with every planner, then the report.
# Uses hydra_args_of, the input helpers from common.smk (the networks of models_of and their
# checkpoints: _eval_models, eval_model_args), and train.smk's outputs.

rule evaluate_object:
    input:
        # the held-out object's mesh and surface sample, in the data folder (data_of)
        unpack(eval_object_inputs),
        models=_eval_models,
    output:
        steps="results/{preset}/eval/{object}/steps.csv",
        episodes="results/{preset}/eval/{object}/episodes.csv",
        summary="results/{preset}/eval/{object}/summary.json",
        grids="results/{preset}/eval/{object}/grids.npz",
        figure=report(
            "results/{preset}/eval/{object}/coverage.png",
            caption="../report/coverage.rst",
            category="3. Evaluation",
            subcategory="Per object",
            labels={"object": "{object}", "figure": "coverage curves"},
        ),
    log:
        "results/{preset}/logs/evaluate/{object}.log",
    benchmark:
        "results/{preset}/benchmarks/evaluate/{object}.tsv"
    params:
        obj=object_arg,
        hydra=hydra_args_of("eval"),
        config=config_of("eval"),
        out=subpath(output.summary, parent=True),
        models=eval_model_args,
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


rule build_report:
    input:
        evals=_eval_dirs,
        comparison="results/{preset}/train/comparison.md",
        curves="results/{preset}/train/curves.png",
        benchmark=lambda w: bench_report_input(w),   # benchmark_common.smk: once it ran
    output:
        report="results/{preset}/REPORT.md",
        table1=report(
            "results/{preset}/report/table1.csv",
            caption="../report/table1.rst",
            category="3. Evaluation",
            subcategory="Summary",
            labels={"object": "all", "figure": "Table 1 (CSV)"},
        ),
        table1_md="results/{preset}/report/table1.md",
        # the report shows an HTML file in its page (a CSV file is only a download)
        table1_html=report(
            "results/{preset}/report/table1.html",
            caption="../report/table1.rst",
            category="3. Evaluation",
            subcategory="Summary",
            labels={"object": "all", "figure": "Table 1"},
        ),
        choices=report(
            "results/{preset}/report/choices.csv",
            caption="../report/choices.rst",
            category="3. Evaluation",
            subcategory="Summary",
            labels={"object": "all", "figure": "network choices"},
        ),
        fig6=report(
            "results/{preset}/report/fig6_coverage.png",
            caption="../report/fig6.rst",
            category="3. Evaluation",
            subcategory="Summary",
            labels={"object": "all", "figure": "Fig. 6"},
        ),
        fig7=report(
            "results/{preset}/report/fig7_grids.png",
            caption="../report/fig7.rst",
            category="3. Evaluation",
            subcategory="Summary",
            labels={"object": "first", "figure": "Fig. 7"},
        ),
    log:
        "results/{preset}/logs/report.log",
    benchmark:
        "results/{preset}/benchmarks/report.tsv"
    params:
        hydra=hydra_args_of("eval"),
        config=config_of("eval"),
        inputs=eval_dir_list,
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.report {params.hydra} 'eval.inputs={params.inputs}' io.out={output.report} "
        "> {log} 2>&1"
