# Data stages: prepare mesh -> render views -> label with the oracle -> index and summary.
# A user's folder of meshes is screened first (checkpoint): only its usable meshes go on.
# The screen and the index are seconds of work: they run where Snakemake runs, not as cluster
# jobs. The training reads the index alone and goes first (its priority); the summary of the
# indexed shards fills a free core beside it or beside the evaluation.


localrules:
    screen_meshes,
    dataset_index,


checkpoint screen_meshes:
    input:
        folder_meshes,
    output:
        "results/{preset}/objects/screen.json",
    log:
        "results/{preset}/logs/screen.log",
    benchmark:
        "results/{preset}/benchmarks/screen.tsv"
    params:
        hydra=hydra_args_of("data"),
        config=config_of("data"),
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.screen {params.hydra} io.out={output} > {log} 2>&1"


rule prepare_object:
    input:
        source_mesh,
    output:
        mesh="results/{preset}/objects/{object}/mesh.ply",
        surface="results/{preset}/objects/{object}/surface.npz",
        info="results/{preset}/objects/{object}/info.json",
    log:
        "results/{preset}/logs/prepare/{object}.log",
    benchmark:
        "results/{preset}/benchmarks/prepare/{object}.tsv"
    params:
        obj=object_arg,
        hydra=prepare_args,
        config=config_of("data"),
        out=subpath(output.info, parent=True),
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.prepare {params.hydra} {params.obj} io.out={params.out} "
        "> {log} 2>&1"


rule render_views:
    input:
        mesh=rules.prepare_object.output.mesh,
    output:
        "results/{preset}/renders/{object}.npz",
    log:
        "results/{preset}/logs/render/{object}.log",
    benchmark:
        "results/{preset}/benchmarks/render/{object}.tsv"
    params:
        obj=object_arg,
        hydra=hydra_args_of("data"),
        config=config_of("data"),
    threads: 1
    resources:
        mem_mb=3000,
        runtime=20,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.views {params.hydra} {params.obj} io.mesh={input.mesh} "
        "io.out={output} > {log} 2>&1"


rule label_oracle:
    input:
        renders=rules.render_views.output[0],
        surface=rules.prepare_object.output.surface,
        checked=label_input_check,
    output:
        shard="results/{preset}/shards/{object}.npz",
        sidecar="results/{preset}/shards/{object}.json",
    log:
        "results/{preset}/logs/label/{object}.log",
    benchmark:
        "results/{preset}/benchmarks/label/{object}.tsv"
    params:
        obj=object_arg,
        hydra=hydra_args_of("data"),
        config=config_of("data"),
    threads: 1
    resources:
        mem_mb=4000,
        runtime=20,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.label {params.hydra} {params.obj} io.renders={input.renders} "
        "io.surface={input.surface} io.out={output.shard} > {log} 2>&1"


rule dataset_index:
    input:
        shards=preset_shards,
        screen=screen_input,
    output:
        "results/{preset}/dataset/index.json",
    log:
        "results/{preset}/logs/dataset_index.log",
    benchmark:
        "results/{preset}/benchmarks/dataset_index.tsv"
    params:
        hydra=hydra_args_of("data"),
        config=config_of("data"),
        out=subpath(output[0], parent=True),
        shards=shards_arg,
        screen=screen_arg,
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.index {params.hydra} 'io.shards={params.shards}' {params.screen} "
        "io.out={params.out} > {log} 2>&1"


rule dataset_summary:
    input:
        index=rules.dataset_index.output[0],
        shards=preset_shards,
        screen=screen_input,
    output:
        summary="results/{preset}/dataset/summary.md",
        per_object=report(
            "results/{preset}/dataset/examples_per_object.csv",
            caption="../report/examples_per_object.rst",
            category="1. Dataset",
            labels={"figure": "examples per object"},
        ),
        classes=report(
            "results/{preset}/dataset/class_histogram.png",
            caption="../report/class_histogram.rst",
            category="1. Dataset",
            labels={"figure": "class histogram"},
        ),
        iterations=report(
            "results/{preset}/dataset/iterations_histogram.png",
            caption="../report/iterations_histogram.rst",
            category="1. Dataset",
            labels={"figure": "iterations histogram"},
        ),
        grids=report(
            "results/{preset}/dataset/grids.png",
            caption="../report/grids.rst",
            category="1. Dataset",
            labels={"figure": "example grids"},
        ),
    log:
        "results/{preset}/logs/dataset_summary.log",
    benchmark:
        "results/{preset}/benchmarks/dataset_summary.tsv"
    params:
        hydra=hydra_args_of("data"),
        config=config_of("data"),
        out=subpath(output.summary, parent=True),
        shards=shards_arg,
        screen=screen_arg,
    threads: 1
    resources:
        mem_mb=4000,
        runtime=10,
    conda:
        "../envs/nbv.yaml"
    shell:
        "python -m nbv.stages.summarize {params.hydra} 'io.shards={params.shards}' {params.screen} "
        "io.out={params.out} > {log} 2>&1"
