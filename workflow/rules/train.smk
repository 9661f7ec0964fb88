# Training stages: one job per network on the preset's dataset, then the comparison table/figure.
# Uses OUT, PY, hydra_args and the `model` wildcard constraint from common.smk.

TRAIN_MODELS = ["nbvnet", "voxnet", "fc"]

# Minutes per training job (500 epochs on 2 CPU threads for `paper`; a few epochs for `quick`).
_TRAIN_RUNTIME = {
    "paper": {"nbvnet": 900, "nbvnet_stride2": 240, "voxnet": 600, "fc": 600},
    "quick": {"nbvnet": 30, "nbvnet_stride2": 15, "voxnet": 20, "fc": 20},
}


def _train_runtime(wildcards):
    table = _TRAIN_RUNTIME.get(wildcards.preset, _TRAIN_RUNTIME["paper"])
    return table[wildcards.model]


def _train_mem(wildcards):
    # FC: 50 M parameters + Adam moments + gradients ~0.8 GB, plus the uint8 dataset.
    return 6000 if wildcards.model == "fc" else 4000


def train_targets():
    """Comparison outputs, as templates over {preset} (see `targets` in common.smk)."""
    return [
        "results/{preset}/train/comparison.csv",
        "results/{preset}/train/comparison.md",
        "results/{preset}/train/curves.png",
    ]


rule train_model:
    input:
        index=OUT + "/dataset/index.json",
    output:
        # last.pt is deliberately not an output: Snakemake would delete it before a rerun, and
        # the app resumes from it after an interruption.
        metrics=OUT + "/train/{model}/metrics.json",
        best=OUT + "/train/{model}/best.pt",
        confusion=OUT + "/train/{model}/confusion.csv",
        confusion_png=OUT + "/train/{model}/confusion.png",
    log:
        OUT + "/logs/train/{model}.log",
    benchmark:
        OUT + "/benchmarks/train/{model}.tsv"
    params:
        hydra=hydra_args,
        out=subpath(output.metrics, parent=True),
    threads: config.get("threads_train", 2)
    resources:
        mem_mb=_train_mem,
        runtime=_train_runtime,
        gpu=config.get("gpus_train", 0),
    shell:
        "{PY} -m nbv.train {params.hydra} model={wildcards.model} io.index={input.index} "
        "io.out={params.out} train.threads={threads} train.progress=false > {log} 2>&1"


rule compare_models:
    input:
        expand(OUT + "/train/{model}/metrics.json", model=TRAIN_MODELS, allow_missing=True),
    output:
        csv=OUT + "/train/comparison.csv",
        md=OUT + "/train/comparison.md",
        png=OUT + "/train/curves.png",
    log:
        OUT + "/logs/train/compare.log",
    benchmark:
        OUT + "/benchmarks/train/compare.tsv"
    params:
        out=subpath(output.csv, parent=True),
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    shell:
        "{PY} -m nbv.compare --out {params.out} {input} > {log} 2>&1"
