# Training stages: one job per network and split on the preset's dataset, then the comparison.
# Uses hydra_args_of, the split/epochs/seed overrides, the DAgger and selection inputs,
# train_metrics (the networks of models_of) and the resource helpers from common.smk.
# {split}: `example` (the paper's 80/20 of examples; evaluated, logged and registered in MLflow)
# or `object` (whole objects held out; compared only, not logged as a model).


rule train_model:
    input:
        # the dataset of the folder's data stages (data_of: another folder's for a training-only
        # override)
        index=dataset_index,
        # train.dagger_at: the training objects' renders and surfaces (else nothing)
        dagger=dagger_inputs,
        # train.select_metric=coverage: the objects' meshes and surfaces (else nothing)
        selection=selection_inputs,
    output:
        # last.pt (and .best-state.pt, which best.pt is a hard link to) are deliberately not
        # outputs: Snakemake deletes a job's outputs before rerunning it, and the app resumes
        # from them after an interruption.
        metrics="results/{preset}/train/{split}/{model}/metrics.json",
        best="results/{preset}/train/{split}/{model}/best.pt",
        confusion="results/{preset}/train/{split}/{model}/confusion.csv",
        confusion_png="results/{preset}/train/{split}/{model}/confusion.png",
    log:
        "results/{preset}/logs/train/{split}/{model}.log",
    benchmark:
        "results/{preset}/benchmarks/train/{split}/{model}.tsv"
    params:
        hydra=hydra_args_of("train"),
        config=config_of("train"),
        out=subpath(output.metrics, parent=True),
        split=train_split_args,
        epochs=train_epochs_override,
        seed="",
    # before the dataset summary when both are ready: it waits for no figure
    priority: 10
    threads: config.get("threads_train", 2)
    resources:
        mem_mb=_train_mem,
        runtime=_train_runtime,
        gpu=config.get("gpus_train", 0),
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.train {params.hydra} model={wildcards.model} io.index={input.index} "
        "io.out={params.out} {params.split} train.threads={threads} train.progress=false "
        "{params.epochs} {params.seed} > {log} 2>&1"


# train.dag_seeds: the same training once per seed, in a seed<S>/ folder (see train_runs).
use rule train_model as train_model_seed with:
    output:
        metrics="results/{preset}/train/{split}/{model}/seed{seed}/metrics.json",
        best="results/{preset}/train/{split}/{model}/seed{seed}/best.pt",
        confusion="results/{preset}/train/{split}/{model}/seed{seed}/confusion.csv",
        confusion_png="results/{preset}/train/{split}/{model}/seed{seed}/confusion.png",
    log:
        "results/{preset}/logs/train/{split}/{model}/seed{seed}.log",
    benchmark:
        "results/{preset}/benchmarks/train/{split}/{model}/seed{seed}.tsv"
    params:
        hydra=hydra_args_of("train"),
        config=config_of("train"),
        out=subpath(output.metrics, parent=True),
        split=train_split_args,
        epochs=train_epochs_override,
        seed=train_seed_arg,


rule compare_models:
    input:
        train_metrics,
    output:
        csv=report(
            "results/{preset}/train/comparison.csv",
            caption="../report/comparison.rst",
            category="2. Training",
            labels={"figure": "comparison table"},
        ),
        md="results/{preset}/train/comparison.md",
        png=report(
            "results/{preset}/train/curves.png",
            caption="../report/fig5.rst",
            category="2. Training",
            labels={"figure": "Fig. 5"},
        ),
    log:
        "results/{preset}/logs/train/compare.log",
    benchmark:
        "results/{preset}/benchmarks/train/compare.tsv"
    params:
        hydra=hydra_args_of("data"),
        metrics=metrics_arg,
        out=subpath(output.csv, parent=True),
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.compare {params.hydra} 'io.metrics={params.metrics}' "
        "io.out={params.out} > {log} 2>&1"
