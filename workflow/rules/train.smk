# Training stages: one job per network on the preset's dataset, then the comparison table/figure.
# Uses PY, hydra_args, TRAIN_MODELS and the resource helpers from common.smk.

rule train_model:
    input:
        index="results/{preset}/dataset/index.json",
    output:
        # last.pt (and .best-state.pt, which best.pt is a hard link to) are deliberately not
        # outputs: Snakemake deletes a job's outputs before rerunning it, and the app resumes
        # from them after an interruption.
        metrics="results/{preset}/train/{model}/metrics.json",
        best="results/{preset}/train/{model}/best.pt",
        confusion="results/{preset}/train/{model}/confusion.csv",
        confusion_png="results/{preset}/train/{model}/confusion.png",
    log:
        "results/{preset}/logs/train/{model}.log",
    benchmark:
        "results/{preset}/benchmarks/train/{model}.tsv"
    params:
        py=PY,
        hydra=hydra_args,
        out=subpath(output.metrics, parent=True),
        epochs=train_epochs_override,
    threads: config.get("threads_train", 2)
    resources:
        mem_mb=_train_mem,
        runtime=_train_runtime,
        gpu=config.get("gpus_train", 0),
    conda:
        "../envs/nbv.yaml"
    shell:
        "{params.py} -m nbv.train {params.hydra} model={wildcards.model} io.index={input.index} "
        "io.out={params.out} train.threads={threads} train.progress=false {params.epochs} "
        "> {log} 2>&1"


rule train_model_object_split:
    input:
        index="results/{preset}/dataset/index.json",
    output:
        metrics="results/{preset}/train/object_split/{model}/metrics.json",
        best="results/{preset}/train/object_split/{model}/best.pt",
    log:
        "results/{preset}/logs/train/object_split/{model}.log",
    benchmark:
        "results/{preset}/benchmarks/train/object_split/{model}.tsv"
    params:
        py=PY,
        hydra=hydra_args,
        out=subpath(output.metrics, parent=True),
        epochs=train_epochs_override,
    threads: config.get("threads_train", 2)
    resources:
        mem_mb=_train_mem,
        runtime=_train_runtime,
        gpu=config.get("gpus_train", 0),
    conda:
        "../envs/nbv.yaml"
    shell:
        "{params.py} -m nbv.train {params.hydra} model={wildcards.model} io.index={input.index} "
        "io.out={params.out} train.split=object train.threads={threads} train.progress=false "
        "train.log_model=false {params.epochs} > {log} 2>&1"


rule compare_models:
    input:
        expand("results/{preset}/train/{model}/metrics.json", model=TRAIN_MODELS, allow_missing=True),
        expand(
            "results/{preset}/train/object_split/{model}/metrics.json",
            model=TRAIN_MODELS,
            allow_missing=True,
        ),
    output:
        csv="results/{preset}/train/comparison.csv",
        md="results/{preset}/train/comparison.md",
        png="results/{preset}/train/curves.png",
    log:
        "results/{preset}/logs/train/compare.log",
    benchmark:
        "results/{preset}/benchmarks/train/compare.tsv"
    params:
        py=PY,
        out=subpath(output.csv, parent=True),
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    conda:
        "../envs/nbv.yaml"
    shell:
        "{params.py} -m nbv.compare --out {params.out} {input} > {log} 2>&1"
